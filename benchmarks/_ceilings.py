"""The machine ceilings the benchmarks compare against: one fused elementwise loop (FLOP/s)
and one streaming a·x + y (bandwidth), each the best of `reps` timed calls.

Shared by `bench_evaluate.py` (over a device mesh, float64) and `bench_step.py` (one device,
float64 and float32), so that both report the same kernels.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp


def _best_seconds(fn, *args, reps: int) -> float:
    """The shortest wall time [s] of `reps` calls of `fn(*args)` after one warm-up call."""
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best


def horner_gflops(*, n: int = 1 << 22, degree: int = 64, dtype=jnp.float64, mesh=None,
                  reps: int = 5) -> float:
    """GFLOP/s of a fused Horner loop: `degree` multiply-adds (2·degree flops) per element on
    `n` elements of `dtype`; with a one-axis `mesh` the elements are split over its devices
    (the machine's ceiling: every device runs its share)."""
    coeffs = [1.0 / (k + 1) for k in range(degree)]

    @jax.jit
    def horner(x):
        y = jnp.zeros_like(x)
        for a in coeffs:
            y = y * x + a
        return y

    x = jnp.linspace(0.0, 1.0, n, dtype=dtype)
    if mesh is not None:
        x = jax.device_put(x, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(
            mesh.axis_names[0])))
    return 2 * degree * n / _best_seconds(horner, x, reps=reps) / 1e9


def axpy_gbps(*, n: int = 1 << 24, dtype=jnp.float64, reps: int = 5) -> float:
    """GB/s of a streaming a·x + y over `n` elements of `dtype` (2 reads and 1 write each)."""
    x = jnp.linspace(0.0, 1.0, n, dtype=dtype)
    y = jnp.linspace(1.0, 2.0, n, dtype=dtype)
    axpy = jax.jit(lambda a, x, y: a * x + y)
    seconds = _best_seconds(axpy, jnp.asarray(2.0, dtype), x, y, reps=reps)
    return 3 * x.dtype.itemsize * n / seconds / 1e9
