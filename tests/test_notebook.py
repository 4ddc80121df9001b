"""CI executes the analysis notebook on a small sweep: jupytext conversion, then nbmake."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

import pwapv


# Slow as a whole: a sweep, then the notebook executed by a nested pytest.
pytestmark = pytest.mark.slow


ROOT = Path(__file__).parent.parent
CONTROLLER = ROOT / "tests" / "data" / "jax_demo_controller.json"
CONFIG = """
[simulation]
t_final = 20.0
chunk_size = 32
[convergence]
window = 5.0
[initial_conditions]
sampling = "sobol"
theta = [-1.0, 1.0]
s1 = [-0.3, 0.3]
y1 = [-0.3, 0.3]
n = 32
[profiles]
count = 2
n_pieces = 2
"""


def test_roc_notebook_runs_on_a_small_sweep(tmp_path):
    cfg = tmp_path / "nb.toml"
    cfg.write_text(CONFIG)
    results = tmp_path / "small.nc"
    pwapv.sweep(pwapv.load_sweep_config(cfg), pwapv.load_artifact(CONTROLLER),
                pwapv.artifact_hash(CONTROLLER), results, progress=False)
    notebook = tmp_path / "roc_analysis.ipynb"
    conv = subprocess.run([sys.executable, "-m", "jupytext", "--to", "ipynb", "-o",
                           str(notebook), str(ROOT / "experiments" / "roc_analysis.py")],
                          capture_output=True, text=True, timeout=120)
    assert conv.returncode == 0, conv.stderr
    figures = tmp_path / "figures"
    env = {**os.environ, "PWAPV_SWEEP_FILE": str(results), "PWAPV_FIGURES": str(figures),
           "MPLBACKEND": "Agg", "PYTHONPATH": str(ROOT), "PWAPV_CONTROLLER": str(CONTROLLER),
           "PWAPV_LYAPUNOV_SAMPLES": "16384"}
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "--nbmake", "-p",
                          "no:cacheprovider", "--rootdir", str(tmp_path), str(notebook)],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "1 passed" in run.stdout
    made = sorted(p.name for p in figures.iterdir())
    assert made == ["converged_by_profile.png", "metric_distributions.png", "report.md",
                    "roc_s1_y1.png", "roc_theta_y1.png"]
    report = (figures / "report.md").read_text()
    # certified / not certified from the numpy re-check, beside the sampled check and the ROC
    assert "| result | NOT certified (failed: " in report
    assert "| | certificate (re-check) | sampled check | measured ROC |" in report
