"""`pwapv sweep`: the results file, resume after interruption, bad configs, the command."""

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

import pwapv
import pwapv_jax as pj
from pwapv.cli import main
from pwapv_jax import _evaluate as ev, _sweep as sw


DATA = Path(__file__).parent / "data"
CONTROLLER = DATA / "jax_demo_controller.json"
ROOT = Path(__file__).parent.parent

SMALL = textwrap.dedent("""
    [simulation]
    level = "kinematic"
    t_final = 20.0
    dt = 0.05
    dt_save = 0.5
    chunk_size = 5
    seed = 3
    [convergence]
    window = 5.0
    [initial_conditions]
    sampling = "grid"
    theta = [-2.0, 2.0]
    s1 = [-0.3, 0.3]
    y1 = [-0.5, 0.5]
    counts = { theta = 3, s1 = 2, y1 = 3 }
    [profiles]
    kind = "random"
    count = 2
    n_pieces = 2
""")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    cfg_path = d / "small.toml"
    cfg_path.write_text(SMALL)
    art = pwapv.load_artifact(CONTROLLER)
    return d, cfg_path, sw.load_sweep_config(cfg_path), art, pwapv.artifact_hash(CONTROLLER)


@pytest.fixture(scope="module")
def reference_file(setup):
    d, _, cfg, art, sha = setup
    return sw.sweep(cfg, art, sha, d / "full.nc", progress=False)


def test_file_layout_and_values_match_direct_evaluation(setup, reference_file):
    _, _, cfg, art, sha = setup
    ds = xr.open_dataset(reference_file, engine="h5netcdf")
    assert dict(ds.sizes) == {"profile": 2, "ic": 18, "knot": 4, "chunk": 8}
    assert ds.attrs["artifact_sha256"] == sha
    assert sw.SweepConfig.from_dict(__import__("json").loads(ds.attrs["config"])) == cfg
    assert "jax" in ds.attrs["versions"] and "xarray" in ds.attrs["versions"]
    assert ds["chunk_done"].values.all()
    np.testing.assert_array_equal(np.unique(ds["theta0"].values), [-2.0, 0.0, 2.0])
    # independent: the same pairs through evaluate directly, one pair per profile row
    problem = sw.build_problem(cfg, art)
    loop = pj.ClosedLoop.build(pj.PWAPVController.from_artifact(art),
                               pj.Plant.from_artifact(art), "kinematic")
    for p in range(2):
        got = ev.evaluate(loop, problem.profiles, problem.x0s, np.full(18, p),
                          problem.settings, chunk_size=18)
        for k in ev.METRICS:
            np.testing.assert_array_equal(ds[k].values[p], got[k], err_msg=k)
        np.testing.assert_array_equal(ds["profile_c"].values[p],
                                      np.asarray(problem.profiles.c[p]))
    assert ds["converged"].dtype == bool and ds["switches"].dtype == np.int64
    ds.close()


def test_resume_after_interruption_gives_an_identical_file(setup, reference_file):
    d, _, cfg, art, sha = setup
    out = d / "interrupted.nc"

    def stop(j):
        if j == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sw.sweep(cfg, art, sha, out, progress=False, on_chunk=stop)
    with xr.open_dataset(out, engine="h5netcdf") as part:
        assert part["chunk_done"].values.tolist() == [1, 1, 1, 0, 0, 0, 0, 0]
        assert np.isnan(part["final_error"].values[1]).all()  # not computed yet
    seen = []
    sw.sweep(cfg, art, sha, out, resume=True, progress=False, on_chunk=seen.append)
    assert seen == [3, 4, 5, 6, 7]  # only the missing chunks were computed
    assert out.read_bytes() == Path(reference_file).read_bytes()


def test_resume_after_a_hard_kill_gives_an_identical_file(setup, reference_file):
    """The process dies (os._exit, no cleanup) right after chunk 4 is written."""
    d, cfg_path, cfg, art, sha = setup
    out = d / "killed.nc"
    script = textwrap.dedent(f"""
        import os, jax
        jax.config.update("jax_enable_x64", True)
        import pwapv
        from pwapv_jax import _sweep as sw
        cfg = sw.load_sweep_config({str(cfg_path)!r})
        art = pwapv.load_artifact({str(CONTROLLER)!r})
        def die(j):
            if j == 4:
                os._exit(3)
        sw.sweep(cfg, art, {sha!r}, {str(out)!r}, progress=False, on_chunk=die)
    """)
    res = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 3, res.stderr
    with xr.open_dataset(out, engine="h5netcdf") as part:
        assert part["chunk_done"].values.tolist() == [1, 1, 1, 1, 1, 0, 0, 0]
    rc = main(["sweep", str(cfg_path), "--controller", str(CONTROLLER), "--out", str(out),
               "--resume"])
    assert rc == 0
    assert out.read_bytes() == Path(reference_file).read_bytes()


def test_command_errors(setup, capsys):
    d, cfg_path, *_ = setup
    out = d / "cmd.nc"
    assert main(["sweep", str(cfg_path), "--controller", str(CONTROLLER), "--out",
                 str(out)]) == 0
    assert "converged" in capsys.readouterr().out
    # exists without --resume
    assert main(["sweep", str(cfg_path), "--controller", str(CONTROLLER), "--out",
                 str(out)]) == 2
    assert "exists; pass --resume" in capsys.readouterr().err
    # resume with another config
    other = d / "other.toml"
    other.write_text(SMALL.replace("seed = 3", "seed = 4"))
    assert main(["sweep", str(other), "--controller", str(CONTROLLER), "--out", str(out),
                 "--resume"]) == 2
    assert "[simulation] seed: 3 in the file, 4 now" in capsys.readouterr().err


@pytest.mark.parametrize("change,message", [
    (("level = \"kinematic\"", "level = \"kinetic\""),
     r"\[simulation\] level = 'kinetic': expected one of kinematic, dynamic, actuator"),
    (("chunk_size = 5", "chunk_size = 0"),
     r"\[simulation\] chunk_size = 0: expected a positive integer"),
    (("chunk_size = 5", "chunk_size = \"5\""),
     r"\[simulation\] chunk_size = '5': expected an integer"),
    (("dt = 0.05", "dt = 0.3"), r"\[simulation\] dt = 0.3: expected a step that divides"),
    (("dt = 0.05", "dt = 0.05\ndtype = \"float16\""),
     r"\[simulation\] dtype = 'float16': expected one of float64, float32"),
    (("dt = 0.05", "dt = 0.05\nsaturation = 5.0"),
     r"saturation = 5.0: expected no saturation unless level = \"actuator\""),
    (("seed = 3", "seed = 3\nspeed = 1.0"), r"unknown key \[simulation\] 'speed'"),
    (("seed = 3", "seed = 3\ncpu_devices = 0"),
     r"\[simulation\] cpu_devices = 0: expected \"auto\" or a positive integer"),
    (("seed = 3", "seed = 3\ncpu_devices = \"all\""),
     r"\[simulation\] cpu_devices = 'all': expected \"auto\" or a positive integer"),
    (("seed = 3", "seed = 3\ncpu_devices = 2.0"),
     r"\[simulation\] cpu_devices = 2.0: expected a string or an integer"),
    (("[profiles]", "[profile]"), r"unknown section \[profile\]"),
    (("window = 5.0", "window = 50.0"),
     r"\[convergence\] window = 50.0: expected a number of seconds in \[0, t_final = 20.0\]"),
    (("theta = [-2.0, 2.0]", "theta = [2.0, -2.0]"),
     r"\[initial_conditions\] theta = \[2.0, -2.0\]: expected \[low, high\]"),
    (("counts = { theta = 3, s1 = 2, y1 = 3 }", "counts = { theta = 3, s1 = 2 }"),
     r"counts.y1 = None: expected a positive integer"),
    (("sampling = \"grid\"", "sampling = \"sobol\""), r"sampling = \"sobol\" needs n ="),
    (("sampling = \"grid\"", "sampling = \"sobol\"\nn = 100")
     , r"needs n = <a power of two> \(and no counts\)"),
    (("kind = \"random\"", "kind = \"constant\""),
     r"\[profiles\] curvatures = None: expected a non-empty list"),
    (("kind = \"random\"", "kind = \"thesis\""),
     r"\[profiles\] count = 2: expected 1 with kind = \"thesis\""),
    (("y1 = [-0.5, 0.5]", "y1 = [-0.5, 0.5]\nu = [0.0, 0.2]\nr = [0.0, 0.1]"),
     r"expected no u or r at level \"kinematic\""),
])
def test_bad_configs_have_clear_errors(tmp_path, change, message):
    path = tmp_path / "bad.toml"
    path.write_text(SMALL.replace(*change))
    with pytest.raises(ValueError, match=message):
        sw.load_sweep_config(path)


def test_saturation_step_limit_and_bad_toml(tmp_path, setup):
    *_, art, _ = setup
    text = (SMALL.replace("level = \"kinematic\"", "level = \"actuator\"")
            .replace("dt = 0.05", "dt = 0.05\nsaturation = 5.0"))
    path = tmp_path / "sat.toml"
    path.write_text(text)
    cfg = sw.load_sweep_config(path)
    with pytest.raises(ValueError, match=r"dt = 0.05: expected dt <= 0.000278 s with "
                                         r"saturation on"):
        sw.build_problem(cfg, art)
    path.write_text("[simulation\nlevel = 1")
    with pytest.raises(ValueError, match="is not valid TOML"):
        sw.load_sweep_config(path)


def test_example_config_is_valid():
    cfg = sw.load_sweep_config(ROOT / "experiments" / "sweep.toml")
    assert cfg.simulation["level"] in sw.LEVELS
