"""Names and checks that both halves and the application share, each defined once."""

from __future__ import annotations

import math

from ._errors import InputError


# The closed loop's levels (kinematic steering, torques, voltages) and derivative modes.
LEVELS = ("kinematic", "dynamic", "actuator")
DERIVATIVES = ("thesis", "exact")
# RK4's real stability interval: a real pole λ needs |λ·dt| ≤ 2.785. While a voltage clip is
# active the motor's electrical pole −R_a/L_a is no longer cancelled, so this bounds dt.
RK4_REAL_STABILITY = 2.785


def divides(step: float, span: float) -> int | None:
    """How many times `step` fits in `span` (both > 0), or None if it does not divide it to
    10⁻⁹ relative; the one test behind "dt divides dt_save" and "dt_save divides t_final".
    Callers word the error in their own input's terms."""
    k = span / step
    if round(k) < 1 or abs(round(k) - k) > 1e-9 * k:
        return None
    return int(round(k))


def save_every(dt: float, dt_save: float) -> int:
    """The number of steps of `dt` [s] per output sample of `dt_save` [s].

    **Raises:** `InputError` if either is not a positive finite number or `dt` does not
    divide `dt_save`.
    """
    for name, value in (("dt", dt), ("dt_save", dt_save)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise InputError(f"{name}: expected a positive number of seconds, found {value!r}")
    k = divides(dt, dt_save)
    if k is None:
        raise InputError(f"dt: expected a step that divides dt_save = {dt_save:g}, found "
                         f"{dt:g}")
    return k
