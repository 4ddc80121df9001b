"""Sharding a batch over devices: a one-axis `Mesh` with Auto axis types, and `shard_map`.

With jax 0.10 `jax.make_mesh` defaults to Explicit axes, under which diffrax fails; the mesh
here is built with `axis_types=(AxisType.Auto,)`. `shard_map` around code that may contain
diffrax needs `check_vma=False` (diffrax #735). On CPU, `split_host_cpu` (or
`XLA_FLAGS=--xla_force_host_platform_device_count=2`, set before JAX starts) gives one
device per core.

Several hosts: call `initialize_distributed()` first on every process (it wraps
`jax.distributed.initialize`); the mesh then spans every process's devices, each process
feeds the whole (replicated) chunk and gathers the whole result, and only process 0 should
write files.
"""

from __future__ import annotations

import os

import equinox as eqx
import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P


AXIS = "batch"


def initialize_distributed(coordinator_address: str | None = None,
                           num_processes: int | None = None,
                           process_id: int | None = None) -> bool:
    """Start `jax.distributed` for a multi-host run, if asked to.

    **Arguments:** as `jax.distributed.initialize`; each defaults to the environment variables
    `PWAPV_COORDINATOR` ("host:port"), `PWAPV_NUM_PROCESSES` and `PWAPV_PROCESS_ID`. With no
    coordinator given anywhere nothing is done (single host).

    **Returns:** whether `jax.distributed.initialize` was called.
    """
    address = coordinator_address or os.environ.get("PWAPV_COORDINATOR")
    if not address:
        return False
    n = num_processes if num_processes is not None else os.environ.get("PWAPV_NUM_PROCESSES")
    i = process_id if process_id is not None else os.environ.get("PWAPV_PROCESS_ID")
    if n is None or i is None:
        raise ValueError("PWAPV_COORDINATOR is set; expected PWAPV_NUM_PROCESSES and "
                         "PWAPV_PROCESS_ID too (integers)")
    jax.distributed.initialize(coordinator_address=address, num_processes=int(n),
                               process_id=int(i))
    return True


def split_host_cpu(n: int | None = None) -> int:
    """Expose the host's CPU as `n` JAX devices, so that a sharded batch uses every core.

    XLA runs each kernel of a batched RK4 step on about one core, so on a CPU-only machine a
    chunk split over one device per core runs that much faster (measured on 2 cores: 1.6x at
    the kinematic level, 2.4x at the actuator level; see README). This sets
    `jax_num_cpu_devices`, which only takes effect before JAX has started its backends; it
    does not change which platform is the default (a GPU stays the default device).

    **Arguments:** `n`: number of CPU devices; None means the cores this process may run on,
    unless `XLA_FLAGS` already holds `--xla_force_host_platform_device_count` (then that
    stands).

    **Returns:** the number set, or 0 if nothing was changed (JAX had already started, or
    `n` is None and `XLA_FLAGS` sets the count).

    **Raises:** `ValueError` if `n` is not a positive integer.
    """
    if n is None:
        if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
            return 0
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
            os.cpu_count() or 1)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"split_host_cpu: expected a positive integer, found {n!r}")
    try:
        jax.config.update("jax_num_cpu_devices", int(n))
    except RuntimeError:  # backends already initialised: the device count is fixed
        return 0
    return int(n)


def make_mesh(devices=None) -> Mesh:
    """A one-axis mesh named "batch" over `devices` (default: all devices of all processes).

    Its axis type is `AxisType.Auto` (not jax 0.10's Explicit default, which diffrax rejects).
    """
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("make_mesh: expected at least one device, found none")
    return Mesh(np.asarray(devices), (AXIS,), axis_types=(AxisType.Auto,))


def _sharded_call(fn, mesh: Mesh, n_replicated: int, *args):
    """`fn(*args)` under `shard_map` over the mesh's one axis: the first `n_replicated`
    arguments replicated, the others split along their leading axis."""
    r, b = args[:n_replicated], args[n_replicated:]
    dyn, static = eqx.partition(r, eqx.is_array)

    def inner(d, *bb):
        return fn(*eqx.combine(d, static), *bb)

    return jax.shard_map(inner, mesh=mesh, in_specs=(P(),) + (P(AXIS),) * len(b),
                         out_specs=P(AXIS), check_vma=False)(dyn, *b)


# `fn`, `mesh` and `n_replicated` are static (hashable), so JAX's jit cache keeps one
# executable per function, mesh and argument structure: no cache of our own is needed.
_sharded_jit = eqx.filter_jit(_sharded_call)


def shard_batch_fn(fn, mesh: Mesh, n_replicated: int):
    """Wrap `fn(*replicated, *batched)` so that the batched arguments are split over `mesh`.

    **Arguments:**

    - `fn`: a function of `n_replicated` pytrees (the same on every device: e.g. the loop,
      profiles, settings), then arrays with a leading batch axis, returning a pytree of
      arrays with the same leading batch axis (vmapped inside). Pass the same function
      object each time (a module-level function): it is part of the jit cache's key.
    - `mesh`: a one-axis mesh (`make_mesh`); the batch size must divide by its size.
    - `n_replicated`: how many leading arguments are replicated.

    **Returns:** a function of the same arguments, in the same order; its outputs are
    gathered to every process (plain arrays usable with `np.asarray`).
    """
    bat = NamedSharding(mesh, P(AXIS))
    size = mesh.devices.size

    def run(*args):
        r, b = args[:n_replicated], args[n_replicated:]
        for a in jax.tree.leaves(b):  # a batched argument may be a pytree (a Perturbation)
            if a.shape[0] % size:
                raise ValueError(f"shard_batch_fn: batch of {a.shape[0]} does not divide over "
                                 f"{size} devices")
        b = tuple(jax.device_put(a, bat) for a in b)
        out = _sharded_jit(fn, mesh, n_replicated, *r, *b)
        if jax.process_count() > 1:  # pragma: no cover - needs several hosts
            from jax.experimental import multihost_utils

            out = multihost_utils.process_allgather(out, tiled=True)
        return out

    return run
