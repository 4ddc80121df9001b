"""Size limits checked before anything is allocated, and the sane bounds of initial states.

Every command first computes how much memory and how many integration steps a request
needs, and refuses it above a limit, so that `samples = 10^12` or `dt = 10^-12` fails in the
first second instead of allocating terabytes or running for days. The memory limit is
`DEFAULT_MAX_MEMORY_GB` unless the command line sets another (`--max-memory GB`), the step
limit `DEFAULT_MAX_STEPS` unless `--max-steps N` does. The estimates are deliberately rough
(within a factor of about two of the measured peak); they guard against typos and absurd
requests, not against running out of memory by a few percent.
"""

from __future__ import annotations

import math

from ._errors import InputError


DEFAULT_MAX_MEMORY_GB = 8.0
# Fixed RK4 steps of one trajectory: 10^8 steps of the kinematic loop take about a minute on
# one CPU core; a sweep multiplies that by its pairs, so this bounds only a single trajectory.
DEFAULT_MAX_STEPS = 100_000_000

# Bounds on an initial state: an angle error beyond ten turns or a distance beyond 1 km is a
# typo, and 1e300 would overflow the first step (or the control energy) into inf. Units: rad
# for theta, the state's own unit (m, m/s, rad/s, N·m) for every other entry.
STATE_BOUNDS = {"theta": 10 * math.pi}
STATE_BOUND_DEFAULT = 1e3
STATE_UNITS = {"theta": "rad", "s1": "m", "y1": "m", "u": "m/s", "r": "rad/s", "T_R": "N·m",
               "T_L": "N·m"}
# The axes a sweep's initial conditions may span, in their order; u, r: optional higher-level
# states [m/s, rad/s].
IC_AXES = ("theta", "s1", "y1", "u", "r")


def state_bound(name: str) -> float:
    """The largest |value| allowed for initial state `name` (see `STATE_BOUNDS`)."""
    return STATE_BOUNDS.get(name, STATE_BOUND_DEFAULT)


def state_bound_text(name: str) -> str:
    """`|name| <= bound unit`, as the messages state it."""
    bound = state_bound(name)
    shown = f"10 pi = {bound:.4g}" if name == "theta" else f"{bound:g}"
    return f"|{name}| <= {shown} {STATE_UNITS.get(name, '')}".rstrip()


def limit_value(value, option: str, default: float, integer: bool = False) -> float:
    """A limit given on the command line, checked: positive and finite (None: `default`).

    **Raises:** `InputError` naming `option`, the value and what is allowed.
    """
    if value is None:
        return default
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if not (math.isfinite(v) and v > 0) or (integer and v != int(v)):
        kind = "integer" if integer else "number"
        raise InputError(f"{option}: expected a positive, finite {kind}, found {value}")
    return int(v) if integer else v


def check_memory(nbytes: float, what: str, max_memory_gb: float = DEFAULT_MAX_MEMORY_GB,
                 hint: str = "") -> None:
    """Refuse a request whose estimated memory is above the limit, before it is allocated.

    **Arguments:** `nbytes`: the estimate [bytes]; `what`: the request in the user's terms,
    e.g. "[approximation] samples = 1e+12"; `max_memory_gb`: the limit [GB = 10^9 bytes];
    `hint`: what to change, appended to the message.

    **Raises:** `InputError`: "<what> needs about X GB, above the limit of Y GB (raise it
    with --max-memory); <hint>".
    """
    if not nbytes <= max_memory_gb * 1e9:  # also refuses an estimate that overflowed to nan
        need = f"{nbytes / 1e9:.3g}" if math.isfinite(nbytes) else "an unbounded amount of"
        raise InputError(f"{what} needs about {need} GB of memory, above the limit of "
                         f"{max_memory_gb:g} GB (--max-memory)" + (f"; {hint}" if hint else ""))


def check_steps(steps: float, what: str, max_steps: int = DEFAULT_MAX_STEPS,
                hint: str = "") -> None:
    """Refuse a trajectory of more fixed integration steps than `max_steps`.

    **Raises:** `InputError`: "<what> gives X steps per trajectory, above the limit of N
    (--max-steps); <hint>".
    """
    if not steps <= max_steps:
        raise InputError(f"{what} gives {steps:.3g} integration steps per trajectory, above "
                         f"the limit of {max_steps:.3g} (--max-steps)"
                         + (f"; {hint}" if hint else ""))
