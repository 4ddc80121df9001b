"""The evaluator's RK4 step on a state carried as a tuple of scalars (`_evaluate._Step`):
its compiled HLO holds no concatenate, scatter, gather or reduction (what ends XLA's fused
kernels, benchmarks/bench_step.py), and its numbers are classical RK4 of the independent
numpy closed loop (`tests/_reference.py`)."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _reference import NumpyLoop

import pwapv
import pwapv_jax as pj
from pwapv_jax import _evaluate as ev
from pwapv_jax._integrate import fixed_step_at


DATA = Path(__file__).parent / "data"
DT = 0.02
# ops that end a fusion or move a per-trajectory vector through memory
BREAKERS = ("concatenate(", "dynamic-update-slice(", " reduce(", " gather(", " scatter(")


@pytest.fixture(scope="module")
def art():
    return pwapv.load_artifact(DATA / "jax_demo_controller.json")


def _loop(art, level, derivatives="thesis"):
    return pj.ClosedLoop.build(pj.PWAPVController.from_artifact(art),
                               pj.Plant.from_artifact(art), level, derivatives,
                               k_vel=1.0, k_torque=1.0)


def _batch(loop, prof, n, seed=0):
    x0s = np.random.default_rng(seed).uniform([-0.5, -0.2, -0.2], [0.5, 0.2, 0.2], (n, 3))
    xs = jax.vmap(lambda x0: ev.full_initial_state(loop, x0, prof))(jnp.asarray(x0s))
    settings = ev.EvalSettings.make(200.0, DT, 0.5)
    rows = ev._block_stages(prof, 2, settings, jnp.float64)  # (51, 2): t = 1 s ... 1.5 s
    return xs, rows


@pytest.mark.parametrize("level", ["dynamic", "actuator"])
def test_tuple_step_compiles_without_fusion_breakers(art, level):
    loop = _loop(art, level)
    prof = pj.thesis_profile()
    xs, rows = _batch(loop, prof, 64)
    stages = jnp.broadcast_to(rows[:3], (64, 3, 2)) + 0.0  # per trajectory, as in evaluate
    step = ev._Step(loop, jnp.asarray(DT), "rk4")
    assert step.parts
    y = tuple(xs[:, i] for i in range(xs.shape[1]))  # the carry between unpack and pack
    hlo = jax.jit(jax.vmap(step)).lower(y, stages).compile().as_text()
    found = [op for op in BREAKERS if op in hlo]
    assert not found, f"{level}: the tuple step compiles to {found}"
    # the check can fail: the array step of the same field stacks its stages
    array = jax.jit(jax.vmap(lambda x, st: fixed_step_at(loop, x, jnp.asarray(DT), st)))
    assert "concatenate(" in array.lower(xs, stages).compile().as_text()


# the reference's Ṫ_des is the complex-step derivative of its torque law, i.e. the exact
# one; its "thesis" mode is (5.20) for ṙ_des only, which is the dynamic level's
@pytest.mark.parametrize("level, derivatives", [("dynamic", "thesis"), ("dynamic", "exact"),
                                                ("actuator", "exact")])
def test_tuple_step_is_rk4_of_the_numpy_loop(art, level, derivatives):
    loop = _loop(art, level, derivatives)
    # a profile without knots in the steps' interval, so that ċ is one slope throughout
    prof = pj.CurvatureProfile(jnp.asarray([0.0, 100.0]), jnp.asarray([0.02, 0.12]))
    xs, rows = _batch(loop, prof, 4, seed=3)
    n_steps = 20
    steps = rows[2 * np.arange(n_steps)[:, None] + np.arange(3)]  # (n_steps, 3, 2)
    step = ev._Step(loop, jnp.asarray(DT), "rk4")

    def run(x):
        y, _ = jax.lax.scan(lambda yy, st: (step(yy, st), None), step.unpack(x), steps)
        return step.pack(y)

    got = np.asarray(jax.jit(jax.vmap(run))(xs))
    ref = NumpyLoop(art, derivatives, gain=1.0)
    pt, pc = np.asarray(prof.t), np.asarray(prof.c)
    f = lambda t, x: ref.rhs(level, t, x, pt, pc)  # noqa: E731
    t0 = 2 * 25 * DT  # block 2 of 25 steps
    for b in range(xs.shape[0]):
        x = np.asarray(xs[b])
        for j in range(n_steps):  # classical RK4, written out
            t = t0 + j * DT
            k1 = f(t, x)
            k2 = f(t + DT / 2, x + DT / 2 * k1)
            k3 = f(t + DT / 2, x + DT / 2 * k2)
            k4 = f(t + DT, x + DT * k3)
            x = x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        np.testing.assert_allclose(got[b], x, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("level", ["kinematic", "dynamic", "actuator"])
def test_tuple_and_array_steps_agree_to_rounding(art, level):
    loop = pj.ClosedLoop.build(pj.PWAPVController.from_artifact(art),
                               pj.Plant.from_artifact(art), level, "thesis",
                               **({} if level == "kinematic" else {"k_vel": 1.0,
                                                                   "k_torque": 1.0}))
    prof = pj.thesis_profile()
    xs, rows = _batch(loop, prof, 8, seed=5)
    steps = rows[2 * np.arange(25)[:, None] + np.arange(3)]
    step = ev._Step(loop, jnp.asarray(DT), "rk4")
    step.parts = True  # the tuple carry at every level (the kinematic one ships the array)

    def run(x, tuple_carry):
        if tuple_carry:
            y, _ = jax.lax.scan(lambda yy, st: (step(yy, st), None), step.unpack(x), steps)
            return step.pack(y)
        y, _ = jax.lax.scan(lambda yy, st: (fixed_step_at(loop, yy, jnp.asarray(DT), st),
                                            None), x, steps)
        return y

    a = np.asarray(jax.jit(jax.vmap(lambda x: run(x, True)))(xs))
    b = np.asarray(jax.jit(jax.vmap(lambda x: run(x, False)))(xs))
    scale = np.abs(b).max(axis=0)
    assert np.all(np.abs(a - b).max(axis=0) <= 1e-12 * scale), level
