"""A hand-written, uncertified `pwapv-controller/1` artifact on the thesis's robot.

It exists so that the JAX side can be exercised without the synthesis side (tests, the
benchmark, examples). Its gains are chosen by hand, not by an LMI solver, and its
certificate says so. The central region's law is r = −k_θ·θ − k_y·y1 + u·c, which puts the
closed loop at rest at x1 = 0 (a_i* + B·k_i* = 0 with k_i*(c) = u·c).
"""

import math

import numpy as np


# Chapter 6: (6.3) facets, (6.6) PWA table, (6.8)/(6.9) bounds, (6.10) ellipsoids.
_EDGES = [-math.pi, -math.pi / 2, -math.pi / 4, math.pi / 4, math.pi / 2, math.pi]
_A_THETA = [(0.0836, -0.0795), (0.1273, 0.0591), (0.0, 0.1000), (-0.1273, 0.0591),
            (-0.0836, -0.0795)]
_A_OFFSET = [(0.0314, -0.2499), (0.1000, -0.0321), (0.0, 0.0), (0.1000, 0.0321),
             (0.0314, 0.2499)]
_WA = [(2.390e-4, 2.273e-4), (3.036e-4, 1.657e-4), (2.702e-4, 2.262e-4), (3.036e-4, 1.657e-4),
       (2.390e-4, 2.273e-4)]
_Wa = [(2.273e-4, 2.281e-4, 2.295e-4), (1.657e-4, 3.099e-4, 1.855e-4),
       (2.262e-4, 2.965e-4, 2.305e-4), (1.657e-4, 3.099e-4, 1.855e-4),
       (2.273e-4, 2.281e-4, 2.295e-4)]
_L = [1.2732, 2.5465, 1.2732, 2.5465, 1.2732]
_l = [3.0, 3.0, 0.0, -3.0, -3.0]


def demo_artifact(k_theta: float = 1.0, k_y: float = 5.0, outer_scale: float = 0.8,
                  q_scale: float = 20.0) -> dict:
    """Build and validate the hand-written demo artifact.

    **Arguments:**

    - `k_theta` [1/s], `k_y` [1/(m·s)]: central-region gains of r = −k_θ·θ − k_y·y1 + u·c.
    - `outer_scale`: factor on k_θ in the four outer regions (so the law switches).
    - `q_scale`: overall scale of Q (P1 = Q⁻¹ shrinks as it grows, which weakens the
      backstepping cross terms).

    **Returns:** a validated `pwapv-controller/1` dict (numpy arrays).
    """
    from pwapv_contract import validate_artifact

    u = 0.10
    M, n, m = 5, 3, 1
    A0 = np.zeros((M, n, n))
    a0 = np.zeros((M, n))
    for i in range(M):
        A0[i, 1, 0], A0[i, 2, 0] = _A_THETA[i]
        a0[i, 1], a0[i, 2] = _A_OFFSET[i]
    A1 = np.zeros((M, n, n))
    A1[:, 1, 2], A1[:, 2, 1] = u, -u
    a1 = np.zeros((M, n))
    a1[:, 0] = -u
    B = np.zeros((M, n, m))
    B[:, 0, 0] = 1.0

    # Q(c) = Q0 + c·Q1, positive definite on c ∈ [−1, 1] (eigenvalues of Q0 ≥ 1, |Q1| ≤ 0.3).
    Q0 = q_scale * np.array([[1.0, 0.0, -0.2], [0.0, 2.0, 0.1], [-0.2, 0.1, 1.5]])
    Q1 = q_scale * np.array([[0.1, 0.0, 0.05], [0.0, 0.2, 0.0], [0.05, 0.0, -0.1]])
    Y0 = np.zeros((M, m, n))
    Y1 = np.zeros((M, m, n))
    k0 = np.zeros((M, m))
    k1 = np.full((M, m), u)  # k_i(c) = u·c in every region
    for i in range(M):
        kt = k_theta if i == 2 else outer_scale * k_theta
        K = np.array([[-kt, 0.0, -k_y]])
        # Y(c) = K·Q(c) gives K(c) = K exactly; a small extra c-term makes K depend on c.
        Y0[i] = K @ Q0
        Y1[i] = K @ Q1 + q_scale * np.array([[0.02, 0.0, 0.05]])

    obj = {
        "format": "pwapv-controller/1",
        "n": n, "m": m, "M": M,
        "state_names": ["theta", "s1", "y1"], "input_names": ["r"],
        "regions": {"edges": _EDGES, "state_index": 0, "istar": 2,
                    "L": [[x, 0.0, 0.0] for x in _L], "l": _l},
        "rho": {"min": -1.0, "max": 1.0, "rate_max": 2.0,
                "grid": np.linspace(-1, 1, 20).tolist()},
        "system": {"A": {"c0": A0, "c1": A1}, "a": {"c0": a0, "c1": a1},
                   "B": {"c0": B, "c1": np.zeros_like(B)}},
        "approximation": {"method": "thesis-table"},
        "uncertainty": {"W_A": np.array([np.diag([w[0], w[1], w[1]]) for w in _WA]),
                        "W_a": np.array([np.diag(w) for w in _Wa])},
        "parameters": {"alpha": 0.01, "mu": [-100.0] * M,
                       "eps": [7.2e6, 50.0, 100.0, 500.0, 50.0, 0.5], "k_lim": 1.0,
                       "lambda_max": 1e-6, "Y_lim": [20.0, 20.0, 20.0],
                       "formulation": "hand-written"},
        "decision": {"Q": {"c0": Q0, "c1": Q1}, "Y": {"c0": Y0, "c1": Y1},
                     "k": {"c0": k0, "c1": k1}},
        "certificate": {"certified": False, "margin": float("nan"),
                        "note": "hand-written demo gains; no LMI was solved"},
        "vehicle": {"mass": 6.0, "inertia": 8.0, "half_track": 0.10, "wheel_radius": 0.05},
        "motor": {"K_b": 1e-4, "K_m": 1.0, "R_a": 10.0, "L_a": 1e-3},
        "path": {"speed": u, "curvature_min": -1.0, "curvature_max": 1.0,
                 "curvature_rate_max": 2.0},
    }
    return validate_artifact(obj)
