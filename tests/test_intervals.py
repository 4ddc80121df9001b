"""The converged fraction's interval: coverage by simulation, the one-profile path, NaN/mask.

The references are independent of `pwapv_jax.fraction_interval`: a known truth (the mean of a
Beta distribution), scipy's binomtest Wilson interval called here, Wilson's closed forms, and a
percentile bootstrap over profiles written out in numpy.
"""

import math

import numpy as np
import pytest
from scipy import stats

import pwapv_jax as pj


def _clustered(rng, n_profiles, n_ic, a, b):
    """Per-profile probabilities p_j ~ Beta(a, b), pairs Bernoulli(p_j): (P, I) booleans."""
    p = rng.beta(a, b, n_profiles)
    return rng.uniform(size=(n_profiles, n_ic)) < p[:, None]


def test_bootstrap_over_profiles_covers_where_pooled_wilson_does_not():
    # A strongly clustered model, like the tuning study's design (16 profiles x 64 ICs):
    # intra-profile correlation 1/(a + b + 1) = 0.45, so pooled pairs overstate the sample.
    a, b, n_profiles, n_ic, reps = 0.6, 0.9, 16, 64, 300
    truth = a / (a + b)
    rng = np.random.default_rng(2024)
    cover_boot = cover_pooled = 0
    for r in range(reps):
        conv = _clustered(rng, n_profiles, n_ic, a, b)
        ci = pj.fraction_interval(conv, seed=r, n_resamples=1999)
        assert ci.method.startswith("bootstrap") and ci.profiles == n_profiles
        cover_boot += ci.low <= truth <= ci.high
        w = stats.binomtest(int(conv.sum()), conv.size).proportion_ci(method="wilson")
        cover_pooled += w.low <= truth <= w.high
    assert cover_boot / reps >= 0.90, cover_boot / reps
    # The pooled Wilson interval treats 1024 pairs as independent: it covers far less often,
    # which is what this test would catch if the interval fell back to pooling.
    assert cover_pooled / reps < 0.6, cover_pooled / reps


def test_bootstrap_agrees_with_a_numpy_percentile_bootstrap_over_profiles():
    rng = np.random.default_rng(5)
    conv = _clustered(rng, 40, 50, 2.0, 3.0)
    ci = pj.fraction_interval(conv, seed=1)
    k, n = conv.sum(axis=1), conv.shape[1]
    draws = rng.integers(0, 40, size=(20000, 40))
    pooled = k[draws].sum(axis=1) / (n * 40)
    lo, hi = np.quantile(pooled, [0.025, 0.975])
    assert ci.fraction == pytest.approx(conv.mean(), abs=1e-15)
    # BCa corrects the percentile ends by a small amount at 40 profiles, far less than the
    # interval's width (about 0.12).
    assert abs(ci.low - lo) < 0.015 and abs(ci.high - hi) < 0.015
    assert ci.text == "95 % BCa bootstrap CI over 40 profiles"
    # Seeded: the same call gives the same interval.
    assert pj.fraction_interval(conv, seed=1) == ci
    # Only per-profile counts matter: shuffling initial conditions within profiles is a no-op.
    shuffled = np.array([rng.permutation(row) for row in conv])
    assert pj.fraction_interval(shuffled, seed=1) == ci


def test_single_profile_is_wilson():
    z = stats.norm.ppf(0.975)
    conv = np.zeros((1, 100), bool)
    ci = pj.fraction_interval(conv)
    # k = 0: Wilson's closed form [0, z^2 / (n + z^2)].
    assert ci.method == "wilson" and ci.low == pytest.approx(0.0, abs=1e-15)
    assert ci.high == pytest.approx(z * z / (100 + z * z), rel=1e-12)
    # k = n/2: symmetric about 1/2, half-width z sqrt(n/4 + z^2/4) / (n + z^2).
    conv[0, :50] = True
    ci = pj.fraction_interval(conv)
    half = z * math.sqrt(100 / 4 + z * z / 4) / (100 + z * z)
    assert (ci.low, ci.high) == pytest.approx((0.5 - half, 0.5 + half), rel=1e-12)
    # A textbook case (Newcombe 1998, 81 of 263): 0.2553-0.3662, and scipy's binomtest.
    conv = np.zeros((1, 263), bool)
    conv[0, :81] = True
    ci = pj.fraction_interval(conv, confidence=0.95)
    assert (round(ci.low, 4), round(ci.high, 4)) == (0.2553, 0.3662)
    ref = stats.binomtest(81, 263).proportion_ci(confidence_level=0.9, method="wilson")
    ci90 = pj.fraction_interval(conv, confidence=0.9)
    assert (ci90.low, ci90.high) == pytest.approx((ref.low, ref.high), rel=1e-12)
    assert ci.text == "95 % Wilson CI over 263 pairs of 1 profile"


def test_unfinished_pairs_are_left_out_and_counted():
    rng = np.random.default_rng(3)
    conv = _clustered(rng, 6, 32, 1.0, 1.0)
    partial = conv.astype(float)
    partial[4, 10:] = np.nan  # an interrupted sweep: the tail of one profile ...
    partial[5, :] = np.nan  # ... and a profile never started
    ci = pj.fraction_interval(partial, seed=4)
    finished = ~np.isnan(partial)
    assert ci.finished == 5 * 32 - 22 and ci.unfinished == 22 + 32 and ci.profiles == 5
    assert ci.converged == int(conv[finished].sum())
    assert ci.fraction == pytest.approx(conv[finished].mean(), rel=1e-15)
    # NaN and an explicit mask are the same thing, and an empty profile is simply absent.
    assert pj.fraction_interval(conv, finished, seed=4) == ci
    trimmed = pj.fraction_interval(partial[:5], seed=4)
    assert (trimmed.low, trimmed.high, trimmed.fraction) == (ci.low, ci.high, ci.fraction)
    assert "54 unfinished pairs left out" in ci.describe()
    # A single finished profile falls back to Wilson on its finished pairs.
    one = pj.fraction_interval(conv, np.repeat(np.arange(6)[:, None] == 0, 32, axis=1))
    ref = stats.binomtest(int(conv[0].sum()), 32).proportion_ci(method="wilson")
    assert one.method == "wilson" and (one.low, one.high) == pytest.approx((ref.low, ref.high))
    none = pj.fraction_interval(np.full((2, 3), np.nan))
    assert none.method == "none" and math.isnan(none.fraction) and none.unfinished == 6

    s = pj.summary(partial, np.where(np.isnan(partial), np.nan, ~conv), seed=4)
    assert (s["fraction"], s["ci_low"], s["ci_high"]) == (ci.fraction, ci.low, ci.high)
    assert s["trials"] == ci.finished and s["unfinished"] == ci.unfinished
    assert s["failed"] == int((~conv)[finished].sum())
    assert s["interval_text"] == ci.text


def test_equal_profiles_count_each_profile_once():
    # Every profile at 0 converged: the bootstrap has no spread, so each profile is one trial.
    ci = pj.fraction_interval(np.zeros((4, 64), bool))
    ref = stats.binomtest(0, 4).proportion_ci(method="wilson")
    assert ci.method == "wilson-profiles" and (ci.low, ci.high) == pytest.approx(
        (ref.low, ref.high))


@pytest.mark.parametrize("args,match", [
    ((np.zeros(5, bool),), r"shape \(profiles, initial conditions\), found shape \(5,\)"),
    ((np.full((2, 2), 0.5),), r"0, 1 and NaN .* found 0\.5"),
    ((np.zeros((2, 2), bool), np.ones((2, 3), bool)), r"mask: expected booleans"),
])
def test_bad_inputs(args, match):
    with pytest.raises(ValueError, match=match):
        pj.fraction_interval(*args)
    with pytest.raises(ValueError, match=r"confidence: expected a number in \(0, 1\)"):
        pj.fraction_interval(np.zeros((2, 2), bool), confidence=1.5)


BOX = {"theta": [-3.0, 3.0], "s1": [-1.0, 1.0], "y1": [-0.5, 0.5]}


def test_eval_sets_are_seeded_and_never_share_a_profile():
    kw = dict(ranges=BOX, t_final=200.0, c_min=-1.0, c_max=1.0, rate_max=2.0)
    a = pj.eval_set(5, 3, 0, **kw)
    b = pj.eval_set(5, 3, 1, **kw)
    again = pj.eval_set(5, 3, 0, **kw)
    np.testing.assert_array_equal(a.x0s, again.x0s)
    np.testing.assert_array_equal(np.asarray(a.profiles.c), np.asarray(again.profiles.c))
    # Profile-major pairs: pair p*n_ic + i is (profile p, initial condition i).
    np.testing.assert_array_equal(a.profile_index, np.repeat(np.arange(3), 5))
    np.testing.assert_array_equal(a.x0s[5:10], a.ics)
    assert np.all(a.ics >= [-3, -1, -0.5]) and np.all(a.ics <= [3, 1, 0.5])
    assert not np.any(np.isin(a.ics, b.ics))
    ca, cb = np.asarray(a.profiles.c), np.asarray(b.profiles.c)
    assert not any(np.array_equal(x, y) for x in ca for y in cb)
    with pytest.raises(ValueError, match="eval_set n_profiles: expected an integer >= 1"):
        pj.eval_set(5, 0, 0, **kw)
