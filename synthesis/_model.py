"""The kinematic model (5.1) split as in (3.1): x1' = A(c) x1 + a(c) + f(x1) + B r.

State x1 = [theta, s1, y1], input r, parameter rho = c (the path curvature), s_dot = u.
The constant -u of a(c) is moved into f, so that f(0) = 0 and the linearisation of f at
theta = 0 has zero offset (the a~_L = 0 of (6.4)).
"""

from __future__ import annotations

import numpy as np

from pwapv_contract import STATE_NAMES as STATE_NAMES  # the kinematic states, named once


N_STATES = 3
N_INPUTS = 1
INPUT_NAMES = ("r",)
THETA = 0  # index of the partitioned state


def A_affine(u: float) -> tuple[np.ndarray, np.ndarray]:
    """A(c) = A0 + c A1 of (5.1), returned as (A at c = 0, dA/dc), each (3, 3)."""
    A1 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, u], [0.0, -u, 0.0]])
    return np.zeros((3, 3)), A1


def a_affine(u: float) -> tuple[np.ndarray, np.ndarray]:
    """a(c) of (5.1) with -u moved into f: (a at c = 0, da/dc), each (3,)."""
    return np.zeros(3), np.array([-u, 0.0, 0.0])


def B_affine() -> tuple[np.ndarray, np.ndarray]:
    """B(c) = [1, 0, 0]^T, independent of c: (B, 0), each (3, 1)."""
    return np.array([[1.0], [0.0], [0.0]]), np.zeros((3, 1))


def f(theta: np.ndarray, u: float) -> np.ndarray:
    """The nonlinearity f(theta) = [0, u (cos theta - 1), u sin theta], shape (..., 3)."""
    theta = np.asarray(theta, dtype=float)
    return np.stack([np.zeros_like(theta), u * (np.cos(theta) - 1.0), u * np.sin(theta)], -1)


def f_linearisation(u: float) -> tuple[np.ndarray, np.ndarray]:
    """(A~_L, a~_L) of (6.4): the Jacobian of f at x1 = 0 and the zero offset."""
    AL = np.zeros((3, 3))
    AL[2, THETA] = u
    return AL, np.zeros(3)
