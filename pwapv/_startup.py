"""What the application layer decides once, when a process starts: JAX runs in float64."""


def enable_x64() -> None:
    """Switch JAX to float64 before any array exists.

    Called by `pwapv.cli.main` for the commands that run JAX, by each spawned tuning worker
    and by the experiment scripts; the library itself never switches it (`pwapv_jax.evaluate`
    checks it and raises). Importing JAX here does not start its backends, so
    `pwapv_jax.split_host_cpu` still works afterwards.
    """
    import jax

    jax.config.update("jax_enable_x64", True)
