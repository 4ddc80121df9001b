"""`pwapv tune`: a small study, failures recorded, resume checks, gradient check (kills:
tests/test_kill.py)."""

import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _configs import tune_toml
from scipy import stats

from pwapv._tune import (
    base_synthesis_config,
    eval_pairs,
    FAILURE_SCORE,
    heldout_pairs,
    load_tune_config,
    paired_difference,
    run_study,
    tune_config_from_dict,
    TuneConfigError,
    write_outputs,
)


# Slow as a whole: tuning studies: SDP re-solves, closed-loop trials, worker processes.
pytestmark = pytest.mark.slow


SMALL = tune_toml()


def _config(tmp_path, extra="", name="tune.toml"):
    p = tmp_path / name
    p.write_text(extra + SMALL)
    return p


def _study(folder):
    import optuna

    from pwapv._tune_study import _storage, STUDY_NAME

    return optuna.load_study(study_name=STUDY_NAME, storage=_storage(folder))


def test_small_study_completes_with_outputs(tmp_path):
    cfg_path = _config(tmp_path, "[refine]\nsteps = 2\nn_ic = 2\nt_final = 5.0\n"
                                 "lyapunov_samples = 20000\n")
    study = run_study(cfg_path, tmp_path / "study", 5)
    done = [t for t in study.trials if t.state.name == "COMPLETE"]
    assert len(done) == 5
    for t in done:
        assert "certified" in t.user_attrs and "fraction" in t.user_attrs
        assert 0.0 <= t.user_attrs["ci_low"] <= t.user_attrs["fraction"] <= t.user_attrs["ci_high"]
    summary = write_outputs(study, load_tune_config(cfg_path), tmp_path / "study")
    for f in ("report.md", "trials.csv", "history.png", "importance.png",
              "best_controller.json", "refined_controller.json"):
        assert (tmp_path / "study" / f).exists(), f
    assert "thesis parameters" in summary["heldout"]
    refined = summary["heldout"]["best trial, refined (optax)"]
    assert isinstance(refined["certified"], bool) and len(refined["surrogate_history"]) == 3
    assert 0.0 <= refined["sampled_violation_fraction"] <= 1.0
    # The verdict compares on the 8 held-out sets at the optimised and the actuator level, and
    # says "not shown" exactly when the paired interval holds 0.
    report = (tmp_path / "study" / "report.md").read_text()
    for level in ("kinematic", "actuator"):
        d = summary["differences"][f"best trial - thesis parameters ({level})"]
        assert len(d["per_set"]) == 8
        best = summary["heldout"]["best trial"]["levels"][level]["per_set"]
        thesis = summary["heldout"]["thesis parameters"]["levels"][level]["per_set"]
        np.testing.assert_allclose(d["per_set"], np.subtract(best, thesis), atol=1e-15)
        holds_zero = d["ci_low"] <= 0.0 <= d["ci_high"]
        assert (d["verdict"] == "not shown") == holds_zero
        assert f"at the {level} level" in summary["verdict"]
        assert f"| best trial − thesis parameters | {level} |" in report
    assert summary["verdict"].count("not shown") == sum(
        d["verdict"] == "not shown" for k, d in summary["differences"].items()
        if k.startswith("best trial - "))
    assert "t-interval of the mean over 8 held-out sets" in report
    assert "bootstrap CI over 8 profiles" in report or "Wilson CI over 8 profiles" in report


def test_float32_search_is_checked_against_float64(tmp_path):
    """objective.dtype = "float32": a trial's fraction is the float32 evaluation's, the first
    trial records the float32-vs-float64 agreement, and report.md states both."""
    from pwapv._tune import Objective, render_report, trial_rows

    cfg_path = tmp_path / "tune.toml"
    cfg_path.write_text(SMALL.replace("[objective]\n", '[objective]\ndtype = "float32"\n'))
    cfg = load_tune_config(cfg_path)
    assert cfg.dtype == "float32"
    study = run_study(cfg_path, tmp_path / "study", 2)
    first, second = sorted(study.trials, key=lambda t: t.number)
    check = first.user_attrs["f32_check"]
    assert "f32_check" not in second.user_attrs  # once per worker
    obj = Objective(cfg)
    art, _ = obj.synthesize(first.user_attrs["params_full"])
    r32, r64 = obj.evaluate(art, dtype="float32"), obj.evaluate(art, dtype="float64")
    assert first.user_attrs["fraction"] == r32["fraction"]
    assert check["n"] == r32["outcomes"].size == 4
    assert check["converged_agreement"] == np.mean(r32["outcomes"] == r64["outcomes"])
    report = render_report(trial_rows(study), None, cfg)
    assert "evaluated its trials in float32" in report
    assert f"trial {first.number}: converged flags agree on" in report


def test_integrator_reaches_every_evaluation(tmp_path):
    """objective.integrator = "dopri8": the search's and the held-out sets' evaluations
    (one `EvalSettings`) take that method at objective.dt."""
    from pwapv._tune import Objective

    cfg_path = tmp_path / "tune.toml"
    cfg_path.write_text(SMALL.replace("dt = 0.1\n", 'dt = 0.25\nintegrator = "dopri8"\n'))
    cfg = load_tune_config(cfg_path)
    assert (cfg.integrator, cfg.dt) == ("dopri8", 0.25)
    settings = Objective(cfg).settings
    assert settings.method == "dopri8" and float(settings.dt) == 0.25
    assert load_tune_config(_config(tmp_path, name="plain.toml")).integrator == "rk4"


def test_infeasible_trials_are_recorded_as_failures(tmp_path):
    base = tmp_path / "base.toml"
    # |k_i*(c)| = u |c| = 0.1 cannot be below k_lim = 0.05: every SDP is infeasible.
    base.write_text('[lmi]\nformulation = "robust"\nk_lim = 0.05\n')
    cfg_path = _config(tmp_path, f'[base]\nconfig = "{base}"\n')
    # two trials (each infeasible SDP takes 10-15 s to be declared so): each is recorded
    study = run_study(cfg_path, tmp_path / "study", 2)
    assert len(study.trials) == 2
    for t in study.trials:
        assert t.value == FAILURE_SCORE
        assert "SDP not solved" in t.user_attrs["failure"]
        assert t.user_attrs["solved"] is False


def test_failing_base_config_is_refused_before_any_worker(tmp_path, capsys):
    """preset = "foo" with 2 workers: one line, exit 2, nothing spawned or written."""
    from pwapv.cli import main

    cfg_path = _config(tmp_path, '[base]\npreset = "foo"\n')
    folder = tmp_path / "s"
    t0 = time.perf_counter()
    assert main(["tune", str(cfg_path), "--trials", "2", "--workers", "2", "--out",
                 str(folder)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "key 'base.preset' = 'foo': allowed: thesis" in err
    assert not folder.exists()
    assert time.perf_counter() - t0 < 10  # no worker start-up (each imports JAX and cvxpy)


def test_evaluation_set_errors_are_found_before_any_worker(tmp_path):
    cfg_path = tmp_path / "short.toml"
    cfg_path.write_text(SMALL.replace("t_final = 10.0", "t_final = 4.0")
                        .replace("window = 5.0", "window = 2.0"))
    with pytest.raises(TuneConfigError, match=r"\[objective\]: the evaluation set cannot be "
                                              r"drawn: .*t_final = 4.0 s is too short"):
        run_study(cfg_path, tmp_path / "s", 1, workers=2)
    assert not (tmp_path / "s").exists()


def test_resume_with_another_config_is_refused_naming_the_keys(tmp_path):
    from pwapv._tune_study import _config_json

    folder = tmp_path / "study"
    folder.mkdir()
    stored = json.dumps(_config_json(load_tune_config(_config(tmp_path))))
    (folder / "tune_config.json").write_text(stored)  # as a started study holds it
    changed = _config(tmp_path, "[search]\nalpha = [0.0, 0.1]\n", name="other.toml")
    with pytest.raises(TuneConfigError, match=r"another config.*search\.alpha: \[0\.0, 0\.05\] "
                                              r"in the study, \[0\.0, 0\.1\] now"):
        run_study(changed, folder, 1)
    assert (folder / "tune_config.json").read_text() == stored
    assert not (folder / "journal.log").exists()


def test_workers_never_reserve_more_trials_than_missing(tmp_path):
    """Two workers' views of one journal: once COMPLETE + RUNNING trials reach --trials, no
    worker gets another (the cause of `--trials 12` finishing 13)."""
    import optuna

    from pwapv._tune_study import _reserve, _storage, STUDY_NAME

    folder = tmp_path / "study"
    folder.mkdir()
    a = optuna.create_study(study_name=STUDY_NAME, storage=_storage(folder))
    b = optuna.load_study(study_name=STUDY_NAME, storage=_storage(folder))
    first = _reserve(a, folder, 2)
    second = _reserve(b, folder, 2)
    assert first is not None and second is not None
    assert _reserve(a, folder, 2) is None and _reserve(b, folder, 2) is None  # 2 running
    b.tell(second, state=optuna.trial.TrialState.FAIL)  # an interrupted trial frees its slot
    third = _reserve(a, folder, 2)
    assert third is not None and _reserve(b, folder, 2) is None
    a.tell(first, 0.5)
    a.tell(third, 0.25)
    assert _reserve(b, folder, 2) is None  # two COMPLETE: done


def test_worker_seeds_are_fresh_per_run_and_worker():
    from pwapv._tune import worker_seed

    seeds = {worker_seed(0, w, n) for w in range(4) for n in (0, 5, 9)}
    assert len(seeds) == 12
    assert worker_seed(3, 1, 5) == worker_seed(3, 1, 5)  # reproducible from the study state


def test_journal_repair_cuts_only_a_partial_last_line(tmp_path):
    from pwapv._tune_study import _repair_journal

    j = tmp_path / "journal.log"
    j.write_bytes(b'{"a":1}\n{"b":2}\n{"c":')
    _repair_journal(j)
    assert j.read_bytes() == b'{"a":1}\n{"b":2}\n'
    _repair_journal(j)
    assert j.read_bytes() == b'{"a":1}\n{"b":2}\n'


BAD = [
    ({"search": {"alpha": [0.1, 0.01]}}, r"search\.alpha.*low < high"),
    ({"search": {"alpha": [-0.1, 0.01]}}, r"search\.alpha.*alpha >= 0"),
    ({"search": {"mu_abs": [0.0, 10.0]}}, r"search\.mu_abs.*low > 0"),
    ({"search": {"mu_mode": "each"}}, r"search\.mu_mode' = 'each'.*shared, per-region"),
    ({"search": {"eps": [[1, 2]] * 5}}, r"search\.eps.*6 intervals"),
    ({"objective": {"level": "wheel"}}, r"objective\.level' = 'wheel'"),
    ({"objective": {"n_ic": 0}}, r"objective\.n_ic' = 0"),
    ({"objective": {"dtype": "float16"}}, r"objective\.dtype' = 'float16'.*float64, float32"),
    ({"objective": {"integrator": "exp-motor"}},
     r"objective\.integrator' = 'exp-motor'.*rk4, dopri8"),
    ({"objective": {"dt": -1.0}}, r"dt' = -1\.0: must be a number in \(0, 1e9\] s"),
    ({"objective": {"colour": 1}}, r"'objective\.colour' is unknown"),
    ({"base": {"preset": "thesis", "config": "x.toml"}}, r"exactly one of"),
    ({"tuning": {}}, r"section '\[tuning\]' is unknown"),
    ({"objective": {"backstepping_gain": 0}},
     r"objective\.backstepping_gain' = 0: must be a number in \(0, 1e6\] 1/s or \"alpha/2\""),
    ({"objective": {"backstepping_gain": "fast"}}, r"backstepping_gain' = 'fast'"),
    ({"heldout": {"sets": 4}}, r"heldout\.sets' = 4: must be an integer >= 8"),
    ({"heldout": {"sets": True}}, r"heldout\.sets' = True"),
    ({"heldout": {"seed": 0}}, r"heldout\.seed' = 0: the held-out sets use seeds 0\.\.7.*"
                               r"objective\.seed = 0"),
    ({"objective": {"seed": 5}}, r"heldout\.seed' = 1: .*seeds 1\.\.8.*objective\.seed = 5"),
]


@pytest.mark.parametrize("data,match", BAD, ids=[m for _, m in BAD])
def test_bad_tune_config(data, match):
    with pytest.raises(TuneConfigError, match=match):
        tune_config_from_dict(data)


def test_bad_cli_values(tmp_path, capsys):
    from pwapv.cli import main

    assert main(["tune", str(_config(tmp_path)), "--trials", "0", "--out",
                 str(tmp_path / "s")]) == 2
    assert "--trials = 0" in capsys.readouterr().err


def test_paired_difference_is_the_t_interval_of_the_mean():
    best = np.array([0.52, 0.61, 0.47, 0.58, 0.66, 0.49, 0.55, 0.60])
    ref = np.array([0.50, 0.55, 0.49, 0.52, 0.58, 0.50, 0.49, 0.57])
    d = best - ref
    half = stats.t.ppf(0.975, 7) * d.std(ddof=1) / np.sqrt(8)  # Student's closed form
    r = paired_difference(best, ref)
    assert (r.low, r.high) == pytest.approx((d.mean() - half, d.mean() + half), rel=1e-12)
    assert r.mean == pytest.approx(d.mean()) and r.verdict == "shown: better"
    assert r.text == "95 % t-interval of the mean over 8 held-out sets"
    # A positive mean with a large spread: the interval holds 0, so it is not shown.
    noisy = paired_difference(ref + [0.2, -0.15, 0.1, -0.12, 0.18, -0.2, 0.05, -0.02], ref)
    assert noisy.low < 0 < noisy.high and noisy.verdict == "not shown"
    assert paired_difference(ref - 0.1, ref).verdict == "shown: worse"
    with pytest.raises(ValueError, match="paired_difference"):
        paired_difference([0.5], [0.4])


def test_heldout_sets_are_independent_of_the_search_set(tmp_path):
    cfg = load_tune_config(_config(tmp_path))
    path = base_synthesis_config(cfg).path
    search = eval_pairs(cfg, cfg.search, path)
    sets = heldout_pairs(cfg, path)
    assert [s.seed for s in sets] == list(range(1, 9))
    every = [search] + sets
    for i, a in enumerate(every):
        for b in every[i + 1:]:
            assert not np.any(np.isin(a.ics, b.ics))
            assert not any(np.array_equal(x, y) for x in np.asarray(a.profiles.c)
                           for y in np.asarray(b.profiles.c))


def test_refine_gradient_matches_finite_differences(synthesized):
    import pwapv
    from pwapv_jax._closed_loop import ClosedLoop
    from pwapv_jax._controller import PWAPVController
    from pwapv_jax._model import Plant
    from pwapv_jax._refine import _trainable, batch_surrogate

    art = pwapv.validate_artifact(synthesized("robust")[0])
    loop = ClosedLoop.build(PWAPVController.from_artifact(art), Plant.from_artifact(art))
    t_knots = jnp.array([[0.0, 100.0]])
    c_knots = jnp.array([[0.5, 0.5]])
    # Inside the central region the whole time, so no facet is crossed.
    x0s = jnp.array([[0.3, 0.1, 0.2], [-0.2, -0.1, 0.1]])
    pidx = jnp.array([0, 0])
    args = (loop, t_knots, c_knots, x0s, pidx, jnp.asarray(0.05), 20, 5, jnp.asarray(0.05))
    gains = _trainable(loop)
    f = jax.jit(lambda g: batch_surrogate(g, *args))
    grad = jax.grad(lambda g: batch_surrogate(g, *args))(gains)
    rng = np.random.default_rng(0)
    direction = {k: jnp.asarray(rng.normal(size=v.shape)) for k, v in gains.items()}
    h = 1e-6
    plus = f({k: v + h * direction[k] for k, v in gains.items()})
    minus = f({k: v - h * direction[k] for k, v in gains.items()})
    fd = (plus - minus) / (2 * h)
    istar = loop.controller.istar
    # The central region's k is not refined (equilibrium), so its gradient must be zero.
    assert float(jnp.abs(grad["k0"][istar]).max()) == 0.0
    ad = sum(float(jnp.sum(grad[k] * direction[k])) for k in gains)
    assert abs(ad) > 1e-6
    np.testing.assert_allclose(ad, float(fd), rtol=1e-5)


VT_BASE = """
[lmi]
alpha = 0.02
grid_points = 3
[target]
mode = "soeanto"
k1 = 0.1
[region]
box_theta = 3.1415
iterations = 4
sample_points = 5000
"""


def test_small_vt_study_tunes_the_designed_target(tmp_path):
    """Two trials on a virtual-target base: each trial's artifact is a VT artifact that
    records the trial's own (alpha, k1, tau), read back from the artifact itself."""
    base = tmp_path / "vt.toml"
    base.write_text(VT_BASE)
    cfg_path = _config(tmp_path, f'[base]\nconfig = "{base}"\n[search]\nalpha = [0.01, 0.03]\n'
                                 'k1 = [0.05, 0.2]\nslab_multiplier = [0.2, 0.4]\n')
    study = run_study(cfg_path, tmp_path / "study", 2)
    done = [t for t in study.trials if t.state.name == "COMPLETE"]
    assert len(done) == 2
    seen = []
    for t in done:
        assert set(t.params) == {"alpha", "k1", "slab_multiplier"}
        a = t.user_attrs
        assert a["solved"] is True, a.get("failure")
        art = a["artifact_values"]
        assert art["target_mode"] == "soeanto" and art["formulation"] == "virtual-target"
        for key in ("alpha", "k1", "slab_multiplier"):
            assert art[key] == pytest.approx(t.params[key], rel=1e-12), key
        assert 0.0 <= a["fraction"] <= 1.0
        seen.append((art["alpha"], art["k1"], art["slab_multiplier"]))
    assert all(x != y for x, y in zip(*seen, strict=True))
    # The rows and the held-out reference: the base's own VT design, not the thesis's mu/eps.
    from pwapv._tune import BASE_VT, candidate_params, Objective, trial_rows

    rows = trial_rows(study)
    assert [r["vt"] for r in rows] == [{k: t.params[k] for k in ("k1", "slab_multiplier")}
                                       for t in done]
    cands = candidate_params(study, Objective(load_tune_config(cfg_path)))
    assert [name for name, _ in cands] == ["best trial", BASE_VT]
    assert cands[1][1] == {"alpha": 0.02, "mu": None, "eps": None,
                           "vt": {"k1": 0.1, "relax": 0.95, "slab_multiplier": 0.3,
                                  "ellipsoid_multiplier": 0.1}}


VT_REFUSED = [
    ("thesis-vt", "mu_abs = [1.0, 10.0]", r"'search\.mu_abs' = \[1\.0, 10\.0\]: is not used by "
                                           r"the base's target\.mode = 'soeanto'"),
    ("thesis-vt", "tune_eps = true", r"'search\.tune_eps' = True: .*target\.mode = 'soeanto'"),
    ("thesis-vt", "v_max = [0.01, 0.1]", r"'search\.v_max' = \[0\.01, 0\.1\]: is not used by "
                                         r"the base's target\.mode = 'soeanto' \(its search "
                                         r"keys: alpha, k1, relax"),
    ("thesis-robust", "k1 = [0.05, 0.2]", r"'search\.k1' = \[0\.05, 0\.2\]: is not used by the "
                                          r"base's target\.mode = 'fixed'"),
    ("thesis-vt", "relax = [0.5, 1.5]", r"'search\.relax' = \[0\.5, 1\.5\]: must lie in \(0, 1\]"),
    ("thesis-vt", "k1 = [0.0, 0.2]", r"'search\.k1' = \[0\.0, 0\.2\]: needs low > 0"),
]


@pytest.mark.parametrize("preset,line,match", VT_REFUSED, ids=[m for *_, m in VT_REFUSED])
def test_vt_search_keys_the_mode_does_not_use_are_refused(preset, line, match):
    import tomllib

    data = tomllib.loads(f'[base]\npreset = "{preset}"\n[search]\n{line}\n')
    with pytest.raises(TuneConfigError, match=match):
        tune_config_from_dict(data)


def test_vt_base_refuses_the_fixed_target_refinement():
    with pytest.raises(TuneConfigError, match=r"refine\.steps' = 2: must be 0 with the base's "
                                              r"target\.mode = 'soeanto'"):
        tune_config_from_dict({"base": {"preset": "thesis-vt"}, "refine": {"steps": 2}})


def test_vt_base_needs_s1_in_the_convergence_test():
    with pytest.raises(TuneConfigError, match=r"objective\.include_s1' = False: must be true "
                                              r"with the base's target\.mode = 'soeanto'"):
        tune_config_from_dict({"base": {"preset": "thesis-vt"},
                               "objective": {"include_s1": False}})


def test_resume_after_the_base_file_changed_is_refused_naming_its_key(tmp_path):
    """The study stores the base synthesis config's values, so an edited base file (same
    path) is a different config; the refusal names the base file's key and both values."""
    import shutil

    from pwapv._tune_study import _config_json

    base = tmp_path / "base.toml"
    shutil.copy(Path(__file__).parent.parent / "pwapv" / "examples" / "thesis.toml", base)
    cfg_path = _config(tmp_path, f'[base]\nconfig = "{base}"\n')
    folder = tmp_path / "study"
    folder.mkdir()
    stored = json.dumps(_config_json(load_tune_config(cfg_path)))
    (folder / "tune_config.json").write_text(stored)
    text = base.read_text()
    assert "speed = 0.1" in text
    base.write_text(text.replace("speed = 0.1", "speed = 0.2", 1))
    with pytest.raises(TuneConfigError, match=r"base\.config '.*base\.toml' key 'path\.speed': "
                                              r"0\.1 in the study, 0\.2 now"):
        run_study(cfg_path, folder, 1)
    assert (folder / "tune_config.json").read_text() == stored
    # a study stored before the base's values were recorded still resumes by its own keys
    old = json.loads(stored)
    old.pop("base_values")
    (folder / "tune_config.json").write_text(json.dumps(old))
    from pwapv._tune import check_resume_config

    assert check_resume_config(folder, load_tune_config(cfg_path)) is True


def test_top_trials_table_has_the_vt_values_only_for_a_vt_study():
    from pwapv._tune import render_top_trials

    row = {"state": "COMPLETE", "score": 0.5, "trial": 3, "alpha": 0.02, "mu": None,
           "fraction": 0.9, "ci_low": 0.8, "ci_high": 0.95, "ci_text": "Wilson", "peak_V": 10.0,
           "max_abs_K": 0.3, "certified": True, "failure": None}
    vt = render_top_trials([{**row, "vt": {"k1": 0.12, "slab_multiplier": 0.07}}]).splitlines()
    assert vt[0].endswith("| VT values |") and vt[1].count("|") == vt[0].count("|")
    assert vt[2].endswith("| k1 = 0.12, slab_multiplier = 0.07 |")
    fixed = render_top_trials([{**row, "vt": None}]).splitlines()
    assert "VT values" not in fixed[0] and fixed[2].count("|") == fixed[0].count("|")
