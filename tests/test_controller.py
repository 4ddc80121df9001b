"""The PWAPV controller Module against direct numpy evaluations of (5.5)/(5.11)."""

import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pwapv
import pwapv_jax as pj


DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def artifact():
    return pwapv.load_artifact(DATA / "jax_demo_controller.json")


@pytest.fixture(scope="module")
def ctl(artifact):
    return pj.PWAPVController.from_artifact(artifact)


def _np_gains(art, c, i):
    d = art["decision"]
    Q = d["Q"]["c0"] + c * d["Q"]["c1"]
    Y = d["Y"]["c0"][i] + c * d["Y"]["c1"][i]
    k = d["k"]["c0"][i] + c * d["k"]["c1"][i]
    return Y @ np.linalg.inv(Q), k


def _np_region(art, theta):
    wrapped = math.atan2(math.sin(theta), math.cos(theta))
    if wrapped <= -math.pi + 1e-12:  # atan2 may return −π; the law's interval is (−π, π]
        wrapped = math.pi
    edges = art["regions"]["edges"]
    return int(np.sum(edges[1:-1] < wrapped)), wrapped


def test_gains_match_numpy(artifact, ctl):
    for c in (-1.0, -0.3, 0.0, 0.55, 1.0):
        for i in range(artifact["M"]):
            K_np, k_np = _np_gains(artifact, c, i)
            K, k = ctl.gains(c, i)
            np.testing.assert_allclose(np.asarray(K), K_np, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(np.asarray(k), k_np, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("theta", [0.0, 0.5, -0.5, 1.0, -1.2, 2.0, -3.0, math.pi, -math.pi,
                                   3.5, -3.5, 7.0, -7.0, 2 * math.pi + 0.1, 13.0])
def test_region_and_law_use_wrapped_angle(artifact, ctl, theta):
    i_np, wrapped = _np_region(artifact, theta)
    x1 = jnp.array([theta, 0.3, -0.2])
    assert int(ctl.region(x1)) == i_np
    c = 0.4
    K_np, k_np = _np_gains(artifact, c, i_np)
    r_np = K_np @ np.array([wrapped, 0.3, -0.2]) + k_np
    np.testing.assert_allclose(np.asarray(ctl(x1, c)), r_np, rtol=1e-12, atol=1e-12)


def test_wrap_angle_range():
    th = jnp.linspace(-20, 20, 2001)
    w = np.asarray(pj.wrap_angle(th))
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(np.asarray(th)), atol=1e-12)
    assert float(pj.wrap_angle(jnp.asarray(-math.pi))) == pytest.approx(math.pi)


def test_central_region_rests_at_origin(artifact, ctl):
    # a_i* + B k_i* = 0: at x1 = 0 the closed loop is at rest, so r_des(0, c) = u·c.
    u = artifact["path"]["speed"]
    for c in (-1.0, 0.0, 0.7):
        r = float(ctl(jnp.zeros(3), c)[0])
        assert r == pytest.approx(u * c, abs=1e-12)
        loop = pj.ClosedLoop.build(ctl, pj.Plant.from_artifact(artifact))
        prof = pj.CurvatureProfile(jnp.array([0.0, 1.0]), jnp.array([c, c]))
        np.testing.assert_allclose(np.asarray(loop.vector_field(0.5, jnp.zeros(3), prof)),
                                   0.0, atol=1e-14)


def test_dP1_dc_matches_finite_difference(ctl):
    c, h = 0.3, 1e-6
    fd = (np.asarray(ctl.P1(c + h)) - np.asarray(ctl.P1(c - h))) / (2 * h)
    np.testing.assert_allclose(np.asarray(ctl.dP1_dc(c)), fd, rtol=1e-6, atol=1e-9)


def test_lyapunov_is_quadratic_form(artifact, ctl):
    x = np.array([0.2, -0.1, 0.3])
    c = -0.6
    Q = artifact["decision"]["Q"]["c0"] + c * artifact["decision"]["Q"]["c1"]
    assert float(ctl.lyapunov(jnp.asarray(x), c)) == pytest.approx(x @ np.linalg.solve(Q, x),
                                                                   rel=1e-12)


@pytest.mark.slow
def test_jit_vmap_grad(ctl):
    xs = jnp.stack([jnp.array([t, 0.1, -0.2]) for t in np.linspace(-3, 3, 7)])
    cs = jnp.linspace(-1, 1, 7)
    plain = np.stack([np.asarray(ctl(x, c)) for x, c in zip(xs, cs, strict=True)])
    batched = jax.vmap(ctl)(xs, cs)
    jitted = jax.jit(jax.vmap(ctl))(xs, cs)
    np.testing.assert_allclose(np.asarray(batched), plain, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(np.asarray(jitted), plain, rtol=1e-13, atol=1e-13)
    # grad w.r.t. the gains (a PyTree of arrays) and w.r.t. the state
    g = eqx.filter_grad(lambda m: m(jnp.array([0.1, 0.2, 0.3]), 0.5)[0])(ctl)
    assert np.isfinite(np.asarray(g.Y0)).all() and np.abs(np.asarray(g.Y0)).sum() > 0
    gx = jax.grad(lambda x: ctl(x, 0.5)[0])(jnp.array([0.1, 0.2, 0.3]))
    K, _ = ctl.gains(0.5, 2)
    np.testing.assert_allclose(np.asarray(gx), np.asarray(K[0]), rtol=1e-12)


def test_bad_shapes_raise(ctl):
    with pytest.raises(ValueError, match=r"Q1: expected shape \(3, 3\), found \(2, 2\)"):
        eqx.tree_at(lambda m: m.Q1, ctl, jnp.zeros((2, 2))).__check_init__()
    with pytest.raises(ValueError, match=r"edges: expected shape \(6,\), found \(5,\)"):
        pj.PWAPVController(ctl.Q0, ctl.Q1, ctl.Y0, ctl.Y1, ctl.k0, ctl.k1, ctl.edges[:5],
                           ctl.alpha, istar=2)
    with pytest.raises(ValueError, match=r"istar: expected an integer in \[0, 4\], found 7"):
        pj.PWAPVController(ctl.Q0, ctl.Q1, ctl.Y0, ctl.Y1, ctl.k0, ctl.k1, ctl.edges,
                           ctl.alpha, istar=7)


def test_non_finite_artifact_rejected(artifact):
    bad = dict(artifact)
    bad["decision"] = {k: dict(v) for k, v in artifact["decision"].items()}
    Y = artifact["decision"]["Y"]["c0"].copy()
    Y[0, 0, 0] = np.inf
    bad["decision"]["Y"]["c0"] = Y
    with pytest.raises(ValueError, match="non-finite"):
        pj.PWAPVController.from_artifact(bad)


@pytest.mark.parametrize("shapes", [((3,), (3,)), ((3, 3), (3,)), ((3,), (3, 3)),
                                    ((1, 3), (3, 3)), ((3, 3), (3, 3)), ((2, 4), (4, 5))])
def test_unrolled_products_match_numpy(shapes):
    from pwapv_jax._controller import _mm

    rng = np.random.default_rng(len(shapes[0]) + 7 * shapes[1][-1])
    a, b = rng.normal(size=shapes[0]), rng.normal(size=shapes[1])
    want = a @ b
    got = _mm(jnp.asarray(a), jnp.asarray(b))
    assert got.shape == want.shape
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-14, atol=1e-14)
    batched = jax.jit(jax.vmap(_mm, (0, None)))(jnp.stack([a, 2 * a]), jnp.asarray(b))
    np.testing.assert_allclose(np.asarray(batched[1]), 2 * want, rtol=1e-14, atol=1e-14)
    with pytest.raises(ValueError, match="_mm: expected matching inner dimensions"):
        _mm(jnp.ones((2, 3)), jnp.ones(4))


def test_region_selection_by_where_matches_indexing(ctl):
    from pwapv_jax._controller import _select

    for i in range(ctl.M):
        for table in (ctl.Y0, ctl.k1):
            np.testing.assert_array_equal(np.asarray(_select(table, jnp.asarray(i))),
                                          np.asarray(table)[i])
    idx = jnp.asarray([4, 0, 2, 2, 1])
    got = jax.jit(jax.vmap(_select, (None, 0)))(ctl.Y1, idx)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ctl.Y1)[np.asarray(idx)])


def test_to_decision_is_the_exact_inverse_of_from_artifact(artifact, ctl):
    dec = ctl.to_decision()
    assert set(dec) == {"Q", "Y", "k"}
    for name in dec:
        for c in ("c0", "c1"):
            assert dec[name][c].dtype == np.float64
            np.testing.assert_array_equal(dec[name][c], artifact["decision"][name][c])
    # other gains, put into a new artifact and read back: the same gains, bit for bit
    other = eqx.tree_at(lambda m: (m.Y0, m.k1), ctl, (ctl.Y0 * 1.5 + 1e-3, ctl.k1 - 0.25))
    new = artifact.replace(decision={**artifact["decision"], **other.to_decision()})
    back = pj.PWAPVController.from_artifact(new)
    for field in ("Q0", "Q1", "Y0", "Y1", "k0", "k1", "edges", "alpha"):
        np.testing.assert_array_equal(getattr(back, field), getattr(other, field), err_msg=field)
    assert (back.istar, back.state_index, back.wrap) == (other.istar, other.state_index,
                                                         other.wrap)
    # the loaded artifact itself is unchanged
    np.testing.assert_array_equal(artifact["decision"]["Y"]["c0"], np.asarray(ctl.Y0))


def test_region_and_wrap_compile_without_scatter_or_reduction(artifact, ctl):
    # Under vmap a scatter (.at[].set) lowers to dynamic-update-slice kernels and jnp.sum to
    # a reduction; both end XLA's fused kernels of the RK4 step (benchmarks/bench_step.py).
    x1s = jnp.asarray(np.random.default_rng(0).uniform(-7.0, 7.0, (64, 3)))
    for fn in (ctl.wrap_state, ctl.region):
        hlo = jax.jit(jax.vmap(fn)).lower(x1s).compile().as_text()
        assert "dynamic-update-slice" not in hlo and " reduce(" not in hlo, fn.__name__
    # and the same values as the numpy reference, for a batch of angles
    regions = np.asarray(jax.jit(jax.vmap(ctl.region))(x1s))
    want = [_np_region(artifact, float(t))[0] for t in np.asarray(x1s)[:, 0]]
    np.testing.assert_array_equal(regions, want)
    assert regions.dtype == np.asarray(jnp.sum(jnp.zeros(2, bool))).dtype
    wrapped = np.asarray(jax.jit(jax.vmap(ctl.wrap_state))(x1s))
    np.testing.assert_allclose(wrapped[:, 0], [_np_region(artifact, float(t))[1]
                                               for t in np.asarray(x1s)[:, 0]], atol=1e-12)
    np.testing.assert_array_equal(wrapped[:, 1:], np.asarray(x1s)[:, 1:])
