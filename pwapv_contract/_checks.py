"""Names and checks that both halves and the application share, each defined once."""

from __future__ import annotations

import math


# The closed loop's levels (kinematic steering, torques, voltages) and derivative modes.
LEVELS = ("kinematic", "dynamic", "actuator")
DERIVATIVES = ("thesis", "exact")
# RK4's real stability interval: a real pole λ needs |λ·dt| ≤ 2.785. While a voltage clip is
# active the motor's electrical pole −R_a/L_a is no longer cancelled, so this bounds dt.
RK4_REAL_STABILITY = 2.785


def save_every(dt: float, dt_save: float, dt_name: str = "dt",
               save_name: str = "dt_save") -> int:
    """The number of steps of `dt` [s] per output sample of `dt_save` [s].

    **Raises:** `ValueError` naming `dt_name`/`save_name` if either is not a positive finite
    number or `dt` does not divide `dt_save` (to 10⁻⁹ relative).
    """
    for name, value in ((dt_name, dt), (save_name, dt_save)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name}: expected a positive number of seconds, found {value!r}")
    k = dt_save / dt
    if abs(k - round(k)) > 1e-9 * max(1.0, k) or round(k) < 1:
        raise ValueError(f"{dt_name}: expected a step that divides {save_name} = {dt_save:g}, "
                         f"found {dt:g}")
    return int(round(k))
