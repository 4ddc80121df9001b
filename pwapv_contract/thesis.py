"""The thesis's numbers: their one definition in the project.

LeBel (2007), *Path Following Control of Wheeled Mobile Robots Combining Piecewise-Affine,
Linear Parameter-Varying, and Backstepping Theories*, chapter 6. Equation and table numbers
are the thesis's. `synthesis` builds its `thesis` preset from these values, `pwapv_jax` its
`Plant.thesis()`, its demo artifact and its scenario, and the tuning job its reference
parameters; `pwapv/examples/thesis.toml` writes them out (`tests/test_config.py` checks that it
equals the preset).
"""

from __future__ import annotations

import math
from types import MappingProxyType

import numpy as np


def _frozen(rows) -> np.ndarray:
    a = np.array(rows, dtype=float)
    a.setflags(write=False)  # a shared constant: nobody may edit it in place
    return a


# (2.13): mass [kg], inertia [kg m²], half-track c [m], wheel radius [m]. Chapter 6's text says
# c = 0.20 m, but (6.19), (6.20) and (6.28) use c = 0.10 m (the track 2c is 0.20 m).
VEHICLE = MappingProxyType({"mass": 6.0, "inertia": 8.0, "half_track": 0.10,
                            "wheel_radius": 0.05})
# (2.14)-(2.16): back-EMF K_b [V s/rad], torque constant K_m [N m/A], R_a [Ω], L_a [H].
MOTOR = MappingProxyType({"K_b": 1e-4, "K_m": 1.0, "R_a": 10.0, "L_a": 1e-3})
# The path: forward speed u = ṡ [m/s], curvature range [1/m] and rate bound |ċ| [1/(m s)].
SPEED = 0.10
CURVATURE_MIN = -1.0
CURVATURE_MAX = 1.0
CURVATURE_RATE_MAX = 2.0

# (6.3): facets of the heading error θ [rad]; slab 2 (0-based) holds θ = 0.
EDGES = (-math.pi, -math.pi / 2, -math.pi / 4, math.pi / 4, math.pi / 2, math.pi)
# (6.6), for u = 0.1 and EDGES: the θ column of A_i (rows: regions; columns: ṡ1, ẏ1
# components after the leading 0) and the offsets ã_i.
TABLE_SLOPE = _frozen([
    [0.0, 0.0836, -0.0795],
    [0.0, 0.1273, 0.0591],
    [0.0, 0.0, 0.1000],
    [0.0, -0.1273, 0.0591],
    [0.0, -0.0836, -0.0795],
])
TABLE_OFFSET = _frozen([
    [0.0, 0.0314, -0.2499],
    [0.0, 0.1000, -0.0321],
    [0.0, 0.0, 0.0],
    [0.0, 0.1000, 0.0321],
    [0.0, 0.0314, 0.2499],
])
# (6.8) and (6.9): the diagonals of W_A,i and W_a,i.
TABLE_W_A_DIAG = _frozen([
    [0.0002390, 0.0002273, 0.0002273],
    [0.0003036, 0.0001657, 0.0001657],
    [0.0002702, 0.0002262, 0.0002262],
    [0.0003036, 0.0001657, 0.0001657],
    [0.0002390, 0.0002273, 0.0002273],
])
TABLE_W_a_DIAG = _frozen([
    [0.0002273, 0.0002281, 0.0002295],
    [0.0001657, 0.0003099, 0.0001855],
    [0.0002262, 0.0002965, 0.0002305],
    [0.0001657, 0.0003099, 0.0001855],
    [0.0002273, 0.0002281, 0.0002295],
])

# Problem 5.1's chapter-6 parameters: decay rate α, S-procedure μ_i (one per region), the
# Young multipliers ε1…ε6, the bounds k_lim, λ_max and Y_lim.
ALPHA = 0.01
MU = -100.0
EPS = (7.2e6, 50.0, 100.0, 500.0, 50.0, 0.5)
K_LIM = 1.0
LAMBDA_MAX = 1e-6
Y_LIM = (20.0, 20.0, 20.0)
# "the input voltages ... less than 20 V"
V_CLAIM = 20.0
