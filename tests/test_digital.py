"""Measurement noise and digital control (zero-order hold) of issue 13, against an
independent scipy simulation that integrates interval by interval with the held values.

The references: `_reference.solve_held` (scipy DOP853 between the sample instants) on the
numpy loop `NumpyLoop` (PWAPV law, design robot) or on a numpy robot under the Soeanto law
(the JAX baseline's law, which tests/test_baseline.py checks: here what is compared is the
holding and the plant). The noise of hold interval k is re-derived from its specification:
std ∘ normal(fold_in(fold_in(PRNGKey(seed), pair), k)). Scaled state error:
|x − x_ref| / max |x_ref| per state at t_final.
"""

import dataclasses
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomllib
from _reference import NumpyLoop, solve_held
from _sweepfiles import assert_same_sweep_file

import pwapv
import pwapv_jax as pj
from pwapv import _sweep_file
from pwapv_jax._closed_loop import backstep_voltages
from pwapv_jax._perturb import draw_perturbations, NOISE_CHANNELS, Perturbation


DATA = Path(__file__).parent / "data"
CONTROLLER = DATA / "jax_demo_controller.json"
C = 0.5  # constant curvature: no knot inside the horizon
T_FINAL = 4.0
DT = 0.01
# RK4 at dt = 0.01 s inside each hold interval (smooth there) against DOP853 at rtol 1e-11:
# the bound
TOL = 1e-6
NOISE = {"theta": 0.02, "s1": 0.01, "y1": 0.01, "u": 0.002, "r": 0.01}
X1_0 = np.array([0.3, 0.1, -0.2])


@pytest.fixture(scope="module")
def art():
    return pwapv.load_artifact(CONTROLLER)


def _noise_of(names, noise, seed, pair=0):
    """noise(k) of the specification, in the state layout `names`."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed), pair)
    std = np.array([noise.get(n, 0.0) for n in names])
    return lambda k: std * np.asarray(jax.random.normal(jax.random.fold_in(key, k),
                                                        (len(names),)))


def _numpy_plant(ref, level):
    """plant(t, x, command) of the design robot under the level's command (numpy)."""
    if level == "kinematic":
        return lambda t, x, r: ref.kin(x, ref.speed, r, C)
    if level == "dynamic":
        return lambda t, x, T: ref.body(T, x, C)

    def actuator(t, x, V):
        u, r = x[2], x[3]
        phi = np.array([u + ref.ch * r, u - ref.ch * r]) / ref.rw
        T_dot = ref.Km / ref.La * (V - ref.Ra * x[:2] / ref.Km - ref.Kb * phi)
        return np.concatenate([T_dot, ref.body(x[:2], x[2:], C)[:2],
                               ref.kin(x[4:], u, r, C)])
    return actuator


def _numpy_law(ref, level):
    return {"kinematic": lambda x, t: ref.law(x, C)[2],
            "dynamic": lambda x, t: ref.torques(x, C, 0.0)[0],
            "actuator": lambda x, t: ref.voltages(x, C, 0.0)[0]}[level]


CASES = [  # (level, noise, noise rate, control rate, seed)
    ("kinematic", NOISE, 10.0, None, 3),
    ("kinematic", {}, None, 20.0, 0),
    ("kinematic", NOISE, 10.0, 20.0, 4),
    ("dynamic", NOISE, 10.0, 20.0, 6),
]


@pytest.mark.slow
@pytest.mark.parametrize("level, noise, f_n, f_c, seed", CASES)
def test_held_noise_and_command_match_scipy(art, level, noise, f_n, f_c, seed):
    loop = pj.ClosedLoop.from_artifact(art, level, "exact")
    pert = Perturbation.make(noise={k: v for k, v in noise.items() if k in loop.state_names},
                             noise_rate=f_n, control_rate=f_c, noise_seed=seed)
    prof = pj.CurvatureProfile(jnp.array([0.0, T_FINAL]), jnp.array([C, C]))
    x0 = np.asarray(loop.initial_state(jnp.asarray(X1_0), prof))
    tr = pj.simulate(loop.perturbed(pert), prof, x0, T_FINAL, dt_save=0.5, method="rk4",
                     dt=DT)
    ref = NumpyLoop(art, "exact")
    # Perturbation.make's key is PRNGKey(seed) itself (trajectory "0" of no batch)
    key = jax.random.PRNGKey(seed)
    std = np.array([noise.get(n, 0.0) for n in loop.state_names])
    nz = (lambda k: std * np.asarray(jax.random.normal(jax.random.fold_in(key, k),
                                                       (len(std),)))) if noise else None
    x_ref, scale = solve_held(_numpy_plant(ref, level), _numpy_law(ref, level), x0, T_FINAL,
                              noise=nz, noise_period=1 / f_n if f_n else np.inf,
                              control_period=None if f_c is None else 1 / f_c)
    err = np.abs(np.asarray(tr.x)[-1] - x_ref) / scale
    print(f"{level} noise {bool(noise)} f_c {f_c}: scaled error {err.max():.3g}")
    assert err.max() < TOL
    # the perturbation matters: far from the continuous, noise-free loop
    x_cont, _ = solve_held(_numpy_plant(ref, level), _numpy_law(ref, level), x0, T_FINAL)
    assert (np.abs(x_cont - x_ref) / scale).max() > 100 * TOL


@pytest.mark.slow
def test_soeanto_and_sweep_path_hold_the_same_samples(art):
    """The baseline at the dynamic level under noise and a hold: scipy on a numpy robot with
    the baseline's law; and `evaluate` (the sweep's block path, per-pair keys) equals
    `simulate` (solve_rk4) of each pair's loop."""
    plant = pj.Plant.from_artifact(art)
    loop = pj.SoeantoLoop.build(plant, level="dynamic")
    ref = NumpyLoop(art, "exact")
    torques = jax.jit(lambda x: loop.torque_law(x, C, 0.0))
    k1 = float(loop.k1)

    def robot(t, x, T):
        u, r, x1 = x[0], x[1], x[2:5]
        sd = u * np.cos(x1[0]) + k1 * x1[1]
        th, s1, y1 = x1
        return np.array([(T[0] + T[1]) / (ref.M * ref.rw),
                         ref.ch * (T[0] - T[1]) / (ref.I * ref.rw), r - C * sd,
                         u * np.cos(th) + C * sd * y1 - sd,
                         u * np.sin(th) - C * sd * s1, sd])

    # the hold holds ṡ too: the plant's target moves at the held speed
    def robot_held(t, x, h):
        f = robot(t, x, h[:2])
        sd, (u, r, th, s1, y1) = h[2], x[:5]
        f[2:] = [r - C * sd, u * np.cos(th) + C * sd * y1 - sd, u * np.sin(th) - C * sd * s1, sd]
        return f

    def law(xm, t):
        u, x1 = xm[0], xm[2:5]
        return np.append(np.asarray(torques(jnp.asarray(xm))), u * np.cos(x1[0]) + k1 * x1[1])

    prof = pj.CurvatureProfile(jnp.array([0.0, T_FINAL]), jnp.array([C, C]))
    pairs = draw_perturbations(2, 11, {}, "fixed", noise=NOISE, noise_rate=10.0,
                               control_rate=20.0)
    x0s = np.array([[0.3, 0.1, -0.2], [-0.2, 0.05, 0.1]])
    settings = pj.EvalSettings.make(T_FINAL, DT, 0.5, window=1.0)
    m = pj.evaluate(loop, pj.stack_profiles([prof]), x0s, np.zeros(2, int), settings,
                    chunk_size=2, perturbations=pairs)
    for b in range(2):
        lp = loop.perturbed(pairs[b])
        x0 = np.asarray(loop.initial_state(jnp.asarray(x0s[b]), prof))
        tr = pj.simulate(lp, prof, x0, T_FINAL, dt_save=0.5, method="rk4", dt=DT)
        got = np.asarray(tr.x)[-1]
        np.testing.assert_allclose([m["theta_final"][b], m["s1_final"][b], m["y1_final"][b]],
                                   got[2:5], atol=1e-12)
        nz = _noise_of(loop.state_names, NOISE, 11, b)
        x_ref, scale = solve_held(robot_held, law, x0, T_FINAL, noise=nz, noise_period=0.1,
                                  control_period=0.05)
        err = np.abs(got - x_ref) / scale
        print(f"soeanto pair {b}: scaled error {err.max():.3g}")
        assert err.max() < TOL


@pytest.mark.slow
def test_evaluate_takes_an_already_perturbed_loop(art):
    """`evaluate(loop.perturbed(p), ...)` simulates that robot (noise and hold included) for
    every pair: equal to `simulate` of the perturbed loop per pair (the held-step solve,
    checked against scipy above); a perturbation both on the loop and per pair, or a batch on
    the loop, is an error naming which."""
    loop = pj.ClosedLoop.from_artifact(art, "kinematic", "exact")
    pert = Perturbation.make(noise={"theta": 0.02, "y1": 0.01}, noise_rate=10.0,
                             control_rate=20.0, noise_seed=5, slip=0.002)
    prof = pj.CurvatureProfile(jnp.array([0.0, T_FINAL]), jnp.array([C, C]))
    x0s = np.array([[0.3, 0.1, -0.2], [-0.2, 0.05, 0.1]])
    settings = pj.EvalSettings.make(T_FINAL, DT, 0.5, window=1.0)
    args = (pj.stack_profiles([prof]), x0s, np.zeros(2, int), settings)
    m = pj.evaluate(loop.perturbed(pert), *args, chunk_size=2)
    for b in range(2):
        tr = pj.simulate(loop.perturbed(pert), prof, x0s[b], T_FINAL, dt_save=0.5,
                         method="rk4", dt=DT)
        np.testing.assert_allclose([m["theta_final"][b], m["s1_final"][b], m["y1_final"][b]],
                                   np.asarray(tr.x)[-1, :3], atol=1e-12)
    design = pj.evaluate(loop, *args, chunk_size=2)
    assert np.abs(design["y1_final"] - m["y1_final"]).max() > 1e-4  # the noise matters
    pairs = pert.repeat(2)
    with pytest.raises(ValueError, match="found both"):
        pj.evaluate(loop.perturbed(pert), *args, perturbations=pairs)
    with pytest.raises(ValueError, match="found a batch of size 2"):
        pj.evaluate(loop.perturbed(pairs), *args)
    with pytest.raises(ValueError, match="Perturbation.repeat: expected one trajectory's "
                                         "values, found a batch of size 2"):
        pairs.repeat(3)


def test_noise_is_seeded_and_has_its_statistics():
    """Same key, same samples; another key, others; over 4000 intervals each channel's
    mean is 0 ± 4σ/√n and its standard deviation σ ± 4σ/√(2n) (normal: the sample
    standard deviation's own deviation is σ/√(2n)); a sample is held for exactly 1/f_n:
    equal at every step start inside its interval, new at the next."""
    names = ("u", "r", "theta", "s1", "y1", "s")
    noise = {"theta": 0.02, "s1": 0.01, "y1": 0.03, "u": 0.002, "r": 0.05}
    a = Perturbation.make(noise=noise, noise_rate=10.0, noise_seed=1)
    b = Perturbation.make(noise=noise, noise_rate=10.0, noise_seed=1)
    other = Perturbation.make(noise=noise, noise_rate=10.0, noise_seed=2)
    dt, n = 0.01, 4000
    draw = jax.jit(jax.vmap(lambda p, t: p.at_step(t, dt, names).held_noise, (None, 0)))
    starts = jnp.arange(n) * 0.1  # one step start per interval
    # hold: the ten step starts k·0.1 + i·0.01 (i = 0..9) read sample k; i = 10 reads k + 1
    ts = (jnp.arange(50)[:, None] * 0.1 + jnp.arange(11)[None] * dt).ravel()
    # one call (one compile) per perturbation for both sets of times
    za, zb, zo = (np.asarray(draw(p, jnp.concatenate([starts, ts]))) for p in (a, b, other))
    z = za[n:].reshape(50, 11, -1)
    za, zb, zo = za[:n], zb[:n], zo[:n]
    np.testing.assert_array_equal(za, zb)
    assert not np.allclose(za, zo)
    std = np.array([noise.get(k, 0.0) for k in names])
    assert np.all(za[:, -1] == 0)  # the target's s is a controller state: never noisy
    for j in range(5):
        assert abs(za[:, j].mean()) < 4 * std[j] / np.sqrt(n)
        assert abs(za[:, j].std() - std[j]) < 4 * std[j] / np.sqrt(2 * n)
    np.testing.assert_array_equal(z[:, :10], np.broadcast_to(z[:, :1], z[:, :10].shape))
    np.testing.assert_array_equal(z[:-1, 10], z[1:, 0])
    assert np.all(np.abs(z[:-1, 10] - z[:-1, 0])[:, :5] > 0)
    assert set(NOISE_CHANNELS) >= set(noise)


@pytest.mark.slow
def test_hold_is_the_continuous_law_to_first_order_in_its_period(art):
    """A zero-order hold of period T_c differs from the continuous loop by O(T_c): at
    dt = 0.01 s with f_c = 1/dt (held over each step: RK4 then sees a forward-Euler law) and
    f_c = 1/(2·dt) the difference halves with T_c. (The continuous loop and both holds share
    one step, so the two held runs share one compiled loop: the period is an array.)"""
    loop = pj.ClosedLoop.from_artifact(art, "kinematic", "exact")
    prof = pj.CurvatureProfile(jnp.array([0.0, T_FINAL]), jnp.array([C, C]))
    b = np.asarray(pj.simulate(loop, prof, jnp.asarray(X1_0), T_FINAL, dt_save=0.5,
                               method="rk4", dt=DT).x)
    diffs = []
    for period in (2 * DT, DT):
        held = loop.perturbed(Perturbation.make(control_rate=1 / period))
        a = pj.simulate(held, prof, jnp.asarray(X1_0), T_FINAL, dt_save=0.5, method="rk4",
                        dt=DT)
        diffs.append(np.abs(np.asarray(a.x) - b).max() / np.abs(b).max())
    print(f"ZOH at T_c = 0.02, 0.01 s against the continuous law: {diffs}")
    assert diffs[0] < 0.05
    assert 1.7 < diffs[0] / diffs[1] < 2.3

BASE = """
    [simulation]
    level = "{level}"
    t_final = 4.0
    dt = 0.01
    dt_save = 0.5
    chunk_size = 2
    sharding = "none"
    [convergence]
    window = 1.0
    [initial_conditions]
    theta = [-0.4, 0.3]
    s1 = [0.1, 0.1]
    y1 = [-0.2, -0.2]
    counts = {{ theta = 2, s1 = 1, y1 = 1 }}
    [profiles]
    kind = "constant"
    curvatures = [0.5]
    [perturbation]
"""
BAD = [
    ("kinematic", "noise_theta = -0.1\nnoise_rate = 10.0",
     r"'perturbation.noise_theta' = -0.1: must be a standard deviation in \[0, 1000\] rad"),
    ("kinematic", "noise_theta = 0.1", r"'perturbation.noise_theta' = 0.1: needs "
                                       r"perturbation.noise_rate"),
    ("kinematic", "noise_u = 0.01\nnoise_rate = 10.0", r"'perturbation.noise_u' = 0.01: must "
                                                       r"not be given at level \"kinematic\""),
    ("dynamic", "noise_torque = 0.01\nnoise_rate = 10.0",
     r"'perturbation.noise_torque' = 0.01: must not be given unless level = \"actuator\""),
    ("kinematic", "noise_y1 = 0.01\nnoise_rate = 30.0", r"'perturbation.noise_rate' = 30.0: "
     r"must be a rate whose period 1/noise_rate = 0.0333333 s is a multiple of "
     r"simulation.dt = 0.01"),
    ("dynamic", "control_rate = 0.0", r"'perturbation.control_rate' = 0.0: must be a "
                                      r"rate in \(0, 1e6\] Hz"),
    ("dynamic", "control_rate = 5.0", r"'perturbation.control_rate' = 5.0: must be a rate "
     r"whose period 1/control_rate = 0.2 s divides simulation.dt_save = 0.5"),
    ("dynamic", "speed_min = 0.05", r"'perturbation.speed_min' = 0.05: needs perturbation."
                                    r"speed_min, speed_max and speed_rate"),
    ("dynamic", "speed_min = 0.2\nspeed_max = 0.1\nspeed_rate = 0.01",
     r"'perturbation.speed_min' = 0.2: must be <= speed_max = 0.1"),
    ("dynamic", "speed_min = 0.0\nspeed_max = 0.1\nspeed_rate = 0.01",
     r"'perturbation.speed_min' = 0.0: must be a speed in \(0, 10\] m/s"),
    ("dynamic", "speed_min = 0.05\nspeed_max = 0.1\nspeed_rate = -1.0",
     r"'perturbation.speed_rate' = -1.0: must be a rate bound in \[0, 100\] m/s2"),
    ("dynamic", "control_rate = 300.0", r"'perturbation.control_rate' = 300.0: must be a "
     r"rate whose period 1/control_rate = 0.00333333 s is a multiple of simulation.dt"),
]


@pytest.mark.parametrize("level, line, message", BAD)
def test_bad_sampling_values_have_one_line_errors(level, line, message):
    text = textwrap.dedent(BASE.format(level=level)) + line + "\n"
    with pytest.raises(pwapv.SweepInputError, match=message) as err:
        pwapv.SweepConfig.from_dict(tomllib.loads(text))
    assert "\n" not in str(err.value)


def test_held_actuator_needs_exp_motor_or_a_tiny_step(art):
    text = textwrap.dedent(BASE.format(level="actuator")) + "control_rate = 20.0\n"
    with pytest.raises(pwapv.SweepInputError, match=r"'simulation.dt' = 0.01: must be <= "
                                                 r"0.000278 s with perturbation.control_rate"):
        pj.build_problem(pwapv.SweepConfig.from_dict(tomllib.loads(text)), art)


def test_adaptive_and_off_grid_runs_are_refused(art):
    loop = pj.ClosedLoop.from_artifact(art, "kinematic").perturbed(
        Perturbation.make(noise={"theta": 0.01}, noise_rate=10.0))
    prof = pj.CurvatureProfile(jnp.array([0.0, 2.0]), jnp.array([C, C]))
    with pytest.raises(ValueError, match="holds samples over fixed steps: expected method "
                                         "'rk4', 'exp-motor' or 'dopri8', found 'tsit5'"):
        pj.simulate(loop, prof, X1_0, 2.0)
    with pytest.raises(ValueError, match=r"noise_rate = 10 Hz: expected a period "
                                         r"1/noise_rate = 0.1 s that is a multiple of the "
                                         r"step dt = 0.03 s"):
        pj.simulate(loop, prof, X1_0, 2.0, dt_save=0.3, method="rk4", dt=0.03)
    with pytest.raises(ValueError, match="needs a fixed-step integrator"):
        loop.field(jnp.zeros(3), C, 0.0, t=0.0)
    pairs = draw_perturbations(1, 0, {}, "fixed", control_rate=5.0)
    with pytest.raises(ValueError, match=r"control_rate = 5 Hz: expected a period "
                                         r"1/control_rate = 0.2 s that divides dt_save = 0.5"):
        pj.evaluate(loop.perturbed(None), pj.stack_profiles([prof]), X1_0[None],
                    np.zeros(1, int), pj.EvalSettings.make(2.0, 0.05, 0.5, window=1.0),
                    perturbations=pairs)
    with pytest.raises(ValueError, match="expected a noise_rate"):
        Perturbation.make(noise={"theta": 0.01})
    with pytest.raises(ValueError, match=r"unknown channel\(s\) \['psi'\]"):
        Perturbation.make(noise={"psi": 0.01}, noise_rate=1.0)


@pytest.mark.slow
def test_sweep_keys_reach_the_loop(tmp_path, art):
    """A kinematic sweep with noise, a hold and a speed profile: its `*_final` equal
    `simulate` of each pair's loop with the noise of the specification (pair b:
    fold_in(PRNGKey(seed), b)), the noise and hold and the speed profile the file records
    for the pair (within the bounds and the rate bound): the recorded values are those the
    pairs ran with."""
    text = textwrap.dedent(BASE.format(level="kinematic")) + textwrap.dedent("""
        noise_theta = 0.02
        noise_y1 = 0.01
        noise_rate = 20.0
        control_rate = 10.0
        seed = 9
        speed_min = 0.06
        speed_max = 0.14
        speed_rate = 0.02
        speed_pieces = 4
        """)
    (tmp_path / "c.toml").write_text(text)
    cfg = pwapv.load_sweep_config(tmp_path / "c.toml")
    out = pwapv.sweep(cfg, art, pwapv.artifact_hash(CONTROLLER), tmp_path / "n.nc", progress=False)
    ds = pwapv.open_sweep(out, complete=True)
    assert sorted(k for k in ds.variables if k.startswith("perturbation_")) == [
        "perturbation_control_rate", "perturbation_noise_key", "perturbation_noise_rate",
        "perturbation_noise_theta", "perturbation_noise_y1", "perturbation_speed_t",
        "perturbation_speed_u"]
    assert '"control_rate": 10.0' in ds.attrs["config"]
    for var, units in (("noise_theta", "rad"), ("noise_y1", "m"), ("noise_rate", "Hz"),
                       ("control_rate", "Hz")):
        assert ds[f"perturbation_{var}"].dims == ("profile", "ic")
        assert ds[f"perturbation_{var}"].attrs["units"] == units
    knots, speeds = ds.perturbation_speed_t.values, ds.perturbation_speed_u.values[0]
    np.testing.assert_allclose(knots, [0.0, 1.0, 2.0, 3.0, 4.0])
    assert speeds.min() >= 0.06 and speeds.max() <= 0.14
    assert np.abs(np.diff(speeds, axis=-1)).max() <= 0.02 * 1.0 + 1e-15
    assert not np.allclose(speeds[0], speeds[1])  # drawn per pair
    loop = pj.ClosedLoop.from_artifact(art, "kinematic")
    prof = pj.CurvatureProfile(jnp.array([0.0, 4.0]), jnp.array([0.5, 0.5]))
    for b in range(2):
        key = jax.random.fold_in(jax.random.PRNGKey(9), b)
        np.testing.assert_array_equal(ds.perturbation_noise_key.values[0, b], np.asarray(key))
        # the pair's loop from the values its file records (the config's: 0.02 rad, 0.01 m,
        # 20 Hz, 10 Hz); a wrong record would end elsewhere
        rec = {k: float(ds[f"perturbation_{k}"].values[0, b]) for k in
               ("noise_theta", "noise_y1", "noise_rate", "control_rate")}
        assert rec == {"noise_theta": 0.02, "noise_y1": 0.01, "noise_rate": 20.0,
                       "control_rate": 10.0}
        pert = Perturbation.make(noise={"theta": rec["noise_theta"], "y1": rec["noise_y1"]},
                                 noise_rate=rec["noise_rate"],
                                 control_rate=rec["control_rate"], speed=(knots, speeds[b]))
        pert = pert.__class__(**{**{k: getattr(pert, k) for k in pert.__dataclass_fields__},
                                 "noise_key": key})
        x0 = [float(ds[f"{a}_0"].values[b]) for a in ("theta", "s1", "y1")]
        tr = pj.simulate(loop.perturbed(pert), prof, jnp.asarray(x0), 4.0, dt_save=0.5,
                         method="rk4", dt=0.01)
        np.testing.assert_allclose([ds[f"{a}_final"].values[0, b] for a in ("theta", "s1",
                                                                             "y1")],
                                   np.asarray(tr.x)[-1], atol=1e-12)



@pytest.mark.slow
def test_noisy_sweep_resumes_to_an_identical_file(tmp_path, art):
    """A sweep with noise, a hold and a speed profile (the per-pair variables of all three),
    interrupted after its first chunk and resumed, is the uninterrupted one byte for byte in
    every variable and attribute, the provenance attributes aside
    (the variables are written whole at creation; only the chunks' values follow). Four
    pairs in chunks of two: the executable of `test_sweep_keys_reach_the_loop`."""
    text = textwrap.dedent(BASE.format(level="kinematic")).replace(
        "counts = { theta = 2,", "counts = { theta = 4,") + textwrap.dedent("""
        noise_theta = 0.02
        noise_rate = 20.0
        control_rate = 10.0
        seed = 3
        speed_min = 0.06
        speed_max = 0.14
        speed_rate = 0.02
        speed_pieces = 4
        """)
    cfg = pwapv.SweepConfig.from_dict(tomllib.loads(text))
    sha = pwapv.artifact_hash(CONTROLLER)
    full = pwapv.sweep(cfg, art, sha, tmp_path / "full.nc", progress=False)
    out = tmp_path / "part.nc"

    def stop(j):
        if j == 0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        pwapv.sweep(cfg, art, sha, out, progress=False, on_chunk=stop)
    seen = []
    pwapv.sweep(cfg, art, sha, out, resume=True, progress=False, on_chunk=seen.append)
    assert seen == [1]
    assert_same_sweep_file(out, full)
    ds = pwapv.open_sweep(out, complete=True)
    np.testing.assert_array_equal(ds.perturbation_noise_theta.values, 0.02)
    np.testing.assert_array_equal(ds.perturbation_control_rate.values, 10.0)


SPEED = ([0.0, 1.5, 3.0, 4.0], [0.1, 0.16, 0.07, 0.09])  # u_des(t) knots [s], [m/s]


def _u_des(t, piece):
    """u_des and u̇_des on `piece` of SPEED (t clamped into it: one smooth piece at a time)."""
    ts, us = np.asarray(SPEED[0]), np.asarray(SPEED[1])
    slope = (us[piece + 1] - us[piece]) / (ts[piece + 1] - ts[piece])
    return us[piece] + slope * (np.clip(t, ts[piece], ts[piece + 1]) - ts[piece]), slope


@pytest.mark.slow
@pytest.mark.parametrize("level", ["kinematic", "dynamic"])
def test_speed_profile_matches_scipy(art, level):
    """u_des(t) piecewise linear: at the kinematic level the robot moves at u_des(t); at the
    dynamic level (5.17) tracks it with u̇_des as feed-forward (ξ_u = u − u_des); the fixed
    target moves at ṡ = u_des(t). The reference: `NumpyLoop` with its speed set to u_des(t)
    and the feed-forward M·r_w/2·u̇_des added to both torques, by scipy one knot piece at a
    time."""
    from scipy.integrate import solve_ivp

    loop = pj.ClosedLoop.from_artifact(art, level, "exact")
    prof = pj.CurvatureProfile(jnp.array([0.0, T_FINAL]), jnp.array([C, C]))
    lp = loop.perturbed(Perturbation.make(speed=SPEED))
    x0 = np.asarray(lp.initial_state(jnp.asarray(X1_0), prof))
    tr = pj.simulate(lp, prof, x0, T_FINAL, dt_save=0.5, method="rk4", dt=DT)
    ref = NumpyLoop(art, "exact")

    def rhs(t, x, piece):
        ref.speed, u_dot = _u_des(t, piece)
        if level == "kinematic":
            return ref.kin(x, ref.speed, ref.law(x, C)[2], C)
        T = ref.torques(x, C, 0.0)[0] + ref.M * ref.rw / 2 * u_dot
        return ref.body(T, x, C)

    x, scale = x0, np.abs(x0)
    for piece in range(len(SPEED[0]) - 1):
        sol = solve_ivp(rhs, (SPEED[0][piece], SPEED[0][piece + 1]), x, args=(piece,),
                        method="DOP853", rtol=1e-11, atol=1e-13)
        x = sol.y[:, -1]
        scale = np.maximum(scale, np.abs(sol.y).max(axis=1))
    err = np.abs(np.asarray(tr.x)[-1] - x) / scale
    print(f"speed profile, {level}: scaled error {err.max():.3g}")
    assert err.max() < TOL
    if level == "dynamic":  # u tracks u_des, started on it: near u_des(t_final) = 0.09
        assert x0[0] == pytest.approx(0.1) and abs(x[0] - 0.09) < 0.01
    # the profile matters: far from the loop at the design speed (from the same x0:
    # u_des(0) is the path speed), by the same scipy reference without the profile
    design = NumpyLoop(art, "exact")

    def rhs_design(t, x):
        if level == "kinematic":
            return design.kin(x, design.speed, design.law(x, C)[2], C)
        return design.body(design.torques(x, C, 0.0)[0], x, C)

    assert x0[-3:] == pytest.approx(X1_0) and design.speed == pytest.approx(SPEED[1][0])
    base = solve_ivp(rhs_design, (0.0, T_FINAL), x0, method="DOP853", rtol=1e-11,
                     atol=1e-13).y[:, -1]
    assert (np.abs(base - x) / scale).max() > 100 * TOL


@pytest.mark.slow
def test_a_constant_profile_at_the_path_speed_is_the_design_loop(art):
    """u_des(t) ≡ path.speed: the virtual-target loop (its feed-forward c·ṡ(x1, u_des) and
    target speed read u_des) and the Soeanto baseline (the robot's speed and its target's)
    reproduce the loops without a profile to rounding (kinematic level: the dynamic levels'
    use of u_des is checked by the derivative test below and the scipy comparison above)."""
    vt = pwapv.load_artifact(DATA / "thesis_vt_controller.json")
    prof = pj.CurvatureProfile(jnp.array([0.0, 2.0]), jnp.array([C, C]))
    flat = Perturbation.make(speed=([0.0, 2.0], [0.1, 0.1]))
    for loop in (pj.ClosedLoop.from_artifact(vt, "kinematic", "exact"),
                 pj.SoeantoLoop.build(pj.Plant.from_artifact(art), level="kinematic")):
        a = pj.simulate(loop, prof, jnp.asarray(X1_0), 2.0, dt_save=0.5, method="rk4", dt=DT)
        b = pj.simulate(loop.perturbed(flat), prof, jnp.asarray(X1_0), 2.0, dt_save=0.5,
                        method="rk4", dt=DT)
        np.testing.assert_allclose(np.asarray(b.x), np.asarray(a.x), rtol=0, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["pwapv-thesis", "pwapv-exact", "vt-exact", "soeanto"])
def test_torque_law_derivative_follows_the_speed_profile(art, which):
    """Ṫ_des, which the actuator level feeds forward, is the time derivative of T_des along
    the loop also when u_des moves: against central finite differences of T_des at
    (x2 ± h·ẋ2, t ± h), h = 1e-5 s (error O(h²) ≈ 1e-10 relative)."""
    if which == "soeanto":
        loop = pj.SoeantoLoop.build(pj.Plant.from_artifact(art), level="actuator")
    else:
        a = pwapv.load_artifact(DATA / "thesis_vt_controller.json") if which == "vt-exact" \
            else art
        loop = pj.ClosedLoop.from_artifact(a, "actuator", which.split("-")[1])
    lp = loop.perturbed(Perturbation.make(speed=SPEED))
    x2 = jnp.array([0.12, 0.01, 0.3, 0.1, -0.2] + ([0.05] if loop.n_state == 8 else []))
    T = jnp.array([0.004, -0.003])
    t, h = 2.0, 1e-5

    def law(tt, y):
        at = lp.at_time(tt)
        return np.asarray(at.torque_law(y, C, 0.0))

    at = lp.at_time(t)
    x2_dot = at._x2_dot(T, x2, C)
    fd = (law(t + h, x2 + h * x2_dot) - law(t - h, x2 - h * x2_dot)) / (2 * h)
    if which == "soeanto":  # its Ṫ_des lives inside the voltage law: compare the voltages
        u, r, x1 = x2[0], x2[1], x2[2:5]
        want = backstep_voltages(lp.plant, T, jnp.asarray(law(t, x2)), jnp.asarray(fd),
                                 u - at.perturbation.speed_now[0],
                                 r - at.r_des(x1, u, C), loop.k_torque, u, r)
        got = at.voltage_law(jnp.concatenate([T, x2]), C, 0.0)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-7)
        return
    got = at.torque_law_and_dot(x2, x2_dot, C, 0.0)[1]
    np.testing.assert_allclose(np.asarray(got), fd, rtol=1e-7, atol=1e-12)
    # and the feed-forward matters: without the u̇_des terms the derivative differs
    frozen = at.perturbed(dataclasses.replace(at.perturbation, speed_now=jnp.stack(
        [at.perturbation.speed_now[0], 0.0])))
    off = np.asarray(frozen.torque_law_and_dot(x2, x2_dot, C, 0.0)[1])
    assert np.abs(off - fd).max() > 1e-4 * np.abs(fd).max()


@pytest.mark.slow
def test_virtual_target_holds_its_speed(art):
    """The virtual-target artifact's kinematic loop under noise and a hold: the held command
    is [r, ṡ] (the target moves at the held speed), against scipy on a numpy robot with the
    loop's own law as the law (what is compared is the holding and the plant); and the
    sweep's block path (`evaluate`) equals `simulate`."""
    vt = pwapv.load_artifact(DATA / "thesis_vt_controller.json")
    loop = pj.ClosedLoop.from_artifact(vt, "kinematic", "exact")
    prof = pj.CurvatureProfile(jnp.array([0.0, T_FINAL]), jnp.array([C, C]))
    pairs = draw_perturbations(1, 2, {}, "fixed", noise={"theta": 0.02, "y1": 0.01},
                               noise_rate=10.0, control_rate=20.0)
    lp = loop.perturbed(pairs[0])
    x0 = np.asarray(loop.initial_state(jnp.asarray(X1_0), prof))
    tr = pj.simulate(lp, prof, x0, T_FINAL, dt_save=0.5, method="rk4", dt=DT)
    command = jax.jit(lambda x: jnp.concatenate(list(
        (lambda r, sd: (r, sd[None]))(*loop._command(x, C, 0.0)))))
    u = float(loop.plant.speed)

    def robot(t, x, h):
        th, s1, y1 = x[:3]
        r, sd = h
        return np.array([r - C * sd, u * np.cos(th) + C * sd * y1 - sd,
                         u * np.sin(th) - C * sd * s1, sd])

    x_ref, scale = solve_held(robot, lambda xm, t: np.asarray(command(jnp.asarray(xm))), x0,
                              T_FINAL, noise=_noise_of(loop.state_names, {"theta": 0.02,
                                                                          "y1": 0.01}, 2, 0),
                              noise_period=0.1, control_period=0.05)
    err = np.abs(np.asarray(tr.x)[-1] - x_ref) / scale
    print(f"virtual target, kinematic, noise + ZOH: scaled error {err.max():.3g}")
    assert err.max() < TOL
    settings = pj.EvalSettings.make(T_FINAL, DT, 0.5, window=1.0)
    m = pj.evaluate(loop, pj.stack_profiles([prof]), X1_0[None], np.zeros(1, int), settings,
                    chunk_size=1, perturbations=pairs)
    np.testing.assert_allclose([m["theta_final"][0], m["s1_final"][0], m["y1_final"][0]],
                               np.asarray(tr.x)[-1, :3], atol=1e-12)


@pytest.mark.slow
def test_robustness_study_takes_a_noise_axis(tmp_path, capsys, count_traces):
    """`pwapv robustness` with an axis over perturbation.noise_theta ("off" first: the base's
    noise_rate alone perturbs nothing) and one over the control rate, a hold in the base:
    each level is its own sweep, the noisy ones end elsewhere, and each file records the
    level its pairs ran with.

    The noise's standard deviation and the control period are arrays of the pairs'
    `Perturbation`, not constants of the compiled loop: the four sweeps trace the chunk
    function twice, once per switch setting (hold on: noise off, noise on); the other
    noise level and control rate reuse those executables."""
    from pwapv import cli

    study = tmp_path / "study.toml"
    study.write_text(textwrap.dedent("""
        [base.simulation]
        level = "kinematic"
        t_final = 4.0
        dt = 0.05
        dt_save = 0.5
        chunk_size = 3
        sharding = "none"
        [base.convergence]
        window = 1.0
        [base.initial_conditions]
        sampling = "grid"
        theta = [-0.5, 0.4]
        s1 = [0.1, 0.1]
        y1 = [0.2, 0.2]
        counts = { theta = 2, s1 = 1, y1 = 1 }
        [base.profiles]
        kind = "constant"
        curvatures = [0.5]
        [base.perturbation]
        noise_rate = 10.0
        control_rate = 20.0
        [[axis]]
        name = "noise"
        key = "perturbation.noise_theta"
        levels = ["off", 0.01, 0.05]
        [[axis]]
        name = "hold"
        key = "perturbation.control_rate"
        levels = [20.0, 10.0]
        """))
    out = tmp_path / "out"
    ctl = str(DATA / "thesis_robust_controller.json")
    # chunk_size 3 (2 pairs, padded) is this test's alone: no other test's executable serves
    with count_traces("_chunk_fn") as traces:
        assert cli.main(["robustness", str(study), "--controller", ctl, "--out",
                         str(out)]) == 0
    assert len(traces) == 2
    assert "4 sweeps ran" in capsys.readouterr().out
    sets = {f.name.split("__")[1][:-3]: pwapv.open_sweep(f, complete=True)
            for f in sorted(out.glob("*.nc"))}
    assert sorted(sets) == ["hold=10", "noise=0.01", "noise=0.05", "noise=off"]
    finals = {k: ds.theta_final.values for k, ds in sets.items()}
    for a, b in (("noise=off", "noise=0.01"), ("noise=0.01", "noise=0.05"),
                 ("noise=off", "hold=10")):
        assert np.abs(finals[a] - finals[b]).max() > 1e-4
    # each file records the level its pairs ran with (noise off: no noise variable)
    assert "perturbation_noise_theta" not in sets["noise=off"]
    for k, std in (("noise=0.01", 0.01), ("noise=0.05", 0.05)):
        np.testing.assert_array_equal(sets[k].perturbation_noise_theta.values, std)
        np.testing.assert_array_equal(sets[k].perturbation_noise_rate.values, 10.0)
    for k, f_c in (("noise=off", 20.0), ("noise=0.05", 20.0), ("hold=10", 10.0)):
        np.testing.assert_array_equal(sets[k].perturbation_control_rate.values, f_c)


def test_sweep_noise_keys_map_to_the_channels(art):
    """noise_torque is each wheel's torque (T_R, T_L), and every key lands on its channel
    (`NOISE_CHANNELS` order); the seed gives pair b the key fold_in(PRNGKey(seed), b)."""
    text = textwrap.dedent(BASE.format(level="actuator")) + textwrap.dedent("""
        noise_theta = 0.01
        noise_u = 0.002
        noise_torque = 0.003
        noise_rate = 10.0
        seed = 4
        """).replace('level = "actuator"', 'level = "actuator"\nintegrator = "exp-motor"')
    problem = pj.build_problem(pwapv.SweepConfig.from_dict(tomllib.loads(text)), art)
    pert = problem.perturbations
    want = np.array([0.01, 0, 0, 0.002, 0, 0.003, 0.003])
    np.testing.assert_array_equal(np.asarray(pert.noise_std), np.broadcast_to(want, (2, 7)))
    assert pert.noisy and not pert.digital and not pert.varying_speed
    np.testing.assert_allclose(np.asarray(pert.noise_period), 0.1)
    np.testing.assert_array_equal(np.asarray(pert.noise_key[1]), np.asarray(
        jax.random.fold_in(jax.random.PRNGKey(4), 1)))
    assert list(NOISE_CHANNELS) == ["theta", "s1", "y1", "u", "r", "T_R", "T_L"]
    # the results file records each key per pair from these arrays (torque per wheel)
    import xarray as xr

    ds = xr.Dataset(coords={"profile": [0], "ic": [0, 1]})
    _sweep_file._add_sampling_vars(ds, pwapv.SweepConfig.from_dict(tomllib.loads(text)), pert, 1, 2)
    assert sorted(ds.data_vars) == ["perturbation_noise_rate", "perturbation_noise_theta",
                                    "perturbation_noise_torque_L", "perturbation_noise_torque_R",
                                    "perturbation_noise_u"]
    for var, ch in (("noise_theta", "theta"), ("noise_u", "u"), ("noise_torque_R", "T_R"),
                    ("noise_torque_L", "T_L")):
        np.testing.assert_array_equal(ds[f"perturbation_{var}"].values[0],
                                      np.asarray(pert.noise_std)[:, NOISE_CHANNELS.index(ch)])
    np.testing.assert_allclose(ds.perturbation_noise_rate.values, 10.0, rtol=1e-15)


@pytest.mark.slow
def test_held_voltages_match_radau(art):
    """The actuator level under a hold of the voltages (exp-motor at dt = 0.01 s, 1 s): the
    motor pole R_a/L_a = 10⁴ 1/s is wholly uncancelled, each new voltage starts a 10⁻⁴ s
    torque transient; against scipy's Radau (rtol 1e-10) on the numpy loop, interval by
    interval. Measured 5.1e-9 at 100 Hz over 2 s (before the step's change of variables,
    4.1e-5); the horizon is 1 s since, to halve the reference's time (Radau: 18 s for the
    2 s of both rates on the loaded machine)."""
    loop = pj.ClosedLoop.from_artifact(art, "actuator", "exact")
    horizon = 1.0
    prof = pj.CurvatureProfile(jnp.array([0.0, horizon]), jnp.array([C, C]))
    ref = NumpyLoop(art, "exact")
    x0 = np.asarray(loop.initial_state(jnp.asarray(X1_0), prof))
    for f_c in (100.0, 20.0):
        tr = pj.simulate(loop.perturbed(Perturbation.make(control_rate=f_c)), prof, x0, horizon,
                         dt_save=0.5, method="exp-motor", dt=DT)
        x_ref, scale = solve_held(_numpy_plant(ref, "actuator"), _numpy_law(ref, "actuator"),
                                  x0, horizon, control_period=1 / f_c, method="Radau",
                                  rtol=1e-10, atol=1e-13)
        err = np.abs(np.asarray(tr.x)[-1] - x_ref) / scale
        print(f"actuator, ZOH at {f_c:g} Hz, exp-motor: scaled error {err.max():.3g}")
        assert err.max() < TOL

