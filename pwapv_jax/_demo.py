"""A hand-written, uncertified `pwapv-controller/2` artifact on the thesis's robot.

It exists so that the JAX side can be exercised without the synthesis side (tests, the
benchmark, examples). Its gains are chosen by hand, not by an LMI solver, and its
certificate says so. The central region's law is r = −k_θ·θ − k_y·y1 + u·c, which puts the
closed loop at rest at x1 = 0 (a_i* + B·k_i* = 0 with k_i*(c) = u·c).
"""

import numpy as np

from pwapv_contract import Artifact, FORMAT, thesis


# (6.10): the slab ellipsoids of the thesis partition, |L_i·x + l_i| ≤ 1.
_L = [1.2732, 2.5465, 1.2732, 2.5465, 1.2732]
_l = [3.0, 3.0, 0.0, -3.0, -3.0]


def demo_artifact(k_theta: float = 1.0, k_y: float = 5.0, outer_scale: float = 0.8,
                  q_scale: float = 20.0) -> Artifact:
    """Build and validate the hand-written demo artifact.

    **Arguments:**

    - `k_theta` [1/s], `k_y` [1/(m·s)]: central-region gains of r = −k_θ·θ − k_y·y1 + u·c.
    - `outer_scale`: factor on k_θ in the four outer regions (so the law switches).
    - `q_scale`: overall scale of Q (P1 = Q⁻¹ shrinks as it grows, which weakens the
      backstepping cross terms).

    **Returns:** the frozen, validated `pwapv-controller/2` `Artifact` (read-only numpy
    arrays).
    """
    u = thesis.SPEED
    M, n, m = 5, 3, 1
    A0 = np.zeros((M, n, n))
    a0 = np.zeros((M, n))
    A0[:, :, 0] = thesis.TABLE_SLOPE
    a0[:] = thesis.TABLE_OFFSET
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
        "format": FORMAT,
        "n": n, "m": m, "M": M,
        "state_names": ["theta", "s1", "y1"], "input_names": ["r"],
        "regions": {"edges": list(thesis.EDGES), "state_index": 0, "istar": 2,
                    "L": [[x, 0.0, 0.0] for x in _L], "l": _l},
        "rho": {"min": thesis.CURVATURE_MIN, "max": thesis.CURVATURE_MAX,
                "rate_max": thesis.CURVATURE_RATE_MAX,
                "grid": np.linspace(thesis.CURVATURE_MIN, thesis.CURVATURE_MAX, 20).tolist()},
        "system": {"A": {"c0": A0, "c1": A1}, "a": {"c0": a0, "c1": a1},
                   "B": {"c0": B, "c1": np.zeros_like(B)}},
        "approximation": {"method": "thesis-table"},
        "uncertainty": {"W_A": np.array([np.diag(w) for w in thesis.TABLE_W_A_DIAG]),
                        "W_a": np.array([np.diag(w) for w in thesis.TABLE_W_a_DIAG])},
        "parameters": {"alpha": thesis.ALPHA, "mu": [thesis.MU] * M, "eps": list(thesis.EPS),
                       "k_lim": thesis.K_LIM, "lambda_max": thesis.LAMBDA_MAX,
                       "Y_lim": list(thesis.Y_LIM), "formulation": "hand-written"},
        "decision": {"Q": {"c0": Q0, "c1": Q1}, "Y": {"c0": Y0, "c1": Y1},
                     "k": {"c0": k0, "c1": k1}},
        "certificate": {"certified": False, "margin": float("nan"),
                        "note": "hand-written demo gains; no LMI was solved"},
        "vehicle": dict(thesis.VEHICLE),
        "motor": dict(thesis.MOTOR),
        "path": {"speed": u, "curvature_min": thesis.CURVATURE_MIN,
                 "curvature_max": thesis.CURVATURE_MAX,
                 "curvature_rate_max": thesis.CURVATURE_RATE_MAX},
    }
    return Artifact(obj)
