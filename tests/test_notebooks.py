"""CI executes the notebooks of notebooks/ at a small size: jupytext conversion, then nbmake,
each on a sweep of 25 initial conditions x 2 profiles (20 s each) of the demo controller.

The notebooks read their inputs from environment variables; here they get a small grid
sweep config, a small study on it and a folder of the test's own."""

import os
import subprocess
import sys
from pathlib import Path

import pytest


ROOT = Path(__file__).parent.parent
CONTROLLER = ROOT / "tests" / "data" / "jax_demo_controller.json"
SWEEP = """
[simulation]
t_final = 20.0
chunk_size = 64
sharding = "none"
[convergence]
window = 5.0
include_s1 = false
[initial_conditions]
sampling = "grid"
theta = [-1.5, 1.5]
s1 = [0.0, 0.0]
y1 = [-0.5, 0.5]
counts = { theta = 5, s1 = 1, y1 = 5 }
[profiles]
count = 2
n_pieces = 2
"""
STUDY = """
base = "sweep.toml"
[[axis]]
name = "slip"
key = "perturbation.slip"
levels = ["off", 0.002, 0.01]
"""
MADE = {"roc_map": ["roc.nc", "roc_theta_y1.png"],
        "laws": ["law-design.nc", "law-soeanto.nc", "laws.png", "profiles-design.png",
                 "profiles-soeanto.png"],
        "robustness": ["curve-slip.png", "study"]}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(MADE))
def test_notebook_runs_at_a_small_size(name, tmp_path):
    (tmp_path / "sweep.toml").write_text(SWEEP)
    (tmp_path / "study.toml").write_text(STUDY)
    notebook = tmp_path / f"{name}.ipynb"
    conv = subprocess.run([sys.executable, "-m", "jupytext", "--to", "ipynb", "-o",
                           str(notebook), str(ROOT / "notebooks" / f"{name}.py")],
                          capture_output=True, text=True, timeout=120)
    assert conv.returncode == 0, conv.stderr
    out = tmp_path / "out"
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(ROOT),
           "PWAPV_CONTROLLER": str(CONTROLLER), "PWAPV_OUT": str(out),
           "PWAPV_SWEEP_CONFIG": str(tmp_path / "sweep.toml"),
           "PWAPV_STUDY_CONFIG": str(tmp_path / "study.toml")}
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "--nbmake", "-p",
                          "no:cacheprovider", "--rootdir", str(tmp_path), str(notebook)],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "1 passed" in run.stdout
    assert sorted(p.name for p in out.iterdir()) == sorted(MADE[name])


def test_notebooks_use_the_public_api_only():
    """No `_private` module or name: what the notebooks show, a user can write."""
    for path in sorted((ROOT / "notebooks").glob("*.py")):
        text = path.read_text()
        imports = [line for line in text.splitlines()
                   if line.startswith(("import ", "from "))]
        assert imports, path
        assert not any("._" in line or " _" in line for line in imports), (path, imports)
        assert "pwapv._" not in text and "pwapv_jax._" not in text, path
