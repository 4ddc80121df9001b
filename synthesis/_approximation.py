"""Problem 3.1: the continuous PWA approximation of f(theta) over slabs of theta.

Because f depends on theta only, each region's approximation is f ~ g_i theta + h_i, i.e.
A~_i has the single non-zero column g_i (the theta column) and a~_i = h_i.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg

from pwapv_contract import thesis

from . import _model
from ._config import Config


@dataclasses.dataclass(frozen=True)
class PWAModel:
    """The nominal PWAPV slab system (3.13)-(3.14) and its partition.

    **Fields** (M regions, n = 3 states, m = 1 input):

    - `edges`: (M+1,) slab edges of theta [rad], covering [-pi, pi].
    - `istar`: index of the region holding theta = 0.
    - `slope`, `offset`: (M, n): the theta column of A~_i and a~_i.
    - `A0`, `A1`: (M, n, n): A_i(c) = A0 + c A1. `a0`, `a1`: (M, n). `B0`, `B1`: (M, n, m).
    - `L`, `l`: (M, n) and (M,): the exact ellipsoidal cover (3.6)-(3.7) of each slab.
    - `method`: "fit" or "thesis-table"; `samples`: the sample thetas used (N_s,).
    """

    edges: np.ndarray
    istar: int
    slope: np.ndarray
    offset: np.ndarray
    A0: np.ndarray
    A1: np.ndarray
    a0: np.ndarray
    a1: np.ndarray
    B0: np.ndarray
    B1: np.ndarray
    L: np.ndarray
    l: np.ndarray
    method: str
    samples: np.ndarray
    speed: float

    @property
    def M(self) -> int:
        return len(self.edges) - 1

    def region_of(self, theta: np.ndarray) -> np.ndarray:
        """Region index of each theta in [-pi, pi]; a shared edge goes to the right slab."""
        idx = np.searchsorted(self.edges, np.asarray(theta), side="right") - 1
        return np.clip(idx, 0, self.M - 1)

    def error(self, theta: np.ndarray, region: np.ndarray | int | None = None) -> np.ndarray:
        """e(theta) = f(theta) - A~_i x - a~_i of (3.16), shape (..., n).

        `region` picks the affine piece; by default the region holding each theta.
        """
        theta = np.asarray(theta, dtype=float)
        i = self.region_of(theta) if region is None else region
        return _model.f(theta, self.speed) - self.slope[i] * theta[..., None] - self.offset[i]


def sample_thetas(samples: int) -> np.ndarray:
    """The N_s sampling points of problems 3.1 and 3.2: uniform on [-pi, pi], ends included."""
    return np.linspace(-np.pi, np.pi, samples)


def slab_ellipsoids(edges: np.ndarray, n: int = _model.N_STATES) -> tuple[np.ndarray, np.ndarray]:
    """L_i and l_i of (3.7) for slabs h1 < theta < h2.

    L = 2 e_theta^T / (h2 - h1) and l = -(h2 + h1) / (h2 - h1); returns (M, n) and (M,).
    """
    h1, h2 = edges[:-1], edges[1:]
    L = np.zeros((len(h1), n))
    L[:, _model.THETA] = 2.0 / (h2 - h1)
    return L, -(h2 + h1) / (h2 - h1)


def fit_constraints(edges: np.ndarray, istar: int, u: float) -> tuple[np.ndarray, np.ndarray]:
    """Equality constraints C z = d of problem 3.1 for one output component's unknowns.

    The unknowns are z = [g_0, h_0, g_1, h_1, ...] (slope and offset per region) of one
    component of f. Rows: continuity at each interior edge, continuity at the wrap
    theta = -pi ~ +pi, then the central-region equality to the linearisation (3.18).
    Returns C of shape (M + 2, 2M) and the right-hand side per component, d of shape (n, M + 2).
    """
    M = len(edges) - 1
    rows = []
    for j in range(1, M):  # g_{j-1} e + h_{j-1} = g_j e + h_j
        r = np.zeros(2 * M)
        r[2 * (j - 1)], r[2 * (j - 1) + 1] = edges[j], 1.0
        r[2 * j], r[2 * j + 1] = -edges[j], -1.0
        rows.append(r)
    r = np.zeros(2 * M)  # the wrap: g_{M-1} pi + h_{M-1} = g_0 (-pi) + h_0
    r[2 * (M - 1)], r[2 * (M - 1) + 1] = edges[-1], 1.0
    r[0], r[1] = r[0] - edges[0], r[1] - 1.0
    rows.append(r)
    for k in (0, 1):
        r = np.zeros(2 * M)
        r[2 * istar + k] = 1.0
        rows.append(r)
    AL, aL = _model.f_linearisation(u)
    d = np.zeros((_model.N_STATES, M + 2))
    d[:, M] = AL[:, _model.THETA]
    d[:, M + 1] = aL
    return np.array(rows), d


def fit_pwa(edges: np.ndarray, istar: int, thetas: np.ndarray,
            u: float) -> tuple[np.ndarray, np.ndarray]:
    """Solve problem 3.1 exactly by the null-space method.

    **Arguments:**

    - `edges`: (M+1,) slab edges [rad]. `istar`: index of the central slab.
    - `thetas`: (N_s,) sample points [rad]. `u`: forward speed [m/s].

    **Returns:** `(slope, offset)`, each (M, n): the theta column of A~_i and a~_i.
    """
    M = len(edges) - 1
    region = np.clip(np.searchsorted(edges, thetas, side="right") - 1, 0, M - 1)
    F = np.zeros((len(thetas), 2 * M))
    F[np.arange(len(thetas)), 2 * region] = thetas
    F[np.arange(len(thetas)), 2 * region + 1] = 1.0
    C, d = fit_constraints(edges, istar, u)
    N = scipy.linalg.null_space(C)
    target = _model.f(thetas, u)
    slope = np.zeros((M, _model.N_STATES))
    offset = np.zeros((M, _model.N_STATES))
    for comp in range(_model.N_STATES):
        z0 = np.linalg.lstsq(C, d[comp], rcond=None)[0]
        if N.shape[1]:
            w = np.linalg.lstsq(F @ N, target[:, comp] - F @ z0, rcond=None)[0]
            z = z0 + N @ w
        else:
            z = z0
        slope[:, comp], offset[:, comp] = z[0::2], z[1::2]
    return slope, offset


def build_pwa_model(cfg: Config) -> PWAModel:
    """The nominal PWAPV system of a configuration: problem 3.1 or the printed table (6.6)."""
    edges = np.asarray(cfg.partition.edges, dtype=float)
    istar = cfg.partition.istar
    u = cfg.path.speed
    thetas = sample_thetas(cfg.approximation.samples)
    if cfg.approximation.method == "thesis-table":
        slope, offset = thesis.TABLE_SLOPE.copy(), thesis.TABLE_OFFSET.copy()
    else:
        slope, offset = fit_pwa(edges, istar, thetas, u)
    M = len(edges) - 1
    A0, A1 = _model.A_affine(u)
    a0, a1 = _model.a_affine(u)
    B0, B1 = _model.B_affine()
    At = np.zeros((M, 3, 3))
    At[:, :, _model.THETA] = slope
    L, l = slab_ellipsoids(edges)
    return PWAModel(
        edges=edges, istar=istar, slope=slope, offset=offset,
        A0=A0[None] + At, A1=np.broadcast_to(A1, (M, 3, 3)).copy(),
        a0=a0[None] + offset, a1=np.broadcast_to(a1, (M, 3)).copy(),
        B0=np.broadcast_to(B0, (M, 3, 1)).copy(), B1=np.broadcast_to(B1, (M, 3, 1)).copy(),
        L=L, l=l, method=cfg.approximation.method, samples=thetas, speed=u,
    )
