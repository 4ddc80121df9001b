"""Per-pair draws of the lateral slip and of the wheel-torque bias, and the realistic robot
scenario `experiments/sweep-robot.toml`.

The slip is drawn per pair from U[slip_min, slip_max], the torque bias per pair and wheel
from U[torque_bias_min, torque_bias_max]. The references here recompute the draws from the
stated specification with numpy (field k of `RANGED_FIELDS` from
`default_rng([seed, 2 + k])`, the right wheel before the left) rather than reading back what
the code drew, and rebuild each pair's loop with its slip and bias as fixed values.
"""

import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomllib

import pwapv
import pwapv_jax as pj
from pwapv_jax._perturb import draw_perturbations, draw_ranges, Perturbation, RANGED_FIELDS


ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
CONTROLLER = DATA / "jax_demo_controller.json"
N = 64
SEED = 11
SLIP = (0.0, 0.010)
BIAS = (-0.1, 0.1)


def _reference_draws(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The slip (n,) and torque bias (n, 2) of the specification, from numpy's generator:
    low + (high - low)·U[0, 1), one stream per field."""
    u_slip = np.random.default_rng([seed, 2]).random(n)
    u_bias = np.random.default_rng([seed, 3]).random(2 * n).reshape(n, 2)
    return (SLIP[0] + (SLIP[1] - SLIP[0]) * u_slip,
            BIAS[0] + (BIAS[1] - BIAS[0]) * u_bias)


def test_drawn_slip_and_bias_lie_in_their_ranges_and_differ_across_pairs():
    p = draw_perturbations(N, SEED, {}, "fixed", ranges={"slip": SLIP, "torque_bias": BIAS})
    slip, bias = np.asarray(p.slip), np.asarray(p.torque_bias)
    assert slip.shape == (N,) and bias.shape == (N, 2)
    assert slip.min() >= SLIP[0] and slip.max() <= SLIP[1]
    assert bias.min() >= BIAS[0] and bias.max() <= BIAS[1]
    assert np.unique(slip).size == N and np.unique(bias).size == 2 * N  # pair and wheel
    # they fill the range (64 draws: the extremes within 1/8 of its ends, P > 0.9999)
    assert slip.min() < 0.00125 and slip.max() > 0.00875
    assert bias.min() < -0.075 and bias.max() > 0.075
    # the other fields stay the fixed defaults
    assert np.all(np.asarray(p.torque_amplitude) == 0) and np.all(np.asarray(p.mass) == 0)


def test_draws_are_the_specified_streams_and_reproducible():
    ranges = {"slip": SLIP, "torque_bias": BIAS}
    a = draw_perturbations(N, SEED, {"mass": 0.1}, "uniform", ranges=ranges)
    b = draw_perturbations(N, SEED, {"mass": 0.1}, "uniform", ranges=ranges)
    c = draw_perturbations(N, SEED + 1, {"mass": 0.1}, "uniform", ranges=ranges)
    for name in ("slip", "torque_bias", "mass"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))
        assert not np.array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(c, name)))
    slip, bias = _reference_draws(N, SEED)
    np.testing.assert_allclose(np.asarray(a.slip), slip, rtol=0, atol=1e-17)
    np.testing.assert_allclose(np.asarray(a.torque_bias), bias, rtol=0, atol=1e-16)
    # the mismatch keeps its own stream: adding the ranges changes none of its draws
    plain = draw_perturbations(N, SEED, {"mass": 0.1}, "uniform")
    np.testing.assert_array_equal(np.asarray(a.mass), np.asarray(plain.mass))
    assert RANGED_FIELDS == ("slip", "torque_bias")


def test_a_pair_draws_the_same_whatever_the_number_of_pairs_or_chunks(tmp_path):
    """Pair b's values depend on the seed and on b alone: the first pairs of a larger draw
    are a smaller draw's; and the sweep's problem holds the same draws at any chunk size."""
    small = draw_ranges(5, SEED, {"slip": SLIP, "torque_bias": BIAS})
    large = draw_ranges(37, SEED, {"slip": SLIP, "torque_bias": BIAS})
    for name in small:
        np.testing.assert_array_equal(small[name], large[name][:5])
    art = pwapv.load_artifact(CONTROLLER)
    got = []
    for chunk in (1, 3):
        cfg = pwapv.SweepConfig.from_dict(tomllib.loads(_config("dynamic", chunk)))
        got.append(pj.build_problem(cfg, art).perturbations)
    for name in ("slip", "torque_bias"):
        np.testing.assert_array_equal(np.asarray(getattr(got[0], name)),
                                      np.asarray(getattr(got[1], name)))
    slip, bias = _reference_draws(4, SEED)
    np.testing.assert_allclose(np.asarray(got[0].slip), slip, rtol=0, atol=1e-17)
    np.testing.assert_allclose(np.asarray(got[0].torque_bias), bias, rtol=0, atol=1e-16)


def test_bad_ranges_are_refused():
    with pytest.raises(ValueError, match=r"ranges: slip: expected finite \(low, high\) with "
                                         r"low <= high, found \(0\.01, 0\.0\)"):
        draw_ranges(3, 0, {"slip": (0.01, 0.0)})
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['mass'\]"):
        draw_ranges(3, 0, {"mass": (0.0, 0.1)})
    with pytest.raises(ValueError, match="slip: expected a fixed value or a range to draw "
                                         "from, found both"):
        draw_perturbations(3, 0, {}, "fixed", ranges={"slip": SLIP}, slip=0.001)


def _config(level: str, chunk_size: int, t_final: float = 2.0) -> str:
    """A sweep of the demo controller: 2 constant-curvature profiles x 2 initial conditions,
    `t_final` [s] at dt = 0.05 s, slip and (above the kinematic level) torque bias drawn."""
    bias = "torque_bias_min = -0.1\ntorque_bias_max = 0.1\n" if level != "kinematic" else ""
    return textwrap.dedent(f"""
        [simulation]
        level = "{level}"
        derivatives = "exact"
        t_final = {t_final}
        dt = 0.05
        dt_save = 0.5
        chunk_size = {chunk_size}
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
        curvatures = [0.5, -0.3]
        [perturbation]
        seed = {SEED}
        slip_min = 0.0
        slip_max = 0.010
        """) + bias


def _check_sweep_against_single_runs(tmp_path, art, level: str) -> None:
    """The sweep's file records the slip (and bias) of the specification, and each pair's
    `*_final` equal `simulate` (RK4, the same step) of the loop with that pair's values as
    fixed ones."""
    (tmp_path / "c.toml").write_text(_config(level, chunk_size=3))
    cfg = pwapv.load_sweep_config(tmp_path / "c.toml")
    out = pwapv.sweep(cfg, art, pwapv.artifact_hash(CONTROLLER), tmp_path / "r.nc",
                      progress=False)
    ds = pwapv.open_sweep(out, complete=True)
    P, I = ds.sizes["profile"], ds.sizes["ic"]
    slip, bias = _reference_draws(P * I, SEED)
    np.testing.assert_allclose(ds.perturbation_slip.values, slip.reshape(P, I), rtol=0,
                               atol=1e-17)
    assert ds.perturbation_slip.attrs["units"] == "m/s"
    assert "U[slip_min, slip_max]" in ds.perturbation_slip.attrs["comment"]
    if level != "kinematic":
        for j, w in enumerate("RL"):
            var = ds[f"perturbation_torque_bias_{w}"]
            np.testing.assert_allclose(var.values, bias[:, j].reshape(P, I), rtol=0,
                                       atol=1e-16)
            assert var.attrs["units"] == "N m"
    loop = pj.ClosedLoop.from_artifact(art, level, "exact")
    names = loop.state_names
    finals = []
    for p, c in enumerate((0.5, -0.3)):
        prof = pj.CurvatureProfile(jnp.array([0.0, 2.0]), jnp.array([c, c]))
        for i in range(I):
            b = p * I + i
            fixed = {"slip": slip[b]} | ({"torque_bias": tuple(bias[b])}
                                         if level != "kinematic" else {})
            x1_0 = jnp.asarray([float(ds[f"{a}_0"].values[i]) for a in ("theta", "s1", "y1")])
            tr = pj.simulate(loop.perturbed(Perturbation.make(**fixed)), prof, x1_0, 2.0,
                             dt_save=0.5, method="rk4", dt=0.05)
            x = np.asarray(tr.x)[-1]
            want = [x[names.index(a)] for a in ("theta", "s1", "y1")]
            want[0] = np.mod(want[0] + np.pi, 2 * np.pi) - np.pi  # the file's θ is wrapped
            got = [float(ds[f"{a}_final"].values[p, i]) for a in ("theta", "s1", "y1")]
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
            finals.append(got)
    # the slip moves each pair's end by far more than the tolerance: a wrong pair's slip
    # would be seen (the four slips differ by about 1e-3 m/s over 2 s)
    without = pj.simulate(loop, pj.CurvatureProfile(jnp.array([0.0, 2.0]),
                                                    jnp.array([0.5, 0.5])),
                          jnp.asarray([float(ds.theta_0.values[0]), 0.1, -0.2]), 2.0,
                          dt_save=0.5, method="rk4", dt=0.05)
    assert abs(finals[0][2] - float(np.asarray(without.x)[-1][names.index("y1")])) > 1e-4


# Slow: a sweep's compilation and the single runs' (12 s kinematic, 36 s dynamic on
# the shared 2-core machine).
@pytest.mark.slow
@pytest.mark.parametrize("level", ["kinematic", "dynamic"])
def test_sweep_with_drawn_slip_and_bias_equals_single_runs(tmp_path, level):
    _check_sweep_against_single_runs(tmp_path, pwapv.load_artifact(CONTROLLER), level)


def test_the_file_records_each_pair_s_draws_as_the_loop_runs_them():
    """The results file's variables (as created, before any chunk) hold the specification's
    slip and biases, the arrays the sweep hands to the loop (`Problem.perturbations`), the
    drawn mismatch, the speed profile and the noise key of every pair, with units."""
    from pwapv._sweep_file import empty_dataset

    art = pwapv.load_artifact(CONTROLLER)
    text = _config("actuator", 2).replace('level = "actuator"', 'level = "actuator"\n'
                                          'integrator = "exp-motor"') + textwrap.dedent("""
        distribution = "uniform"
        mass = 0.1
        R_a = 0.1
        noise_theta = 0.01
        noise_rate = 20.0
        speed_min = 0.05
        speed_max = 0.3
        speed_rate = 0.01
        """)
    cfg = pwapv.SweepConfig.from_dict(tomllib.loads(text))
    problem = pj.build_problem(cfg, art)
    ds = empty_dataset(cfg, problem, "0" * 64, None)
    P, I = ds.sizes["profile"], ds.sizes["ic"]
    slip, bias = _reference_draws(P * I, SEED)
    pert = problem.perturbations
    for var, want, used, units in (
            ("slip", slip, pert.slip, "m/s"),
            ("torque_bias_R", bias[:, 0], pert.torque_bias[:, 0], "N m"),
            ("torque_bias_L", bias[:, 1], pert.torque_bias[:, 1], "N m"),
            ("mass", None, pert.mass, "1"), ("R_a", None, pert.R_a, "1")):
        got = ds[f"perturbation_{var}"]
        assert got.dims == ("profile", "ic") and got.attrs["units"] == units
        assert "drawn per pair" in got.attrs["comment"]
        np.testing.assert_array_equal(got.values.ravel(), np.asarray(used))
        if want is not None:
            np.testing.assert_allclose(got.values.ravel(), want, rtol=0, atol=1e-16)
    assert np.unique(ds.perturbation_mass.values).size == P * I
    # the mismatch of the specification: default_rng(seed), parameters in order, U[-w, w]
    rng = np.random.default_rng(SEED)
    np.testing.assert_allclose(ds.perturbation_mass.values.ravel(),
                               -0.1 + 0.2 * rng.random(P * I), rtol=0, atol=1e-16)
    np.testing.assert_allclose(ds.perturbation_R_a.values.ravel(),
                               -0.1 + 0.2 * rng.random(P * I), rtol=0, atol=1e-16)
    speeds = ds.perturbation_speed_u.values
    assert speeds.shape[:2] == (P, I) and ds.perturbation_speed_u.attrs["units"] == "m/s"
    np.testing.assert_array_equal(speeds.reshape(P * I, -1), np.asarray(pert.speed_u))
    assert speeds.min() >= 0.05 and speeds.max() <= 0.3
    keys = ds.perturbation_noise_key.values.reshape(P * I, 2)
    for b in range(P * I):
        np.testing.assert_array_equal(keys[b], np.asarray(
            jax.random.fold_in(jax.random.PRNGKey(SEED), b)))


def test_the_robot_scenario_config_states_the_realistic_robot():
    cfg = pwapv.load_sweep_config(ROOT / "experiments" / "sweep-robot.toml")
    cfg.check_size()
    s, q = cfg.simulation, cfg.perturbation
    assert cfg.n_pairs == 32 * 16
    assert (s["level"], s["t_final"], s["motor_law"]) == ("actuator", 200.0, "current-loop")
    assert (s["saturation"], s["dead_zone"]) == (12.0, 0.3)
    assert cfg.convergence["include_s1"] is True
    assert q["distribution"] == "uniform"
    assert all(q[k] == 0.1 for k in ("mass", "inertia", "wheel_radius", "half_track", "K_b",
                                     "K_m", "R_a", "L_a"))
    assert (q["slip_min"], q["slip_max"]) == (0.0, 0.010)
    assert (q["torque_bias_min"], q["torque_bias_max"]) == (-0.1, 0.1)
    assert (q["noise_theta"], q["noise_s1"], q["noise_y1"], q["noise_rate"]) == \
        (0.01, 0.005, 0.005, 50.0)
    assert (q["control_rate"], q["control_delay"]) == (20.0, 1)
    assert (q["speed_min"], q["speed_max"]) == (0.05, 0.3)


def test_the_integral_scenario_is_the_robot_scenario_plus_its_layers():
    """experiments/sweep-robot-integral.toml: the same robot, pairs and seeds, with the
    disturbance estimate, the torque budget and the course heading added, nothing else."""
    base = pwapv.load_sweep_config(ROOT / "experiments" / "sweep-robot.toml")
    cfg = pwapv.load_sweep_config(ROOT / "experiments" / "sweep-robot-integral.toml")
    cfg.check_size()
    added = {"simulation": {"estimate_gains": [1.0, 1.0], "torque_budget": 1.0},
             "convergence": {"heading": "course"}}
    assert base.convergence["heading"] == "body"
    for section in ("simulation", "convergence", "initial_conditions", "profiles",
                    "perturbation"):
        got, want = dict(getattr(cfg, section)), dict(getattr(base, section))
        for key, value in added.get(section, {}).items():
            assert got.pop(key) == value
            want.pop(key, None)
        assert got == want, section
