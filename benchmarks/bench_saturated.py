"""Benchmark of saturated actuator-level runs (issue 13): exp-motor at practical steps against
RK4 at the step it needs, side by side in one run, with the error of each against a stiff
reference; prints a markdown table.

    python benchmarks/bench_saturated.py            # N = 8 trajectories, 10 s, V_max = 8 V
    python benchmarks/bench_saturated.py --quick    # N = 2, 2 s: a smoke run

The loop: the demo controller at the actuator level, `exact` derivatives, thesis gains, the
voltages clipped to ±V_max. The free loop from these initial errors peaks near 20 V, so
every trajectory starts clipped, relaxes onto the clip and leaves it. The profile has a
straight start, an arc and a reversal (knots at 1, 1.5, 3, 3.5 s).

- **Reference:** diffrax Kvaerno5 (stiff, implicit), rtol 1e-10, atol 1e-12, the profile's
  knots as jump times, per trajectory.
- **Error:** per trajectory, max over the samples (every 0.1 s) and the states of
  |x − x_ref| / max_t |x_ref| per state (the "scaled state error"); the table reports the
  worst trajectory.
- **Speed:** trajectories/s of the jitted, vmapped batch (`_integrate.solve_rk4` with the
  method), timed on a second call after compiling; both methods on the same batch, in the
  same process, one after the other. exp-motor runs with `batch_axis` (its branches taken
  for the whole batch: `_integrate._exp_motor`), and once at dt = 0.01 s without it (the
  per-trajectory branches, which vmap turns into selects that compute every case).
"""

import argparse
import sys
import time
from pathlib import Path

import jax


jax.config.update("jax_enable_x64", True)
import diffrax  # noqa: E402
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import pwapv  # noqa: E402
import pwapv_contract as contract  # noqa: E402
import pwapv_jax as pj  # noqa: E402
from pwapv_jax import _integrate  # noqa: E402


DATA = Path(__file__).resolve().parent.parent / "tests" / "data"
PROF_T = np.array([0.0, 1.0, 1.5, 3.0, 3.5, 10.0])
PROF_C = np.array([0.0, 0.0, 1.0, 1.0, -1.0, -1.0])
DT_SAVE = 0.1


def initial_errors(n: int) -> np.ndarray:
    """(n, 3) kinematic initial errors [θ, s1, y1] spread over large headings."""
    rng = np.random.default_rng(13)
    theta = rng.uniform(0.8, 1.5, n) * rng.choice([-1.0, 1.0], n)
    return np.column_stack([theta, rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n)])


def reference(loop, prof, x0s, t_final):
    """Kvaerno5 at rtol 1e-10 for each full initial state (rows of x0s)."""
    ts = jnp.asarray(np.linspace(0.0, t_final, int(round(t_final / DT_SAVE)) + 1))
    term = diffrax.ODETerm(lambda t, y, a: loop.vector_field(t, y, a))
    ctrl = diffrax.ClipStepSizeController(diffrax.PIDController(rtol=1e-10, atol=1e-12),
                                          jump_ts=prof.t)

    @jax.jit
    def one(x0):
        sol = diffrax.diffeqsolve(term, diffrax.Kvaerno5(), 0.0, t_final, 1e-5, x0, args=prof,
                                  saveat=diffrax.SaveAt(ts=ts), stepsize_controller=ctrl,
                                  max_steps=1_000_000, throw=False)
        return sol.ys, sol.result == diffrax.RESULTS.successful

    out = [one(x) for x in x0s]
    assert all(bool(ok) for _, ok in out), "the stiff reference failed"
    return np.stack([np.asarray(y) for y, _ in out])


def fixed(loop, prof, x0s, t_final, dt, method, batch=True):
    """(states (N, T, n), seconds of the second call) of the vmapped fixed-step batch;
    `batch`: exp-motor branches for the whole batch (`batch_axis`), else per trajectory
    (under vmap both sides of each branch are then computed for every member)."""
    n_save = int(round(t_final / DT_SAVE))
    every = contract.save_every(dt, DT_SAVE)
    axis = "batch" if batch else None
    run = eqx.filter_jit(jax.vmap(lambda x: _integrate.solve_rk4(
        loop, prof, x, 0.0, dt, n_save, every, method, batch_axis=axis).x, axis_name=axis))
    run(x0s).block_until_ready()
    t0 = time.perf_counter()
    xs = run(x0s).block_until_ready()
    return np.asarray(xs), time.perf_counter() - t0


def scaled_error(xs, ref):
    scale = np.maximum(np.abs(ref).max(axis=1, keepdims=True), 1e-12)
    return float((np.abs(xs - ref) / scale).max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=8, help="trajectories in the batch")
    ap.add_argument("--t-final", type=float, default=10.0, help="horizon [s]")
    ap.add_argument("--v-max", type=float, default=8.0, help="voltage limit [V]")
    ap.add_argument("--quick", action="store_true", help="N = 2, 2 s")
    args = ap.parse_args()
    n, t_final = (2, 2.0) if args.quick else (args.n, args.t_final)
    art = pwapv.load_artifact(DATA / "jax_demo_controller.json")
    ctl, plant = pj.PWAPVController.from_artifact(art), pj.Plant.from_artifact(art)
    prof = pj.CurvatureProfile(jnp.asarray(PROF_T), jnp.asarray(PROF_C))
    loop = pj.ClosedLoop.build(ctl, plant, "actuator", "exact", v_max=args.v_max)
    x0s = jnp.stack([loop.initial_state(jnp.asarray(x), prof) for x in initial_errors(n)])
    t0 = time.perf_counter()
    ref = reference(loop, prof, x0s, t_final)
    t_ref = time.perf_counter() - t0
    rows = []
    for method, dt, batch in (("exp-motor", 0.02, True), ("exp-motor", 0.01, True),
                              ("exp-motor", 0.005, True), ("exp-motor", 0.01, False),
                              ("rk4", 2.5e-4, True), ("rk4", 2e-4, True)):
        xs, secs = fixed(loop, prof, x0s, t_final, dt, method, batch)
        err = scaled_error(xs, ref) if np.all(np.isfinite(xs)) else float("inf")
        name = method if batch or method == "rk4" else f"{method} (per-trajectory branches)"
        rows.append((name, dt, err, n / secs, secs))
    base = next(r for r in rows if r[:2] == ("rk4", 2e-4))[3]
    print(f"saturated actuator level, V_max = {args.v_max:g} V, N = {n}, {t_final:g} s, "
          f"{jax.devices()[0].platform}; reference Kvaerno5 rtol 1e-10 ({t_ref:.1f} s)\n")
    print("| method | dt [s] | scaled state error | trajectories/s | speed-up vs RK4 2e-4 |")
    print("|---|---|---|---|---|")
    for method, dt, err, rate, _ in rows:
        print(f"| {method} | {dt:g} | {err:.2g} | {rate:.3g} | {rate / base:.1f}× |")


if __name__ == "__main__":
    main()
