"""The small sweep and tune configs the tests share: one writer each, so that a change of the
config format is made once. Each returns TOML text with one `key = value` per line, which the
tests edit with `str.replace` (e.g. `"seed = 3"` -> `"seed = 4"`)."""

from __future__ import annotations


def sweep_toml(*, chunk_size: int = 5, seed: int | None = 3, window: float | None = 5.0,
               counts: tuple[int, int, int] = (3, 2, 3), level: str = "kinematic") -> str:
    """A sweep of the demo controller over a small grid of initial conditions on 2 random
    profiles of 2 pieces, 20 s at dt = 0.05 s, saved every 0.5 s.

    **Arguments:** `chunk_size`: pairs per chunk; `seed`, `window` [s]: left out when None
    (the defaults then apply); `counts`: grid points of (θ, s1, y1); `level`: the loop's level.
    """
    lines = ["[simulation]", f'level = "{level}"', "t_final = 20.0", "dt = 0.05",
             "dt_save = 0.5", f"chunk_size = {chunk_size}"]
    if seed is not None:
        lines.append(f"seed = {seed}")
    if window is not None:
        lines += ["[convergence]", f"window = {window}"]
    th, s1, y1 = counts
    lines += ["[initial_conditions]", 'sampling = "grid"', "theta = [-2.0, 2.0]",
              "s1 = [-0.3, 0.3]", "y1 = [-0.5, 0.5]",
              f"counts = {{ theta = {th}, s1 = {s1}, y1 = {y1} }}",
              "[profiles]", 'kind = "random"', "count = 2", "n_pieces = 2"]
    return "\n" + "\n".join(lines) + "\n"


def tune_toml(n_ic: int = 4) -> str:
    """A tuning study's `[objective]` and `[heldout]` sets of `n_ic` initial conditions on 1
    profile each, 10 s at dt = 0.1 s, saved every 1 s, convergence window 5 s."""
    return (f"\n[objective]\nn_ic = {n_ic}\nn_profiles = 1\nt_final = 10.0\ndt = 0.1\n"
            f"dt_save = 1.0\nwindow = 5.0\n[heldout]\nn_ic = {n_ic}\nn_profiles = 1\n")
