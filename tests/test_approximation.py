"""Problem 3.1: the PWA fit against an independent KKT solve, continuity, symmetry."""

import math

import numpy as np
import pytest

import synthesis


PI = math.pi
PARTITIONS = {
    "thesis-5": (-PI, -PI / 2, -PI / 4, PI / 4, PI / 2, PI),
    "uniform-7": tuple(np.linspace(-PI, PI, 8)),
    "asymmetric-4": (-PI, -1.0, 0.3, 2.0, PI),
    "two-slabs": (-PI, 1.0, PI),
}


def kkt_fit(edges, istar, thetas, u):
    """Equality-constrained least squares solved through its KKT system, written from scratch.

    Unknowns per output component: (g_i, h_i) for each slab, f_j ~ g_i theta + h_i.
    """
    edges = np.asarray(edges)
    M = len(edges) - 1
    reg = np.minimum(np.searchsorted(edges, thetas, side="right") - 1, M - 1)
    F = np.zeros((len(thetas), 2 * M))
    for k, (t, i) in enumerate(zip(thetas, reg)):
        F[k, 2 * i] = t
        F[k, 2 * i + 1] = 1.0
    C = []
    for j in range(1, M):
        row = np.zeros(2 * M)
        row[[2 * j - 2, 2 * j - 1, 2 * j, 2 * j + 1]] = [edges[j], 1, -edges[j], -1]
        C.append(row)
    row = np.zeros(2 * M)
    row[2 * M - 2] += PI
    row[2 * M - 1] += 1
    row[0] += PI  # -(g_0 * (-pi))
    row[1] -= 1
    C.append(row)
    C.append(np.eye(2 * M)[2 * istar])
    C.append(np.eye(2 * M)[2 * istar + 1])
    C = np.array(C)
    target = np.stack([np.zeros_like(thetas), u * (np.cos(thetas) - 1), u * np.sin(thetas)], 1)
    lin_slope = [0.0, 0.0, u]  # d f / d theta at 0
    slopes, offsets = np.zeros((M, 3)), np.zeros((M, 3))
    for comp in range(3):
        rhs = np.zeros(len(C))
        rhs[-2] = lin_slope[comp]
        K = np.block([[2 * F.T @ F, C.T], [C, np.zeros((len(C), len(C)))]])
        sol = np.linalg.lstsq(K, np.concatenate([2 * F.T @ target[:, comp], rhs]), rcond=None)[0]
        slopes[:, comp], offsets[:, comp] = sol[: 2 * M : 2], sol[1 : 2 * M : 2]
    return slopes, offsets


@pytest.mark.parametrize("name", sorted(PARTITIONS))
def test_fit_matches_kkt(name):
    edges = np.array(PARTITIONS[name])
    istar = int(np.searchsorted(edges, 0.0) - 1)
    thetas = synthesis.sample_thetas(200)
    slope, offset = synthesis.fit_pwa(edges, istar, thetas, 0.1)
    ref_slope, ref_offset = kkt_fit(edges, istar, thetas, 0.1)
    np.testing.assert_allclose(slope, ref_slope, atol=1e-10)
    np.testing.assert_allclose(offset, ref_offset, atol=1e-10)


@pytest.mark.parametrize("name", sorted(PARTITIONS))
def test_continuity_wrap_and_central_equality(name):
    cfg = synthesis.preset("thesis").replace(edges=PARTITIONS[name])
    m = synthesis.build_pwa_model(cfg)
    for j in range(1, m.M):
        e = m.edges[j]
        left = m.slope[j - 1] * e + m.offset[j - 1]
        right = m.slope[j] * e + m.offset[j]
        np.testing.assert_allclose(left, right, atol=1e-12)
    np.testing.assert_allclose(m.slope[-1] * PI + m.offset[-1], m.slope[0] * -PI + m.offset[0],
                               atol=1e-12)
    np.testing.assert_allclose(m.slope[m.istar], [0.0, 0.0, 0.1], atol=1e-14)
    np.testing.assert_allclose(m.offset[m.istar], 0.0, atol=1e-14)
    # A_i(c) = A(c) + A~_i and a_i(c) = a(c) + a~_i with a(c) = [-u c, 0, 0].
    np.testing.assert_allclose(m.a1[:, 0], -0.1)
    np.testing.assert_allclose(m.A1[:, 1, 2], 0.1)
    np.testing.assert_allclose(m.A1[:, 2, 1], -0.1)


@pytest.mark.parametrize("name", ["thesis-5", "uniform-7"])
def test_mirror_symmetry(name):
    # cos is even and sin odd, so a symmetric partition gives mirrored slabs: the s1 part
    # has slope -> -slope, offset -> offset; the y1 part slope -> slope, offset -> -offset.
    cfg = synthesis.preset("thesis").replace(edges=PARTITIONS[name])
    m = synthesis.build_pwa_model(cfg)
    r = slice(None, None, -1)
    np.testing.assert_allclose(m.slope[:, 1], -m.slope[r, 1], atol=1e-10)
    np.testing.assert_allclose(m.offset[:, 1], m.offset[r, 1], atol=1e-10)
    np.testing.assert_allclose(m.slope[:, 2], m.slope[r, 2], atol=1e-10)
    np.testing.assert_allclose(m.offset[:, 2], -m.offset[r, 2], atol=1e-10)


def test_slab_ellipsoids_match_thesis_6_10():
    L, l = synthesis.slab_ellipsoids(np.array(PARTITIONS["thesis-5"]))
    np.testing.assert_allclose(L[:, 0], [1.2732, 2.5465, 1.2732, 2.5465, 1.2732], atol=1e-4)
    np.testing.assert_allclose(l, [3.0, 3.0, 0.0, -3.0, -3.0], atol=1e-12)


def test_thesis_table_is_the_printed_one():
    m = synthesis.build_pwa_model(synthesis.preset("thesis").replace(method="thesis-table"))
    assert m.method == "thesis-table"
    np.testing.assert_allclose(m.A0[0, 1, 0], 0.0836)
    np.testing.assert_allclose(m.a0[4, 2], 0.2499)


def test_fit_is_not_the_printed_table():
    # Findings: plain least squares does not give (6.6) back to 4 decimals.
    fit = synthesis.build_pwa_model(synthesis.preset("thesis"))
    tab = synthesis.build_pwa_model(synthesis.preset("thesis").replace(method="thesis-table"))
    assert np.max(np.abs(fit.slope - tab.slope)) > 1e-3
