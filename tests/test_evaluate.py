"""Batched evaluation against per-trajectory runs, chunking, padding, failures, float32."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from _reference import NumpyLoop

import pwapv
import pwapv_jax as pj
from pwapv_jax import _evaluate as ev
from pwapv_jax._metrics import settling_time
from pwapv_jax._perturb import Perturbation


DATA = Path(__file__).parent / "data"
ROOT = Path(__file__).parent.parent


@pytest.fixture(scope="module")
def parts():
    art = pwapv.load_artifact(DATA / "jax_demo_controller.json")
    return pj.PWAPVController.from_artifact(art), pj.Plant.from_artifact(art)


@pytest.fixture(scope="module")
def profiles():
    return [pj.random_profile(s, 40.0, -1.0, 1.0, 2.0, n_pieces=3) for s in range(3)]


def step_peaks(loop, fine):
    """peak_r, peak_T, peak_V of a trajectory saved at every step (`fine`, dt_save = dt),
    in numpy from its states and outputs: the maxima over every integration step."""
    x, inputs = np.asarray(fine.x), np.asarray(fine.inputs)
    level = loop.level
    # the applied r_des at the kinematic level (the held one under a hold)
    r = inputs[:, 0] if level == "kinematic" else x[:, loop.state_names.index("r")]
    return {
        "peak_r": float(np.abs(r).max()),
        "peak_T": (np.nan if level == "kinematic" else
                   float(np.abs(inputs if level == "dynamic" else x[:, :2]).max())),
        "peak_V": float(np.abs(inputs).max()) if level == "actuator" else np.nan,
    }


def reference_metrics(loop, traj, settings, fine=None):
    """The metrics of one solve_rk4 trajectory, computed in numpy from its samples; with
    `fine`, the same trajectory saved at every step, the peaks from it (`step_peaks`)."""
    t, x = np.asarray(traj.t), np.asarray(traj.x)
    inputs, region = np.asarray(traj.inputs), np.asarray(traj.region)
    x1 = x[:, -3:].copy()
    x1[:, 0] = np.pi - np.mod(np.pi - x1[:, 0], 2 * np.pi)
    th, pos = float(settings.theta_tol), float(settings.pos_tol)
    ok = (np.abs(x1[:, 0]) <= th) & (np.abs(x1[:, 2]) <= pos) & (np.abs(x1[:, 1]) <= pos)
    failed = not (np.all(np.isfinite(x)) and np.all(np.isfinite(inputs)))
    in_window = t >= t[-1] - float(settings.window)
    dts = t[1] - t[0]
    level = loop.level
    r = np.asarray(traj.r_des) if level == "kinematic" else x[:, -4]
    power = (inputs ** 2).sum(axis=1)
    return {
        "failed": failed,
        "converged": (not failed) and bool(ok[in_window].all()),
        "settling_time": settling_time(t, x1, th, pos),
        "theta_final": float(x1[-1, 0]),
        "s1_final": float(x1[-1, 1]),
        "y1_final": float(x1[-1, 2]),
        "peak_r": float(np.abs(r).max()),
        "peak_T": (np.nan if level == "kinematic" else
                   float(np.abs(inputs if level == "dynamic" else x[:, :2]).max())),
        "peak_V": float(np.abs(inputs).max()) if level == "actuator" else np.nan,
        "energy": float(np.sum(dts / 2 * (power[1:] + power[:-1]))),
        "switches": int(np.sum(region[1:] != region[:-1])),
        "saturation_time": float(np.asarray(traj.saturated)[:-1].sum() * dts),
    } | ({} if fine is None else step_peaks(loop, fine))


def _pairs(n, seed=0, n_prof=3):
    rng = np.random.default_rng(seed)
    x0s = rng.uniform([-np.pi, -0.5, -0.8], [np.pi, 0.5, 0.8], (n, 3))
    return x0s, rng.integers(0, n_prof, n)


@pytest.mark.parametrize("level,v_max,t_final,dt,dt_save", [
    ("kinematic", None, 40.0, 0.05, 0.5),  # the fast tier's check of evaluate
    # clipping un-cancels the motor's electrical pole (R_a/L_a = 1e4 1/s): tiny steps
    pytest.param("actuator", 0.3, 0.5, 1e-4, 0.01, marks=pytest.mark.slow),
])
def test_batched_equals_per_trajectory(parts, profiles, level, v_max, t_final, dt, dt_save):
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, level, "thesis", v_max=v_max)
    settings = ev.EvalSettings.make(t_final, dt, dt_save, window=0.2 * t_final)
    x0s, pidx = _pairs(5)
    got = ev.evaluate(loop, ev.stack_profiles(profiles), x0s, pidx, settings, chunk_size=4)
    for b in range(len(x0s)):
        prof = profiles[pidx[b]]
        traj = pj.simulate(loop, prof, jnp.asarray(x0s[b]), t_final, dt_save=dt_save,
                           method="rk4", dt=dt)
        fine = pj.simulate(loop, prof, jnp.asarray(x0s[b]), t_final, dt_save=dt,
                           method="rk4", dt=dt)
        ref = reference_metrics(loop, traj, settings, fine)
        for key, want in ref.items():
            np.testing.assert_allclose(got[key][b], want, rtol=1e-8, atol=1e-10,
                                       err_msg=f"{level} pair {b} metric {key}")
    if level == "kinematic":  # the set is not trivial: switches and both outcomes occur
        assert got["switches"].max() >= 1
    if v_max is not None:
        assert got["saturation_time"].max() > 0
        assert np.all(got["peak_V"] <= v_max + 1e-12)


def _numpy_r_des(art, profile, ts, xs):
    """(T,): the kinematic law r_des (5.5) of the numpy reference (`_reference.NumpyLoop`,
    independent of the package's law) at the states `xs` [θ, s1, y1] at times `ts` on
    `profile`."""
    ref = NumpyLoop(art)
    pt, pc = np.asarray(profile.t), np.asarray(profile.c)
    return np.array([ref.law(x, np.interp(t, pt, pc))[2] for t, x in zip(ts, xs, strict=True)])


# A pulse of c(t) from 1.234 s to 1.434 s (knots off the step grid): r_des peaks with it,
# between the samples at 1.0 s and 1.5 s
PULSE = pj.CurvatureProfile(jnp.array([0.0, 1.234, 1.334, 1.434, 4.0]),
                            jnp.array([0.0, 0.0, 0.8, 0.0, 0.0]))
X0_PEAKS = np.array([[0.0, 0.0, 0.0], [0.3, 0.1, -0.2]])  # on the path; off it


@pytest.mark.slow
def test_peaks_are_maxima_over_every_step(parts):
    """peak_r is the maximum over every RK4 step's start, t_final included: it equals the
    numpy reference's law (independent of the package's) on the states of the same run
    saved at every step, and the run's own saved r_des; it is at least the maximum over
    the 0.5 s samples, and above it where the peak falls between samples."""
    art = pwapv.load_artifact(DATA / "jax_demo_controller.json")
    loop = pj.ClosedLoop.build(*parts, "kinematic")
    dt, dt_save, t_final = 0.01, 0.5, 4.0
    settings = ev.EvalSettings.make(t_final, dt, dt_save, window=1.0)
    got = ev.evaluate(loop, ev.stack_profiles([PULSE]), X0_PEAKS, np.zeros(2, int), settings,
                      chunk_size=2)
    every = round(dt_save / dt)
    for b in range(2):
        fine = pj.simulate(loop, PULSE, jnp.asarray(X0_PEAKS[b]), t_final, dt_save=dt,
                           method="rk4", dt=dt)
        t = np.asarray(fine.t)
        assert t.size == round(t_final / dt) + 1  # every step's start, and t_final
        r_ref = np.abs(_numpy_r_des(art, PULSE, t, np.asarray(fine.x)))
        np.testing.assert_allclose(got["peak_r"][b], r_ref.max(), rtol=1e-9)
        np.testing.assert_allclose(got["peak_r"][b], np.abs(np.asarray(fine.inputs)).max(),
                                   rtol=1e-12)
        assert got["peak_r"][b] >= r_ref[::every].max() * (1 - 1e-12)
        if b == 0:  # on the path at t = 0: the pulse's peak, between the samples
            assert 1.234 < t[r_ref.argmax()] < 1.5
            assert got["peak_r"][b] > 1.2 * r_ref[::every].max()


@pytest.mark.slow
def test_held_peaks_are_the_applied_command(parts):
    """Under a zero-order hold (control_rate 20 Hz: the command is computed every 5 steps
    of 0.01 s and held) peak_r is the largest applied (held) command: the numpy reference's
    law at the control instants' states, which the run saved at every instant gives; above
    the maximum over the 0.5 s samples where the peak falls between them."""
    art = pwapv.load_artifact(DATA / "jax_demo_controller.json")
    held = pj.ClosedLoop.build(*parts, "kinematic").perturbed(
        Perturbation.make(control_rate=20.0))
    dt, t_final = 0.01, 4.0
    settings = ev.EvalSettings.make(t_final, dt, 0.5, window=1.0)
    got = ev.evaluate(held, ev.stack_profiles([PULSE]), X0_PEAKS, np.zeros(2, int), settings,
                      chunk_size=2)
    for b in range(2):
        at_instants = pj.simulate(held, PULSE, jnp.asarray(X0_PEAKS[b]), t_final,
                                  dt_save=0.05, method="rk4", dt=dt)
        t, x = np.asarray(at_instants.t), np.asarray(at_instants.x)
        applied = np.abs(_numpy_r_des(art, PULSE, t, x))  # held over the 5 steps after t
        np.testing.assert_allclose(got["peak_r"][b], applied.max(), rtol=1e-9)
        np.testing.assert_allclose(got["peak_r"][b],
                                   np.abs(np.asarray(at_instants.inputs)).max(), rtol=1e-12)
        if b == 0:
            assert got["peak_r"][b] > 1.2 * applied[::10].max()


@pytest.mark.slow
# The actuator level once (one profile: the law's rows unbatched); three profiles at the
# dynamic level, whose law reads ċ as the actuator's does (two actuator-level cases took
# 51 s each, mostly compiling)
@pytest.mark.parametrize(("level", "n_prof"), [("kinematic", 3), ("kinematic", 1),
                                               ("dynamic", 3), ("actuator", 1)])
def test_shared_curvature_tables_equal_the_single_trajectory_function(parts, profiles, level,
                                                                      n_prof):
    """`evaluate` evaluates c(t) once per profile of a chunk (and with one profile in the
    chunk gives the law its rows unbatched, `_chunk_fn`); `trajectory_metrics` once per
    trajectory: the same numbers."""
    import jax

    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, level, k_vel=1.0, k_torque=1.0)
    settings = ev.EvalSettings.make(20.0, 0.05, 0.5, window=5.0)
    x0s, pidx = _pairs(9, seed=4, n_prof=n_prof)
    batch = ev.stack_profiles(profiles)
    got = ev.evaluate(loop, batch, x0s, pidx, settings, chunk_size=4)
    one = jax.jit(jax.vmap(lambda x0, i: ev.trajectory_metrics(loop, batch[i], x0, settings)))
    want = one(jnp.asarray(x0s), jnp.asarray(pidx)).to_numpy()
    # XLA vectorises the two programs differently, so the last bits differ, and 400 steps
    # of a switching loop amplify that (measured: 3e-12 relative at the actuator level)
    for key in ev.METRICS:
        np.testing.assert_allclose(got[key], want[key], rtol=1e-9, atol=1e-12, err_msg=key)
    for key in ("failed", "converged", "switches"):
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    assert len(np.unique(pidx)) == n_prof and got["switches"].max() >= 1


@pytest.mark.slow
def test_chunking_and_padding_change_nothing(parts, profiles):
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, "kinematic")
    settings = ev.EvalSettings.make(40.0, 0.05, 0.5)
    x0s, pidx = _pairs(23, seed=1)
    batch = ev.stack_profiles(profiles)
    base = ev.evaluate(loop, batch, x0s, pidx, settings, chunk_size=23)
    for size in (5, 16):  # padded last chunks of 3 and 7 members
        other = ev.evaluate(loop, batch, x0s, pidx, settings, chunk_size=size)
        for key in ev.METRICS:
            np.testing.assert_array_equal(other[key], base[key], err_msg=f"{key}, {size}")


@pytest.mark.slow
def test_one_executable_serves_every_chunk(parts, profiles, count_traces):
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, "kinematic")
    # a horizon no other test uses, so that the first call must trace
    settings = ev.EvalSettings.make(10.5, 0.05, 0.5, window=5.0)
    x0s, pidx = _pairs(25, seed=2)
    with count_traces("_chunk_fn") as traces:
        ev.evaluate(loop, ev.stack_profiles(profiles), x0s, pidx, settings, chunk_size=11)
    assert len(traces) == 1  # 3 chunks (the last padded), traced once
    with count_traces("_chunk_fn") as traces:
        # a new tunable value (array field) does not retrace
        tighter = ev.EvalSettings.make(10.5, 0.05, 0.5, theta_tol=0.01, window=5.0)
        ev.evaluate(loop, ev.stack_profiles(profiles), x0s, pidx, tighter, chunk_size=11)
        assert len(traces) == 0
        # a new step count (static field) does, so the counter can see a retrace
        longer = ev.EvalSettings.make(11.0, 0.05, 0.5, window=5.0)
        ev.evaluate(loop, ev.stack_profiles(profiles), x0s, pidx, longer, chunk_size=11)
        assert len(traces) == 1


@pytest.mark.slow
def test_nan_trajectories_are_failed_not_dropped(parts, profiles):
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, "kinematic")
    settings = ev.EvalSettings.make(10.0, 0.05, 0.5, window=10.0)
    x0s, pidx = _pairs(6, seed=3)
    pidx[1] = 1
    x0s[0] = 0.0  # at rest on the path: converged at once
    bad = x0s.copy()
    bad[2, 1] = np.nan
    bad[4, 0] = np.inf
    batch = ev.stack_profiles(profiles)
    good = ev.evaluate(loop, batch, x0s, pidx, settings, chunk_size=4)
    got = ev.evaluate(loop, batch, bad, pidx, settings, chunk_size=4)
    assert got["failed"].tolist() == [False, False, True, False, True, False]
    assert not got["converged"][[2, 4]].any()
    assert got["converged"][0] and got["settling_time"][0] == 0.0
    assert np.isnan(got["settling_time"][[2, 4]]).all()
    for key in ev.METRICS:  # the others are untouched
        np.testing.assert_array_equal(got[key][[0, 1, 3, 5]], good[key][[0, 1, 3, 5]])
    # a trajectory that turns NaN during the run (profile 1's curvature is NaN after 2 s) is
    # failed too, and only the pairs on that profile are
    poisoned = ev.ProfileBatch(
        batch.t.at[1].set(jnp.array([0.0, 2.0, 4.0, 6.0, 8.0, 40.0])),
        batch.c.at[1].set(jnp.array([0.0, 0.0, jnp.nan, 0.0, 0.0, 0.0])))
    late = ev.evaluate(loop, poisoned, x0s, pidx, settings, chunk_size=4)
    assert late["failed"].tolist() == (pidx == 1).tolist() and (pidx == 1).any()
    assert not late["converged"][pidx == 1].any()


@pytest.mark.slow
def test_float32_is_validated_against_float64(parts, profiles):
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, "kinematic")
    settings = ev.EvalSettings.make(40.0, 0.05, 0.5)
    x0s, pidx = _pairs(16, seed=4)
    batch = ev.stack_profiles(profiles)
    a = ev.evaluate(loop, batch, x0s, pidx, settings, chunk_size=16)
    b = ev.evaluate(loop, batch, x0s, pidx, settings, chunk_size=16, dtype="float32")
    diff = np.abs(a["y1_final"] - b["y1_final"])
    assert 0 < diff.max() < 1e-3  # really float32, and close
    report = ev.validate_dtype(loop, batch, x0s, pidx, settings, subset=8, chunk_size=8)
    assert report["n"] == 8 and report["converged_agreement"] == 1.0
    assert 0 < report["max_pos_final_diff"] < 1e-3
    assert report["max_theta_final_diff"] < 1e-3


# libraries that `import pwapv, pwapv_jax` must not load (each is imported where it is used)
LAZY = ("diffrax", "optax", "optimistix", "lineax", "scipy", "matplotlib", "xarray", "h5netcdf",
        "optuna", "rich", "cvxpy")


def test_lazy_names_resolve_on_first_access():
    from pwapv_jax import _refine

    assert {"refine_gains", "surrogate"} <= set(dir(pj))
    assert pj.refine_gains is _refine.refine_gains and pj.surrogate is _refine.surrogate
    with pytest.raises(AttributeError, match="has no attribute 'no_such_name'"):
        pj.no_such_name  # noqa: B018


@pytest.mark.slow
def test_float64_without_x64_is_an_error():
    """With JAX's x64 off (a fresh process; this one has it on, see conftest.py), float64 is
    refused instead of silently computed in float32, float32 still runs, and importing the
    library does not switch x64 on."""
    script = textwrap.dedent(f"""
        import sys
        import jax, numpy as np
        import pwapv, pwapv_jax as pj
        from pwapv_jax import _evaluate as ev
        assert not jax.config.jax_enable_x64, "the library switched x64 on"
        print("loaded at import:", sorted(m for m in {LAZY!r} if m in sys.modules))
        art = pwapv.load_artifact({str(DATA / "jax_demo_controller.json")!r})
        loop = pj.ClosedLoop.build(pj.PWAPVController.from_artifact(art),
                                   pj.Plant.from_artifact(art), "kinematic")
        batch = ev.stack_profiles([pj.random_profile(0, 10.0, -1.0, 1.0, 2.0, n_pieces=2)])
        s = ev.EvalSettings.make(10.0, 0.05, 0.5, window=5.0)
        x0s, pidx = np.full((2, 3), 0.1), np.zeros(2, int)
        for name, call in (
                ("evaluate", lambda: ev.evaluate(loop, batch, x0s, pidx, s)),
                ("validate_dtype", lambda: ev.validate_dtype(loop, batch, x0s, pidx, s))):
            try:
                call()
            except ValueError as err:
                print(name, "raised:", err)
            else:
                print(name, "ran")
        out = ev.evaluate(loop, batch, x0s, pidx, s, dtype="float32")
        print("float32 ran:", bool(np.isfinite(out["y1_final"]).all()))
        import pathlib, tempfile
        cfg = pwapv.load_sweep_config({str(ROOT / "pwapv" / "examples" / "sweep.toml")!r})
        out = pathlib.Path(tempfile.mkdtemp()) / "x.nc"
        try:
            pwapv.sweep(cfg, art, "sha", out, progress=False)
        except ValueError as err:
            print("sweep raised:", err, "| file made:", out.exists())
    """)
    env = {**os.environ, "JAX_ENABLE_X64": "0", "JAX_PLATFORMS": "cpu"}
    res = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    lines = res.stdout.splitlines()
    for name in ("evaluate", "validate_dtype", "sweep"):
        line = next(x for x in lines if x.startswith(name + " "))
        assert line.startswith(f"{name} raised: dtype = 'float64' needs JAX's 64-bit mode, "
                               f"which is off"), line
        assert "jax_enable_x64" in line and "dtype = 'float32'" in line
    assert "float32 ran: True" in lines
    # issue 14: the import loads none of the optional heavy libraries (they cost seconds)
    assert "loaded at import: []" in lines
    assert lines[-1].endswith("| file made: False")  # refused before the long computation


@pytest.mark.slow
def test_bad_settings_have_clear_errors(parts, profiles):
    with pytest.raises(ValueError, match="dt: expected a step that divides dt_save = 0.5"):
        ev.EvalSettings.make(10.0, 0.3, 0.5)
    with pytest.raises(ValueError, match="dt_save: expected an interval that divides"):
        ev.EvalSettings.make(10.0, 0.05, 0.3)
    with pytest.raises(ValueError, match="window: expected 0 <= window <= t_final"):
        ev.EvalSettings.make(10.0, 0.05, 0.5, window=20.0)
    ctl, plant = parts
    loop = pj.ClosedLoop.build(ctl, plant, "kinematic")
    s = ev.EvalSettings.make(10.0, 0.05, 0.5, window=5.0)
    batch = ev.stack_profiles(profiles)
    with pytest.raises(ValueError, match="dtype: expected one of"):
        ev.evaluate(loop, batch, np.zeros((2, 3)), np.zeros(2, int), s, dtype="float16")
    with pytest.raises(ValueError, match=r"profile_index: expected integers in \[0, 2\]"):
        ev.evaluate(loop, batch, np.zeros((2, 3)), np.array([0, 3]), s)
    with pytest.raises(ValueError, match="same number of knots"):
        ev.stack_profiles([profiles[0], pj.thesis_profile()])
