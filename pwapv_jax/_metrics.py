"""Summary numbers of trajectories: final errors, settling times, peaks, usability of gains."""

import numpy as np


# A trajectory has settled once |θ| ≤ 0.05 rad, |s1| ≤ 0.02 m and |y1| ≤ 0.02 m hold until
# the end of the horizon.
SETTLE_THETA = 0.05
SETTLE_POS = 0.02
# The default convergence window: the tolerances must hold over the last 20 s of the horizon
# (`EvalSettings`, the sweep's and the tuner's `window`).
SETTLE_WINDOW = 20.0
# The one default of "does s1 count" for every convergence and settling test
# (`settling_time`, `EvalSettings`, the sweep's `[convergence] include_s1`): the strict,
# full-state definition. With the fixed-speed target s1 cannot be reduced on straight
# segments when the robot is behind, so False (heading and cross-track only) is the
# informative alternative; it is always an explicit choice.
INCLUDE_S1 = True
# The angles a convergence test can bound by its heading tolerance: the heading error θ
# ("body"), or the course over the ground relative to the path ("course"), which differs
# from θ under a lateral slip (`EvalSettings.heading`, the sweep's `[convergence] heading`).
HEADINGS = ("body", "course")
# Gains larger than this (rad/s of steering per rad or m of error) are "absurd": at 0.1 m/s
# a robot cannot use them, and they make the loop stiff.
GAIN_LIMIT = 100.0


def settling_time(t: np.ndarray, x1: np.ndarray, theta_tol: float = SETTLE_THETA,
                  pos_tol: float = SETTLE_POS, include_s1: bool = INCLUDE_S1) -> float:
    """First time after which the kinematic errors stay within tolerance; nan if never.

    **Arguments:** `t` (T,) [s]; `x1` (T, 3) [θ, s1, y1]; tolerances [rad], [m];
    `include_s1`: whether s1 must settle too (default `INCLUDE_S1`).
    """
    t, x1 = np.asarray(t), np.asarray(x1)
    ok = (np.abs(x1[:, 0]) <= theta_tol) & (np.abs(x1[:, 2]) <= pos_tol)
    if include_s1:
        ok &= np.abs(x1[:, 1]) <= pos_tol
    if not ok[-1]:
        return float("nan")
    bad = np.flatnonzero(~ok)
    return float(t[0] if bad.size == 0 else t[min(bad[-1] + 1, t.size - 1)])


def peaks(values: np.ndarray, names) -> dict[str, float]:
    """max |value| of each column, keyed by name."""
    values = np.asarray(values)
    return {n: float(np.abs(values[:, k]).max()) for k, n in enumerate(names)}


def gain_usability(controller, c_min: float, c_max: float, n_grid: int = 201,
                   limit: float = GAIN_LIMIT) -> tuple[bool, str, float]:
    """Whether a controller's gains are usable in simulation, with the reason and max |K|.

    Usable means: every decision entry is finite, Q(c) is positive definite on a dense grid
    of [c_min, c_max], and max |K_i(c)| over that grid is at most `limit`.
    """
    import jax.numpy as jnp

    arrays = [controller.Q0, controller.Q1, controller.Y0, controller.Y1, controller.k0,
              controller.k1]
    if not all(np.all(np.isfinite(np.asarray(a))) for a in arrays):
        return False, "non-finite decision variables", float("nan")
    grid = np.linspace(c_min, c_max, n_grid)
    Q0, Q1 = np.asarray(controller.Q0), np.asarray(controller.Q1)
    min_eig = min(np.linalg.eigvalsh(Q0 + c * Q1).min() for c in grid)
    if not min_eig > 0:
        return False, f"Q(c) is not positive definite (min eigenvalue {min_eig:.3g})", \
            float("nan")
    kmax = float(controller.max_abs_gain(jnp.asarray(grid)))
    if not np.isfinite(kmax) or kmax > limit:
        return False, f"max |K| = {kmax:.3g} exceeds {limit:g}", kmax
    return True, f"max |K| = {kmax:.3g} ≤ {limit:g}, min eig Q = {min_eig:.3g}", kmax
