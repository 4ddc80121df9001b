"""The chapter-6-like scenario: the path, the horizon and the five initial conditions.

The thesis's path (figure 6.2) is not in its text; this one follows its description:
straight lines and circles, c ∈ [−1, 1] 1/m, |ċ| ≤ 2 1/(m·s), ending on a straight line,
driven at ṡ = 0.10 m/s.
"""

import math

import numpy as np

from pwapv_contract import thesis

from ._paths import CurvatureProfile, profile_from_segments


THESIS_T_FINAL = 250.0
THESIS_SEGMENTS = (
    ("straight", 2.0),
    ("arc", 1.0, math.pi / 2),       # left quarter circle, R = 1 m
    ("straight", 2.0),
    ("arc", -1.0, math.pi),          # right half circle, R = 1 m
    ("straight", 1.5),
    ("arc", 0.5, math.pi),           # left quarter circle, R = 2 m
    ("straight", 8.0),               # the final straight line
)
# [θ rad, s1 m, y1 m]; the first is the thesis's particular case: on the path, θ = π.
THESIS_X0S = np.array([
    [math.pi, 0.0, 0.0],
    [0.0, 0.5, 0.5],
    [-math.pi / 2, 0.3, -0.5],
    [math.pi / 2, 0.2, 0.8],
    [math.pi / 4, -0.3, -0.3],
])


def thesis_profile(speed: float = thesis.SPEED, rate_max: float = thesis.CURVATURE_RATE_MAX
                   ) -> CurvatureProfile:
    """The scenario's curvature profile c(t) (knots in s, 1/m)."""
    return profile_from_segments(THESIS_SEGMENTS, speed, rate_max)
