"""Curvature profiles: evaluation, validation, builders and path reconstruction."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pwapv_jax as pj


def test_profile_interpolates_and_rates():
    p = pj.CurvatureProfile(jnp.array([0.0, 1.0, 3.0]), jnp.array([0.0, 1.0, 0.0]))
    assert float(p(0.5)) == pytest.approx(0.5)
    assert float(p(2.0)) == pytest.approx(0.5)
    assert float(p(10.0)) == pytest.approx(0.0)
    assert float(p(-1.0)) == pytest.approx(0.0)
    assert float(p.rate(0.5)) == pytest.approx(1.0)
    assert float(p.rate(2.5)) == pytest.approx(-0.5)
    assert float(p.rate(1.0)) == pytest.approx(-0.5)  # right-continuous at a knot
    assert float(p.rate(5.0)) == 0.0 and float(p.rate(-1.0)) == 0.0
    # the rate is the derivative of the interpolant away from knots
    for t in (0.3, 1.7, 2.9):
        assert float(jax.grad(p)(t)) == pytest.approx(float(p.rate(t)))


@pytest.mark.parametrize("obj, message", [
    ({"t": [0.0, 1.0, 1.0], "c": [0, 0, 0]}, r"strictly increasing, found t\[2\] = 1.0 after"),
    ({"t": [0.0, 2.0, 1.0], "c": [0, 0, 0]}, "strictly increasing"),
    ({"t": [0.0], "c": [0.1]}, "at least 2 points, found 1"),
    ({"t": [], "c": []}, "at least 2 points, found 0"),
    ({"t": [0.0, 1.0], "c": [0.0, float("nan")]}, r"'c' must be finite, found nan at index 1"),
    ({"t": [0.0, float("nan")], "c": [0.0, 0.0]}, r"'t' must be finite"),
    ({"t": [0.0, 1.0], "c": [0.0]}, "same length"),
    ({"t": [0.0, 1.0]}, "missing key 'c'"),
    ([1, 2], "expected a JSON object"),
    ({"t": ["a", 1.0], "c": [0, 0]}, "lists of numbers"),
])
def test_bad_profiles_give_clear_errors(tmp_path, obj, message):
    with pytest.raises(ValueError, match=message):
        pj.profile_from_dict(obj)
    f = tmp_path / "p.json"
    f.write_text(json.dumps(obj))  # NaN is written as the non-standard token NaN
    with pytest.raises(ValueError, match=message):
        pj.load_profile(f)


def test_load_profile_file_errors(tmp_path):
    with pytest.raises(ValueError, match="cannot read profile"):
        pj.load_profile(tmp_path / "missing.json")
    f = tmp_path / "bad.json"
    f.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        pj.load_profile(f)


def test_constructor_checks_concrete_values():
    with pytest.raises(ValueError, match="strictly increasing"):
        pj.CurvatureProfile(jnp.array([0.0, 0.0]), jnp.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="same shape"):
        pj.CurvatureProfile(jnp.array([0.0, 1.0]), jnp.array([0.0, 1.0, 2.0]))


def test_segments_respect_rate_and_heading():
    speed, rate = 0.1, 2.0
    segs = [("straight", 1.0), ("arc", 1.0, math.pi / 2), ("straight", 0.5),
            {"kind": "arc", "curvature": -0.5, "angle": math.pi}, ("straight", 1.0)]
    p = pj.profile_from_segments(segs, speed, rate)
    t, c = np.asarray(p.t), np.asarray(p.c)
    assert np.all(np.abs(np.diff(c) / np.diff(t)) <= rate + 1e-9)
    assert c[0] == 0.0 and c[-1] == 0.0
    total = 1.0 + math.pi / 2 + 0.5 + math.pi / 0.5 + 1.0
    assert t[-1] == pytest.approx(total / speed)
    # centred ramps keep ∫ c ds, so the heading change is π/2 − π = −π/2
    heading = speed * np.trapezoid(c, t)
    assert heading == pytest.approx(math.pi / 2 - math.pi, abs=1e-9)
    assert pj.check_limits(p, -1.0, 1.0, rate) == []
    assert pj.check_limits(p, -0.2, 1.0, rate)  # −0.5 is outside [−0.2, 1]


def test_segments_too_short_for_ramp():
    with pytest.raises(ValueError, match="shorter than its curvature ramps"):
        pj.profile_from_segments([("straight", 1.0), ("arc", 1.0, 0.01), ("straight", 1.0)],
                                 0.1, 2.0)


def test_random_profiles_within_limits_and_seeded():
    a = pj.random_profile(3, 100.0, -1.0, 1.0, 2.0, n_pieces=5)
    b = pj.random_profile(3, 100.0, -1.0, 1.0, 2.0, n_pieces=5)
    d = pj.random_profile(4, 100.0, -1.0, 1.0, 2.0, n_pieces=5)
    np.testing.assert_array_equal(np.asarray(a.t), np.asarray(b.t))
    assert not np.allclose(np.asarray(a.c), np.asarray(d.c))
    for seed in range(20):
        p = pj.random_profile(seed, 100.0, -0.8, 0.6, 1.5, n_pieces=6)
        assert p.t.shape == (12,)
        assert pj.check_limits(p, -0.8, 0.6, 1.5) == []
        assert float(p.t[-1]) == pytest.approx(100.0)


def test_path_geometry_circle_and_line():
    speed = 0.1
    circle = pj.CurvatureProfile(jnp.array([0.0, 1000.0]), jnp.array([0.5, 0.5]))
    s = np.array([0.0, math.pi, 2 * math.pi, 4 * math.pi])  # radius 2 m
    X, Y, th = pj.path_geometry(circle, speed, s)
    np.testing.assert_allclose(X, [0, 2, 0, 0], atol=1e-5)
    np.testing.assert_allclose(Y, [0, 2, 4, 0], atol=1e-5)
    np.testing.assert_allclose(th, 0.5 * s, atol=1e-9)
    line = pj.CurvatureProfile(jnp.array([0.0, 10.0]), jnp.array([0.0, 0.0]))
    X, Y, _ = pj.path_geometry(line, speed, np.array([-1.0, 0.0, 2.5]))
    np.testing.assert_allclose(X, [-1.0, 0.0, 2.5], atol=1e-12)
    np.testing.assert_allclose(Y, 0.0, atol=1e-12)
    # vehicle 0.3 m to the left of the line, heading error 0.1
    Xv, Yv, thv = pj.vehicle_pose(line, speed, np.array([1.0]), np.array([0.1]),
                                  np.array([0.2]), np.array([0.3]))
    np.testing.assert_allclose([Xv[0], Yv[0], thv[0]], [1.2, 0.3, 0.1], atol=1e-12)


def test_profile_matches_numpy_interp_and_slopes():
    # The profile is evaluated by counting knots (cheap under vmap); numpy's interp and the
    # piece slopes are the independent reference, including knots and the outside.
    import numpy as np

    from pwapv_jax import CurvatureProfile

    t = np.array([0.0, 1.0, 2.5, 4.0, 7.0])
    c = np.array([0.0, 0.5, 0.5, -1.0, -1.0])
    prof = CurvatureProfile(jnp.asarray(t), jnp.asarray(c))
    ts = np.concatenate([np.linspace(-1.0, 8.0, 181), t])
    got = np.array([float(prof(s)) for s in ts])
    np.testing.assert_allclose(got, np.interp(ts, t, c), atol=1e-15)
    slopes = np.diff(c) / np.diff(t)
    for s in ts:
        j = np.searchsorted(t, s, side="right") - 1
        ref = slopes[j] if 0 <= j < len(slopes) else 0.0
        assert float(prof.rate(s)) == pytest.approx(ref, abs=1e-15)


def test_save_profile_round_trips_through_load_profile(tmp_path):
    # the file is what `pwapv simulate --profile` reads: check it as plain JSON too
    profile = pj.random_profile(3, 50.0, -1.0, 1.0, 2.0)
    path = pj.save_profile(profile, tmp_path / "p.json")
    raw = json.loads(path.read_text())
    np.testing.assert_array_equal(raw["t"], np.asarray(profile.t))
    back = pj.load_profile(path)
    np.testing.assert_array_equal(np.asarray(back.c), np.asarray(profile.c))
    ts = jnp.linspace(0.0, 50.0, 101)
    np.testing.assert_array_equal(jax.vmap(back)(ts), jax.vmap(profile)(ts))
