"""`pwapv sweep`: the results file, resume after interruption, bad configs, the command."""

import json
import subprocess
import sys
import textwrap
import warnings
from datetime import datetime
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr
from _configs import sweep_toml
from _sweepfiles import assert_same_sweep_file

import pwapv
import pwapv_jax as pj
from pwapv import _sweep_file
from pwapv.cli import main
from pwapv_jax import _evaluate as ev


DATA = Path(__file__).parent / "data"
CONTROLLER = DATA / "jax_demo_controller.json"
ROOT = Path(__file__).parent.parent

SMALL = sweep_toml()


def _utc(text: str) -> datetime:
    """An ISO 8601 time in UTC (the file's `date_created`, a `history` line's time)."""
    t = datetime.fromisoformat(text)
    assert t.utcoffset() is not None and t.utcoffset().total_seconds() == 0, text
    return t


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    cfg_path = d / "small.toml"
    cfg_path.write_text(SMALL)
    art = pwapv.load_artifact(CONTROLLER)
    return d, cfg_path, pwapv.load_sweep_config(cfg_path), art, pwapv.artifact_hash(CONTROLLER)


@pytest.fixture(scope="module")
def reference_file(setup):
    d, _, cfg, art, sha = setup
    return pwapv.sweep(cfg, art, sha, d / "full.nc", progress=False)


@pytest.mark.slow
def test_file_layout_and_values_match_direct_evaluation(setup, reference_file):
    _, _, cfg, art, sha = setup
    with xr.open_dataset(reference_file, engine="h5netcdf") as raw:
        assert dict(raw.sizes) == {"profile": 2, "ic": 18, "knot": 4, "chunk": 8}
        assert raw["chunk_done"].values.all()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a complete file opens without a warning
        ds = pwapv.open_sweep(reference_file, complete=True)
    # the bookkeeping is not ordinary data
    assert dict(ds.sizes) == {"profile": 2, "ic": 18, "knot": 4}
    assert "chunk_done" not in ds.variables and "pair_order" not in ds.attrs
    assert ds.attrs["complete"] == 1
    assert ds.attrs["artifact_sha256"] == sha
    assert pwapv.SweepConfig.from_dict(json.loads(ds.attrs["config"])) == cfg
    assert "jax" in ds.attrs["versions"] and "xarray" in ds.attrs["versions"]
    # one name per axis: the config's [initial_conditions] keys with "_0"
    assert {"theta_0", "s1_0", "y1_0"} <= set(ds.coords)
    np.testing.assert_array_equal(np.unique(ds["theta_0"].values), [-2.0, 0.0, 2.0])
    np.testing.assert_array_equal(np.unique(ds["s1_0"].values), [-0.3, 0.3])
    # independent: the same pairs through evaluate directly, one pair per profile row. The
    # sweep's chunks of 5 straddle the two profiles, these chunks of 18 hold one each, and
    # a chunk of one profile gives the law its rows unbatched (`_evaluate._chunk_fn`): the
    # same numbers to rounding, not bit for bit.
    problem = pj.build_problem(cfg, art)
    loop = pj.ClosedLoop.build(pj.PWAPVController.from_artifact(art),
                               pj.Plant.from_artifact(art), "kinematic")
    for p in range(2):
        got = ev.evaluate(loop, problem.profiles, problem.x0s, np.full(18, p),
                          problem.settings, chunk_size=18)
        for k in ev.METRICS:
            if k in ("failed", "converged", "switches"):
                np.testing.assert_array_equal(ds[k].values[p], got[k], err_msg=k)
            else:
                np.testing.assert_allclose(ds[k].values[p], got[k], rtol=1e-12, atol=1e-14,
                                           err_msg=k)
        np.testing.assert_array_equal(ds["profile_c"].values[p],
                                      np.asarray(problem.profiles.c[p]))
    # the flags are bool; the count decodes to float, so that an unfinished pair can be NaN
    assert ds["converged"].dtype == bool and ds["failed"].dtype == bool
    assert ds["finished"].dtype == bool and ds["finished"].values.all()
    assert ds["switches"].dtype.kind == "f"
    assert set(np.unique(ds["converged"].values)) == {False, True}  # both outcomes occur


@pytest.mark.slow
def test_file_follows_cf_conventions(setup, reference_file):
    with xr.open_dataset(reference_file, engine="h5netcdf") as ds:
        assert ds.attrs["Conventions"].startswith("CF-")
        for name, var in ds.variables.items():
            assert var.attrs.get("long_name"), name
            assert isinstance(var.attrs.get("units"), str), name
        units = {k: ds[k].attrs["units"] for k in ds.variables}
        # the convergence definition in attributes, as numbers and in words
        assert ds.attrs["convergence_theta_tol"] == 0.05  # the documented defaults
        assert ds.attrs["convergence_pos_tol"] == 0.02
        assert ds.attrs["convergence_window"] == 5.0  # SMALL's window
        assert ds.attrs["convergence_include_s1"] == int(pj.INCLUDE_S1)
        assert "include_s1 = true" in ds.attrs["convergence_definition"]
    assert units["theta_0"] == "rad" and units["s1_0"] == "m" and units["y1_0"] == "m"
    assert units["theta_final"] == "rad" and units["y1_final"] == "m"
    assert units["settling_time"] == "s" and units["profile_c"] == "1/m"
    assert "final_error" not in units  # was a norm mixing rad and m


@pytest.mark.parametrize("level,input_units", [
    ("kinematic", "rad2 s-1"),  # ∫ r_des² dt: (rad/s)² s
    ("dynamic", "N2 m2 s"),     # ∫ T_R² + T_L² dt: (N m)² s
    ("actuator", "V2 s"),       # ∫ V_R² + V_L² dt
])
def test_energy_units_follow_the_level(tmp_path, setup, level, input_units):
    *_, art, sha = setup
    path = tmp_path / "level.toml"
    path.write_text(SMALL.replace('level = "kinematic"', f'level = "{level}"'))
    cfg = pwapv.load_sweep_config(path)
    ds = _sweep_file.empty_dataset(cfg, pj.build_problem(cfg, art), sha, None)
    assert ds["energy"].attrs["units"] == input_units
    assert level in ds["energy"].attrs["long_name"]


def test_one_include_s1_default():
    """The config, EvalSettings and the settling time share `INCLUDE_S1`; flipping it is
    always an explicit choice."""
    import inspect

    from pwapv_jax._metrics import settling_time

    cfg = pwapv.SweepConfig.from_dict({"initial_conditions": {
        "theta": [0, 1], "s1": [0, 1], "y1": [0, 1], "counts": {"theta": 1, "s1": 1, "y1": 1}}})
    assert cfg.convergence["include_s1"] is pj.INCLUDE_S1
    assert ev.EvalSettings.make(10.0).include_s1 is pj.INCLUDE_S1
    assert inspect.signature(settling_time).parameters["include_s1"].default is pj.INCLUDE_S1
    # the default is the strict one: a trajectory with s1 outside the tolerance at the end
    # has not settled
    t, x1 = np.arange(3.0), np.array([[0.0, 0.5, 0.0]] * 3)
    assert np.isnan(settling_time(t, x1)) and settling_time(t, x1, include_s1=False) == 0.0


@pytest.mark.slow
def test_resume_after_interruption_gives_an_identical_file(setup, reference_file):
    d, _, cfg, art, sha = setup
    out = d / "interrupted.nc"

    def stop(j):
        if j == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        pwapv.sweep(cfg, art, sha, out, progress=False, on_chunk=stop, command="first run")
    with xr.open_dataset(out, engine="h5netcdf") as part:
        assert part["chunk_done"].values.tolist() == [1, 1, 1, 0, 0, 0, 0, 0]
        assert part.attrs["complete"] == 0
        # exactly the pairs of the 3 chunks written (profile-major, 5 pairs a chunk)
        assert part["finished"].dtype == bool
        assert np.flatnonzero(part["finished"].values.ravel()).tolist() == list(range(15))
        assert not part["converged"].values.ravel()[15:].any()
        created = part.attrs["date_created"]
        assert part.attrs["history"] == f"{created}: first run"
    # 3 chunks of 5 pairs are done out of 2 profiles x 18 initial conditions
    with pytest.warns(UserWarning, match=r"incomplete sweep: 15 of 36 pairs finished \(3 of 8 "
                                         r"chunks\).*--resume"):
        ds = pwapv.open_sweep(out)
    flat = {k: ds[k].values.ravel() for k in ev.METRICS}
    for k in ("switches", "theta_final", "saturation_time"):
        assert np.isnan(flat[k][15:]).all(), k  # not computed yet: NaN, not -1
        assert not np.isnan(flat[k][:15]).any(), k
    for k in ("failed", "converged"):  # bool: False where not computed (finished tells)
        assert ds[k].dtype == bool and not flat[k][15:].any(), k
    with pytest.raises(ValueError, match=r"incomplete sweep: 15 of 36 pairs finished"):
        pwapv.open_sweep(out, complete=True)
    assert ds["finished"].values.ravel().tolist() == [True] * 15 + [False] * 21
    seen = []
    pwapv.sweep(cfg, art, sha, out, resume=True, progress=False, on_chunk=seen.append,
                command="second run")
    assert seen == [3, 4, 5, 6, 7]  # only the missing chunks were computed
    assert_same_sweep_file(out, reference_file)
    done = pwapv.open_sweep(out, complete=True)
    assert done["finished"].values.all()
    lines = done.attrs["history"].split("\n")
    assert lines[0] == f"{created}: first run" and lines[1].endswith(": second run")
    assert done.attrs["date_created"] == created  # the creation, not the resume
    assert _utc(lines[1].split(": ")[0]) >= _utc(created)
    before = out.read_bytes()
    pwapv.sweep(cfg, art, sha, out, resume=True, progress=False, command="third run")
    assert out.read_bytes() == before  # nothing left to compute: no history line either


@pytest.mark.slow
def test_resume_after_a_hard_kill_gives_an_identical_file(setup, reference_file):
    """The process dies (os._exit, no cleanup) right after chunk 4 is written."""
    d, cfg_path, cfg, art, sha = setup
    out = d / "killed.nc"
    script = textwrap.dedent(f"""
        import os, jax
        jax.config.update("jax_enable_x64", True)
        import pwapv
        cfg = pwapv.load_sweep_config({str(cfg_path)!r})
        art = pwapv.load_artifact({str(CONTROLLER)!r})
        def die(j):
            if j == 4:
                os._exit(3)
        pwapv.sweep(cfg, art, {sha!r}, {str(out)!r}, progress=False, on_chunk=die)
    """)
    res = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 3, res.stderr
    with xr.open_dataset(out, engine="h5netcdf") as part:
        assert part["chunk_done"].values.tolist() == [1, 1, 1, 1, 1, 0, 0, 0]
        assert part.attrs["complete"] == 0
    with pytest.warns(UserWarning, match="25 of 36 pairs finished"):
        pwapv.open_sweep(out)
    rc = main(["sweep", str(cfg_path), "--controller", str(CONTROLLER), "--out", str(out),
               "--resume"])
    assert rc == 0
    assert_same_sweep_file(out, reference_file)
    history = pwapv.open_sweep(out, complete=True).attrs["history"].split("\n")
    assert len(history) == 2 and history[1].endswith(
        f"pwapv sweep {cfg_path} --controller {CONTROLLER} --out {out} --resume")


def test_open_sweep_refuses_other_files(tmp_path):
    other = tmp_path / "other.nc"
    xr.Dataset({"x": ("i", np.arange(3.0))}).to_netcdf(other, engine="h5netcdf")
    with pytest.raises(ValueError, match="is not a pwapv sweep file of this format"):
        pwapv.open_sweep(other)
    (tmp_path / "text.nc").write_text("not netCDF")
    with pytest.raises(ValueError, match="cannot read .* as netCDF"):
        pwapv.open_sweep(tmp_path / "text.nc")


@pytest.mark.slow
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
     r"simulation\.level' = 'kinetic': allowed: kinematic, dynamic, actuator"),
    (("chunk_size = 5", "chunk_size = 0"),
     r"simulation\.chunk_size' = 0: must be a positive integer"),
    (("chunk_size = 5", "chunk_size = \"5\""),
     r"simulation\.chunk_size' = '5': must be an integer"),
    (("dt = 0.05", "dt = 0.3"), r"simulation\.dt' = 0.3: must be a step that divides"),
    (("dt = 0.05", "dt = 0.05\ndtype = \"float16\""),
     r"simulation\.dtype' = 'float16': allowed: float64, float32"),
    (("dt = 0.05", "dt = 0.05\nsaturation = 5.0"),
     r"saturation' = 5.0: must not be given unless level = \"actuator\""),
    (("seed = 3", "seed = 3\nspeed = 1.0"),
     r"key 'simulation\.speed' is unknown; did you mean 'seed'"),
    (("dt = 0.05", "dt = 0.05\nintegrator = \"euler\""),
     r"simulation\.integrator' = 'euler': allowed: rk4, exp-motor, dopri8"),
    (("dt = 0.05", "dt = 0.05\nintegrator = \"exp-motor\""),
     r"integrator' = 'exp-motor': must be \"rk4\" or \"dopri8\" unless level = \"actuator\""),
    (("dt = 0.05", "dt = 0.05\ndead_zone = 0.5"),
     r"dead_zone' = 0.5: must not be given unless level = \"actuator\""),
    (("seed = 3", "seed = 3\ncpu_devices = 0"),
     r"simulation\.cpu_devices' = 0: must be \"auto\" or an integer in \[1, 256\]"),
    (("seed = 3", "seed = 3\ncpu_devices = \"all\""),
     r"simulation\.cpu_devices' = 'all': must be \"auto\" or an integer in \[1, 256\]"),
    (("seed = 3", "seed = 3\ncpu_devices = 2.0"),
     r"simulation\.cpu_devices' = 2.0: must be a string or an integer"),
    (("[profiles]", "[profile]"), r"section '\[profile\]' is unknown; did you mean '\[profiles\]'"),
    (("window = 5.0", "window = 50.0"),
     r"convergence\.window' = 50.0: must be a number of seconds in \[0, t_final = 20.0\]"),
    (("theta = [-2.0, 2.0]", "theta = [2.0, -2.0]"),
     r"initial_conditions\.theta' = \[2.0, -2.0\]: must be \[low, high\]"),
    (("counts = { theta = 3, s1 = 2, y1 = 3 }", "counts = { theta = 3, s1 = 2 }"),
     r"counts.y1' = None: must be a positive integer"),
    (("sampling = \"grid\"", "sampling = \"sobol\""), r"sampling' = 'sobol': needs n ="),
    (("sampling = \"grid\"", "sampling = \"sobol\"\nn = 100")
     , r"needs n = <a power of two> \(and no counts\)"),
    (("kind = \"random\"", "kind = \"constant\""),
     r"profiles\.curvatures' = None: must be a non-empty list"),
    (("kind = \"random\"", "kind = \"thesis\""),
     r"profiles\.count' = 2: must be 1 with kind = \"thesis\""),
    (("y1 = [-0.5, 0.5]", "y1 = [-0.5, 0.5]\nu = [0.0, 0.2]\nr = [0.0, 0.1]"),
     r"u' = \[0.0, 0.2\]: must not be given at level \"kinematic\""),
])
def test_bad_configs_have_clear_errors(tmp_path, change, message):
    path = tmp_path / "bad.toml"
    path.write_text(SMALL.replace(*change))
    with pytest.raises(ValueError, match=message):
        pwapv.load_sweep_config(path)


def test_saturation_step_limit_and_bad_toml(tmp_path, setup):
    *_, art, _ = setup
    text = (SMALL.replace("level = \"kinematic\"", "level = \"actuator\"")
            .replace("dt = 0.05", "dt = 0.05\nsaturation = 5.0"))
    path = tmp_path / "sat.toml"
    path.write_text(text)
    cfg = pwapv.load_sweep_config(path)
    with pytest.raises(ValueError, match=r"dt' = 0.05: must be <= 0.000278 s with "
                                         r"saturation on"):
        pj.build_problem(cfg, art)
    path.write_text("[simulation\nlevel = 1")
    with pytest.raises(ValueError, match="is not valid TOML"):
        pwapv.load_sweep_config(path)


def test_saturated_example_builds_with_exp_motor(setup):
    """pwapv/examples/sweep-saturated.toml: exp-motor lifts RK4's dt limit; a negative
    dead-zone is refused."""
    *_, art, _ = setup
    cfg = pwapv.load_sweep_config(ROOT / "pwapv" / "examples" / "sweep-saturated.toml")
    assert (cfg.simulation["integrator"], cfg.simulation["dt"]) == ("exp-motor", 0.01)
    problem = pj.build_problem(cfg, art)
    assert problem.settings.method == "exp-motor" and problem.loop.saturate
    with pytest.raises(ValueError, match=r"dead_zone' = -1.0: must be a width in \[0, 10000\] V"):
        pwapv.SweepConfig.from_dict({**_raw(cfg), "simulation": {**cfg.simulation,
                                                               "dead_zone": -1.0}})


def _raw(cfg):
    return {k: dict(getattr(cfg, k)) for k in ("simulation", "convergence",
                                               "initial_conditions", "profiles",
                                               "validation")}


def test_example_config_is_valid():
    cfg = pwapv.load_sweep_config(ROOT / "pwapv" / "examples" / "sweep.toml")
    assert cfg.simulation["level"] in pj.LEVELS


@pytest.mark.slow
def test_baseline_runs_on_the_same_pairs(setup, tmp_path):
    """`pwapv sweep --baseline soeanto`: the Soeanto law on the controller's robot and the
    config's pairs; its file records the law, and its metrics equal single trajectories of
    `SoeantoLoop` on the same profiles and initial conditions."""
    d, cfg_path, cfg, art, sha = setup
    out = tmp_path / "base.nc"
    assert main(["sweep", str(cfg_path), "--controller", str(CONTROLLER), "--baseline",
                 "soeanto", "--out", str(out)]) == 0
    ds = pwapv.open_sweep(out, complete=True)
    assert json.loads(ds.attrs["config"])["simulation"]["law"] == "soeanto"
    problem = pj.build_problem(pwapv.SweepConfig.from_dict(
        {**json.loads(cfg.to_json()), "simulation": {**cfg.simulation, "law": "soeanto"}}), art)
    assert isinstance(problem.loop, pj.SoeantoLoop)
    loop = pj.SoeantoLoop.build(pj.Plant.from_artifact(art), level="kinematic")
    for p, i in ((0, 0), (1, 7)):
        m = pj.trajectory_metrics(loop, problem.profiles[p], jnp.asarray(problem.x0s[i]),
                                  problem.settings)
        np.testing.assert_allclose(float(ds["y1_final"].values[p, i]), float(m.y1_final),
                                   rtol=0, atol=1e-12)
        assert float(ds["converged"].values[p, i]) == float(m.converged)
