"""Benchmark of the batched evaluator (issue 4); prints a markdown table.

    python benchmarks/bench_evaluate.py            # full: N = 4096 actuator, 1e5 kinematic
    python benchmarks/bench_evaluate.py --quick    # small sizes, a smoke run
    python benchmarks/bench_evaluate.py --before dfeeb70   # + that commit's evaluator, 1 device
    python benchmarks/bench_evaluate.py --device gpu       # 1e6 actuator-level trajectories

`--device auto` (the default) uses a GPU when JAX sees one and the CPU otherwise; `--device
gpu` without a GPU stops at once with a message saying so (exit code 2). On a GPU the run is
the scale measurement only (section 4); `--scale-only` runs that section on any device.

1. **Against scipy.** Trajectories/s of the batched actuator-level simulation (JAX, RK4 in
   `lax.scan`, vmapped, chunks of `--chunk`; `--also dopri8:0.25` adds the 8th-order method
   at that step, measured the same way in the same run) against a loop of
   `scipy.integrate.solve_ivp(method="LSODA")` over the same closed loop, written here in
   numpy (and checked against the JAX vector field). N = 4096 initial conditions, 200 s.
   scipy is timed on a subset (`--scipy-n`) and its per-trajectory rate is reported.
   *Matched accuracy*: both are compared with a tight diffrax Tsit5 reference (rtol 1e-10) on
   that subset; the error is the max over the subset and over t = 0, 1, ..., 200 s of the
   kinematic error |x1_method(t) − x1_ref(t)|∞ [rad or m]. LSODA gets the loosest tolerance
   (from a ladder 1e-3, 3e-4, 1e-4, ... 1e-11, atol = rtol/100) whose error is no larger than
   RK4's. LSODA is restarted at each knot of c(t), where ċ jumps (each piece integrated on
   its own, with its own slope), as RK4 splits its step there.
   Initial errors are drawn near the path (|θ0| ≤ 0.5, |s1_0|, |y1_0| ≤ 0.2), where the loop
   converges and the comparison means something.
2. **Against the machine.** FLOP/s of the compiled chunk from XLA's cost analysis
   (`lower(...).compile().cost_analysis()["flops"]`) over its measured time, against a
   measured fused-elementwise ceiling (one jitted Horner polynomial of degree 64 over 2²²
   doubles: 128 flops per element, one fused loop).
3. **A large run.** 10⁵ kinematic trajectories over 200 s (dt = 0.05 s).
4. **At scale** (`--device gpu` or `--scale-only`): N actuator-level trajectories (10⁶ on a
   GPU) over 200 s in chunks of `--chunk` (2¹⁷ on a GPU), with the achieved FLOP/s and memory
   bandwidth (XLA's cost analysis: flops and bytes accessed of one vmapped RK4 step, sample
   and curvature table, times their counts, over the measured time) against measured
   ceilings on the same device (the Horner loop above; a streaming a·x + y over 2²⁶ doubles)
   and against the card's datasheet peaks where its name is in `PEAKS`. "Bytes accessed"
   counts every kernel's operands and results: on a GPU that is traffic to HBM between
   kernels; on a CPU most of it stays in cache, so it can exceed the streaming figure.
5. **Before/after** (`--before REV`): the actuator-level chunk timed with this tree's
   evaluator and with `pwapv_jax/_evaluate.py` as of git revision REV, interleaved, on one
   device, and their metrics compared.
"""

import argparse
import math
import os
import sys
import time
from pathlib import Path

import jax


jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from scipy.integrate import solve_ivp  # noqa: E402


sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _ceilings import axpy_gbps, horner_gflops  # noqa: E402

import pwapv  # noqa: E402
import pwapv_jax as pj  # noqa: E402
from pwapv_jax import (
    _evaluate as ev,  # noqa: E402
    _integrate,  # noqa: E402
)


# One JAX CPU device per core, before JAX starts (`pwapv sweep` does the same by default):
# XLA runs each batched kernel on about one core, so the batch is sharded over the cores.
N_CPU_DEVICES = pj.split_host_cpu()


T_FINAL = 200.0
# LSODA's tolerances, loosest first: it gets the first whose error is no larger than RK4's.
LADDER = (1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9,
          3e-10, 1e-10, 3e-11, 1e-11)
K_BS = 1.0


# ---- the actuator-level closed loop in numpy (thesis derivatives, no saturation) --------
class NumpyLoop:
    """(5.31) with (5.17), (5.20), (5.35)–(5.37) as in `pwapv_jax._closed_loop`, in numpy."""

    def __init__(self, art, profile):
        d = art["decision"]
        self.Q0, self.Q1 = np.asarray(d["Q"]["c0"]), np.asarray(d["Q"]["c1"])
        self.Y0, self.Y1 = np.asarray(d["Y"]["c0"]), np.asarray(d["Y"]["c1"])
        self.k0, self.k1 = np.asarray(d["k"]["c0"]), np.asarray(d["k"]["c1"])
        self.edges = np.asarray(art["regions"]["edges"], float)
        self.kv = self.kt = K_BS
        v, mo = art["vehicle"], art["motor"]
        self.M, self.I, self.c, self.rw = v["mass"], v["inertia"], v["half_track"], \
            v["wheel_radius"]
        self.Kb, self.Km, self.Ra, self.La = mo["K_b"], mo["K_m"], mo["R_a"], mo["L_a"]
        self.sd = float(art["path"]["speed"])
        self.pt, self.pc = np.asarray(profile.t), np.asarray(profile.c)
        self.slopes = np.diff(self.pc) / np.diff(self.pt)

    def curv(self, t, piece=None):
        """c(t) and ċ(t); `piece`: the index of the piece whose slope ċ is (so that an
        integration over one piece never reads the next one's slope at its end)."""
        j = np.searchsorted(self.pt, t, side="right") - 1 if piece is None else piece
        rate = self.slopes[min(max(j, 0), len(self.slopes) - 1)] if 0 <= j < len(
            self.slopes) else 0.0
        return np.interp(t, self.pt, self.pc), rate

    def solve(self, x0, t_final, t_eval, tol):
        """LSODA from 0 to `t_final`, restarted at every knot of c(t) (where ċ jumps, which
        an integrator that steps over it pays for in rejected steps), the values at
        `t_eval` (T, N). rtol = `tol`, atol = tol/100."""
        edges = np.concatenate([[0.0], self.pt[(self.pt > 0) & (self.pt < t_final)],
                                [t_final]])
        out, x = np.full((len(t_eval), len(x0)), np.nan), np.asarray(x0, float)
        for a, b in zip(edges[:-1], edges[1:]):
            sel = (t_eval >= a) & (t_eval < b)
            piece = np.searchsorted(self.pt, a, side="right") - 1
            sol = solve_ivp(lambda t, y: self.f(t, y, piece), (a, b), x, method="LSODA",
                            rtol=tol, atol=tol * 1e-2, t_eval=np.append(t_eval[sel], b))
            out[sel] = sol.y.T[:-1]
            x = sol.y[:, -1]
        out[t_eval == t_final] = x
        return out

    def kin(self, x1, u, r, c):
        th, s1, y1 = x1
        sd = self.sd
        return np.array([r - c * sd, u * math.cos(th) + c * sd * y1 - sd,
                         u * math.sin(th) - c * sd * s1])

    def wrap(self, x1):
        x = x1.copy()
        x[0] = math.pi - (math.pi - x[0]) % (2 * math.pi)
        return x

    def law(self, x1, c):
        xw = self.wrap(x1)
        i = int(np.clip(np.searchsorted(self.edges, xw[0], side="left") - 1, 0,
                        len(self.k0) - 1))
        Q = self.Q0 + c * self.Q1
        P = np.linalg.inv(Q)
        K = ((self.Y0[i] + c * self.Y1[i]) @ P)[0]
        k = (self.k0[i] + c * self.k1[i])[0]
        return K, k, xw, P

    def torques_for(self, au, ar):
        common = 0.5 * self.M * self.rw * au
        diff = 0.5 * self.I * self.rw / self.c * ar
        return np.array([common + diff, common - diff])

    def body_acc(self, T):
        return np.array([(T[0] + T[1]) / (self.M * self.rw),
                         self.c * (T[0] - T[1]) / (self.I * self.rw)])

    def f(self, t, x, piece=None):
        c, cd = self.curv(t, piece)
        T, u, r, x1 = x[:2], x[2], x[3], x[4:]
        th = x1[0]
        sd = self.sd
        x1d = self.kin(x1, u, r, c)
        K, k, xw, P = self.law(x1, c)
        rd = K @ xw + k
        grad = 2.0 * P @ xw
        gu = np.array([0.0, math.cos(th), math.sin(th)])
        # (5.17) with ṙ_des of (5.20)
        rd_dot = K @ x1d
        Tdes = self.torques_for(-self.kv * (u - sd) - grad @ gu,
                                rd_dot - self.kv * (r - rd) - grad[0])
        # (5.35)-(5.37) in the form of (6.29), K held constant
        ud, rdot = self.body_acc(T)
        thd, s1d, y1d = x1d
        s1, y1 = x1[1], x1[2]
        x1dd = np.array([rdot - cd * sd,
                         ud * math.cos(th) - u * math.sin(th) * thd + cd * sd * y1
                         + c * sd * y1d,
                         ud * math.sin(th) + u * math.cos(th) * thd - cd * sd * s1
                         - c * sd * s1d])
        rd_dd = K @ x1dd
        xi_r_dot = rdot - K @ x1d
        dP = -P @ self.Q1 @ P
        grad_dot = 2.0 * cd * (dP @ xw) + 2.0 * P @ x1d
        gu_dot = np.array([0.0, -thd * math.sin(th), thd * math.cos(th)])
        Tdes_dot = self.torques_for(-self.kv * ud - grad_dot @ gu - grad @ gu_dot,
                                    rd_dd - self.kv * xi_r_dot - grad_dot[0])
        a = (u - sd) / (self.M * self.rw)
        b = (r - rd) * self.c / (self.I * self.rw)
        Tdot_cmd = Tdes_dot - self.kt * (T - Tdes) - np.array([a + b, a - b])
        phid = np.array([u + self.c * r, u - self.c * r]) / self.rw
        V = self.La / self.Km * Tdot_cmd + self.Kb * phid + self.Ra * T / self.Km
        Tdot = self.Km / self.La * (V - self.Ra * T / self.Km - self.Kb * phid)
        return np.concatenate([Tdot, self.body_acc(T), x1d])


def timed(fn, *args):
    t = time.perf_counter()
    out = fn(*args)
    jax.block_until_ready(out)
    return out, time.perf_counter() - t


# Datasheet peaks (FP64 vector FLOP/s without tensor cores, FP32, memory bandwidth), by a
# substring of `jax.Device.device_kind`; NVIDIA's published figures.
PEAKS = {
    "H200": {"fp64": 34e12, "fp32": 67e12, "bw": 4.8e12},
    "H100 PCIe": {"fp64": 26e12, "fp32": 51e12, "bw": 2.0e12},
    "H100": {"fp64": 34e12, "fp32": 67e12, "bw": 3.35e12},  # SXM
    "A100": {"fp64": 9.7e12, "fp32": 19.5e12, "bw": 2.0e12},  # 80 GB SXM
}


def gpus() -> list:
    """The GPUs JAX sees (empty if none, or if no CUDA-enabled jaxlib is installed)."""
    try:
        return jax.devices("gpu")
    except RuntimeError:
        return []


def counted_cost(loop, settings, prof, batch, x0s, m):
    """(flops, bytes) per trajectory of one fixed step (`settings.method`) and one metric
    sample, and per chunk of one block's curvature table, by XLA's cost analysis on `m`
    trajectories.

    XLA's cost analysis counts a while loop's body once, so the pieces that the chunk repeats
    are counted on their own; inputs are built outside the counted code.
    """
    def cost_of(fn, *a):
        c = jax.jit(fn).lower(*a).compile().cost_analysis()
        c = c[0] if isinstance(c, list) else c
        return float(c.get("flops", float("nan"))), float(c.get("bytes accessed", float("nan")))

    xs = jax.vmap(lambda x0: ev.full_initial_state(loop, x0, prof))(jnp.asarray(x0s[:m]))
    stages = jnp.broadcast_to(ev._block_stages(prof, 0, settings, jnp.float64),
                              (m, 2 * settings.save_every + 1, 2))
    step = cost_of(jax.vmap(lambda x, st: _integrate.fixed_step_at(loop, x, settings.dt, st[:3],
                                                                   settings.method)), xs, stages)
    sample = cost_of(jax.vmap(lambda x, st: ev._sample(loop, settings, x, st[0, 0],
                                                       st[0, 1])), xs, stages)
    table = cost_of(lambda pb: jax.vmap(lambda t, c: ev._block_stages(
        pj.CurvatureProfile(t, c), 1, settings, jnp.float64))(pb.t, pb.c), batch)
    return [v / m for v in step], [v / m for v in sample], table


def scale_run(args, loop, prof, x0s, machine):
    """Section 4: N actuator-level trajectories on the default device, FLOP/s and bandwidth
    against measured ceilings and the datasheet."""
    dev = jax.devices()[0]
    settings = ev.EvalSettings.make(T_FINAL, args.dt, 0.5)
    batch = ev.stack_profiles([prof])
    pidx = np.zeros(args.n, int)
    ev.evaluate(loop, batch, x0s[: args.chunk], pidx[: args.chunk], settings,
                chunk_size=args.chunk)  # compile
    res, t_run = timed(lambda: ev.evaluate(loop, batch, x0s, pidx, settings,
                                           chunk_size=args.chunk))
    step, sample, table = counted_cost(loop, settings, prof, batch, x0s,
                                       min(args.chunk, 4096))
    n_steps = settings.n_save * settings.save_every
    n_chunks = -(-args.n // args.chunk)
    total = [args.n * (step[i] * n_steps + sample[i] * (settings.n_save + 1))
             + n_chunks * table[i] * settings.n_save for i in range(2)]
    flops, nbytes = total[0] / t_run, total[1] / t_run
    f_ceiling = horner_gflops() * 1e9
    b_ceiling = axpy_gbps(n=1 << 26) * 1e9
    rows = [
        (f"actuator level, {args.n:,} trajectories x 200 s, RK4 dt {args.dt:g} s, float64, "
         f"chunks of {args.chunk:,} on {dev.platform} ({dev.device_kind})",
         f"{t_run:.1f} s", f"{args.n / t_run:,.0f} traj/s; converged "
         f"{100 * res['converged'].mean():.1f} %; failed {int(res['failed'].sum())}"),
        ("achieved FLOP/s (XLA cost analysis / time)", f"{flops / 1e9:,.1f} GFLOP/s",
         f"{100 * flops / f_ceiling:.1f} % of the measured elementwise ceiling "
         f"{f_ceiling / 1e9:,.1f} GFLOP/s"),
        ("achieved memory traffic (XLA bytes accessed / time)", f"{nbytes / 1e9:,.1f} GB/s",
         f"{100 * nbytes / b_ceiling:.1f} % of the measured a*x+y bandwidth "
         f"{b_ceiling / 1e9:,.1f} GB/s"),
    ]
    peak = next((v for k, v in PEAKS.items() if k in dev.device_kind), None)
    if peak is not None:
        rows.append((f"against the datasheet of {dev.device_kind} (FP64 {peak['fp64'] / 1e12:g} "
                     f"TFLOP/s, {peak['bw'] / 1e12:g} TB/s)",
                     f"{100 * flops / peak['fp64']:.2f} % FP64, "
                     f"{100 * nbytes / peak['bw']:.1f} % bandwidth", ""))
    elif dev.platform == "gpu":
        rows.append((f"no datasheet entry for {dev.device_kind!r} in PEAKS", "", ""))
    print(f"\nMachine: {machine}; jax {jax.__version__}\n")
    print("| measurement | result | notes |")
    print("|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} |")


def load_evaluator_at(rev: str):
    """`pwapv_jax/_evaluate.py` as of git revision `rev`, as module
    `pwapv_jax._evaluate_before` (its relative imports resolve against this tree)."""
    import importlib.util
    import subprocess

    root = Path(__file__).resolve().parent.parent
    src = subprocess.run(["git", "show", f"{rev}:pwapv_jax/_evaluate.py"], cwd=root,
                         capture_output=True, text=True, check=True).stdout
    name = "pwapv_jax._evaluate_before"
    module = importlib.util.module_from_spec(importlib.util.spec_from_loader(name, None))
    module.__package__ = "pwapv_jax"
    sys.modules[name] = module
    exec(compile(src, f"{rev}:pwapv_jax/_evaluate.py", "exec"), module.__dict__)
    return module


def before_after(rev, loop, prof, x0s, args, reps=3):
    """Rows of section 5: this tree's evaluator against REV's on one device, interleaved."""
    old = load_evaluator_at(rev)
    n = args.chunk
    pidx = np.zeros(n, int)

    def run(m):
        return m.evaluate(loop, m.stack_profiles([prof]), x0s[:n], pidx,
                          m.EvalSettings.make(T_FINAL, args.dt, 0.5), chunk_size=n)

    out = {"before": run(old), "after": run(ev)}  # compile both
    best = {"before": math.inf, "after": math.inf}
    for _ in range(reps):
        for name, m in (("before", old), ("after", ev)):
            best[name] = min(best[name], timed(run, m)[1])
    diff = max(float(np.nanmax(np.abs(out["after"][k] - out["before"][k])
                               / np.maximum(np.abs(out["before"][k]), 1e-300)))
               for k in ev.METRICS if k not in ("failed", "converged", "switches")
               and np.isfinite(out["before"][k]).any())
    same_flags = all(np.array_equal(out["after"][k], out["before"][k])
                     for k in ("failed", "converged", "switches"))
    return [
        (f"actuator level, {n} trajectories x 200 s on 1 device: evaluator of {rev}",
         f"{n / best['before']:,.1f} traj/s", f"{best['before']:.2f} s (best of {reps})"),
        ("the same, this tree's evaluator", f"{n / best['after']:,.1f} traj/s",
         f"{best['after']:.2f} s; after/before time = {best['after'] / best['before']:.3f}; "
         f"max relative metric difference {diff:.1e}; flags and switches "
         f"{'identical' if same_flags else 'DIFFER'}"),
    ]


def method_and_step(text: str):
    """("dopri8", 0.25) from "dopri8:0.25" (`--also`)."""
    method, _, dt = text.partition(":")
    try:
        step = float(dt)
    except ValueError:
        step = math.nan
    if method not in ("rk4", "dopri8") or not (math.isfinite(step) and step > 0):
        raise argparse.ArgumentTypeError(f"expected METHOD:DT with METHOD rk4 or dopri8 and "
                                         f"DT > 0 [s], found {text!r}")
    return method, step


def against_scipy(args, loop, prof, x0s, nl, mesh, method, dt):
    """Rows of sections 1 and 2 for the fixed-step `method` at step `dt` [s]: its error on
    the subset, LSODA at matched accuracy, the batched JAX rate (sharded and on one device),
    and its FLOP/s against the Horner ceiling."""
    name = {"rk4": "RK4", "dopri8": "dopri8"}[method]
    sub = args.scipy_n
    refs, fixed_err = [], 0.0
    t_eval = np.linspace(0.0, T_FINAL, 201)
    for b in range(sub):
        ref = pj.simulate(loop, prof, jnp.asarray(x0s[b]), T_FINAL, dt_save=1.0,
                          rtol=1e-10, atol=1e-12, max_steps=2_000_000)
        fast = pj.simulate(loop, prof, jnp.asarray(x0s[b]), T_FINAL, dt_save=1.0,
                           method=method, dt=dt)
        refs.append(np.asarray(ref.x))
        fixed_err = max(fixed_err, float(np.abs(np.asarray(fast.x) - refs[-1])[:, -3:].max()))
    chosen = None
    for tol in LADDER:
        err, spent = 0.0, 0.0
        for b in range(sub):
            x = np.asarray(loop.initial_state(jnp.asarray(x0s[b]), prof))
            t0 = time.perf_counter()
            ys = nl.solve(x, T_FINAL, t_eval, tol)
            spent += time.perf_counter() - t0
            err = max(err, float(np.abs(ys - refs[b])[:, -3:].max()))
        chosen = (tol, err, spent)
        if err <= fixed_err:
            break
    tol, lsoda_err, lsoda_time = chosen
    scipy_rate = sub / lsoda_time

    settings = ev.EvalSettings.make(T_FINAL, dt, 0.5, method=method)
    batch = ev.stack_profiles([prof])
    pidx = np.zeros(args.n, int)

    def run_jax(m):
        ev.evaluate(loop, batch, x0s[: args.chunk], pidx[: args.chunk], settings,
                    chunk_size=args.chunk, mesh=m)  # compile
        return timed(lambda: ev.evaluate(loop, batch, x0s, pidx, settings,
                                         chunk_size=args.chunk, mesh=m))[1]

    jax_time = run_jax(mesh)
    one_time = run_jax(None) if mesh is not None else jax_time
    jax_rate, one_rate = args.n / jax_time, args.n / one_time
    n_dev = len(jax.devices())
    rows = [(f"actuator level, JAX {name} dt = {dt:g} s, chunks of {args.chunk} sharded "
             f"over {n_dev} CPU devices, N = {args.n}, 200 s", f"{jax_rate:,.1f} traj/s",
             f"{jax_time:.1f} s; max kinematic error {fixed_err:.2e}")]
    if mesh is not None:
        rows.append((f"actuator level, {name} dt = {dt:g} s on 1 device (about one core)",
                     f"{one_rate:,.1f} traj/s", f"{one_time:.1f} s"))
    rows.append((f"actuator level, scipy LSODA (rtol {tol:g}, atol {tol * 1e-2:g}), loop over "
                 f"{sub} of the N (one process)", f"{scipy_rate:,.2f} traj/s",
                 f"{lsoda_time / sub:.2f} s per trajectory; max kinematic error "
                 f"{lsoda_err:.2e}"))
    matched = lsoda_err <= fixed_err
    rows.append((f"{name} dt = {dt:g} s: speed-up at matched accuracy (JAX on all devices / "
                 f"the scipy loop)", f"{jax_rate / scipy_rate:,.0f}x",
                 "target >= 100x; >= 200x at dt = 0.02 s (issue 14)" if matched else
                 f"NOT matched: LSODA's tightest tolerance is less accurate than {name}, so "
                 f"this is a lower bound"))
    if mesh is not None:
        rows.append((f"speed-up per core (JAX on 1 device / the scipy loop; a scipy loop "
                     f"spread over {n_dev} processes would be at most {n_dev}x faster)",
                     f"{one_rate / scipy_rate:,.0f}x", ""))

    # FLOP/s of the batched run above, against the machine
    step, sample, table = counted_cost(loop, settings, prof, batch, x0s, args.chunk)
    step, sample, table = step[0], sample[0], table[0]
    n_steps = settings.n_save * settings.save_every
    n_chunks = -(-args.n // args.chunk)
    flops = (args.n * (step * n_steps + sample * (settings.n_save + 1))
             + n_chunks * table * settings.n_save)
    ceiling = horner_gflops(mesh=mesh)
    achieved = flops / jax_time / 1e9
    rows.append((f"achieved FLOP/s of that run on {n_dev} devices (XLA cost analysis / time)",
                 f"{achieved:.2f} GFLOP/s",
                 f"{flops:.3g} flops: {step:.0f} per {name} step and trajectory x {n_steps} "
                 f"steps x {args.n} trajectories, plus samples"))
    rows.append((f"fused-elementwise ceiling (Horner deg 64, 2^22 f64, over {n_dev} devices)",
                 f"{ceiling:.2f} GFLOP/s", f"achieved = {100 * achieved / ceiling:.1f} % of it"))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    ap.add_argument("--n", type=int, default=None,
                    help="actuator-level batch size (default 4096; 1e6 on a GPU)")
    ap.add_argument("--n-large", type=int, default=100_000, help="kinematic large run")
    ap.add_argument("--scipy-n", type=int, default=8, help="scipy LSODA subset size")
    ap.add_argument("--chunk", type=int, default=None,
                    help="actuator-level chunk size (default 1024; 2^17 on a GPU)")
    ap.add_argument("--dt", type=float, default=0.05, help="RK4 step at the actuator level")
    ap.add_argument("--also", metavar="METHOD:DT", type=method_and_step, nargs="*", default=[],
                    help="also measure section 1 and 2 with these fixed-step methods and steps "
                         "in the same run, e.g. dopri8:0.25")
    ap.add_argument("--device", choices=("auto", "cpu", "gpu"), default="auto",
                    help="gpu: the scale run of 1e6 trajectories (section 4); auto: gpu if "
                         "JAX sees one")
    ap.add_argument("--scale-only", action="store_true",
                    help="run only section 4 (what --device gpu runs), on any device")
    ap.add_argument("--before", metavar="REV",
                    help="also time the evaluator of git revision REV (section 5)")
    args = ap.parse_args(argv)
    if args.device == "cpu":  # before JAX starts its backends
        jax.config.update("jax_platforms", "cpu")
    found = [] if args.device == "cpu" else gpus()
    if args.device == "gpu" and not found:
        print("bench_evaluate: --device gpu: JAX sees no GPU here (jax.devices('gpu') fails; "
              "a CUDA build of jaxlib, e.g. pip install 'jax[cuda12]', and an NVIDIA GPU are "
              "needed); run with --device cpu, or --device auto to pick what exists",
              file=sys.stderr)
        return 2
    on_gpu = args.device == "gpu" or (args.device == "auto" and bool(found))
    if args.n is None:
        args.n = 1_000_000 if on_gpu else 4096
    if args.chunk is None:
        args.chunk = 1 << 17 if on_gpu else 1024
    if args.quick:
        args.n, args.n_large, args.scipy_n = 256, 2048, 2
    args.chunk = min(args.chunk, args.n)

    art = pwapv.load_artifact(Path(__file__).resolve().parent.parent / "tests" / "data"
                              / "jax_demo_controller.json")
    ctl, plant = pj.PWAPVController.from_artifact(art), pj.Plant.from_artifact(art)
    # Backstepping gains of 1/s instead of the thesis's α/2 = 0.005 1/s (findings: with α/2
    # the error states drift for minutes and the trajectories are not comparable).
    loop = pj.ClosedLoop.build(ctl, plant, "actuator", "thesis", k_vel=K_BS, k_torque=K_BS)
    prof = pj.thesis_profile()
    rng = np.random.default_rng(0)
    # Initial errors near the path, where the loop converges: far from it the demo design
    # does not (s1 drifts), and then no two integrators agree over 200 s.
    x0s = rng.uniform([-0.5, -0.2, -0.2], [0.5, 0.2, 0.2], (args.n, 3))
    rows = []
    dev = jax.devices()[0]
    mesh = pj.make_mesh() if len(jax.devices()) > 1 else None
    machine = (f"{dev.platform} ({dev.device_kind}), {os.cpu_count()} CPU cores visible, "
               f"{len(jax.devices())} JAX devices")
    if on_gpu or args.scale_only:
        scale_run(args, loop, prof, x0s, machine)
        return 0

    # -- numpy loop = JAX loop
    nl = NumpyLoop(art, prof)
    for b in range(4):
        x = np.asarray(loop.initial_state(jnp.asarray(x0s[b]), prof))
        t = float(rng.uniform(0, 150))
        want = np.asarray(loop.vector_field(t, jnp.asarray(x), prof))
        np.testing.assert_allclose(nl.f(t, x), want, rtol=1e-9, atol=1e-12)

    for method, dt in [("rk4", args.dt), *args.also]:
        rows.extend(against_scipy(args, loop, prof, x0s, nl, mesh, method, dt))

    # -- large kinematic run
    kin = pj.ClosedLoop.build(ctl, plant, "kinematic")
    ks = ev.EvalSettings.make(T_FINAL, 0.05, 0.5)
    profs = ev.stack_profiles([pj.random_profile(s, T_FINAL, -1, 1, 2) for s in range(16)])
    X = rng.uniform([-math.pi, -1, -1], [math.pi, 1, 1], (args.n_large, 3))
    P = rng.integers(0, 16, args.n_large)
    kc = min(4096, args.n_large)
    for dtype in ("float64", "float32"):
        ev.evaluate(kin, profs, X[:kc], P[:kc], ks, chunk_size=kc, dtype=dtype, mesh=mesh)
        res, t_large = timed(lambda: ev.evaluate(kin, profs, X, P, ks, chunk_size=kc,
                                                 dtype=dtype, mesh=mesh))
        rows.append((f"kinematic level, {args.n_large:,} trajectories x 200 s, dt 0.05, "
                     f"{dtype}, 16 random profiles", f"{t_large:.1f} s",
                     f"{args.n_large / t_large:,.0f} traj/s; target <= 120 s; converged "
                     f"{100 * res['converged'].mean():.1f} %"))

    if args.before:
        rows.extend(before_after(args.before, loop, prof, x0s, args))

    print(f"\nMachine: {machine}; jax {jax.__version__}; load average "
          f"{os.getloadavg()[0]:.1f} at the end (shared machine: timings are noisy)\n")
    print("| measurement | result | notes |")
    print("|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} |")


if __name__ == "__main__":
    sys.exit(main())
