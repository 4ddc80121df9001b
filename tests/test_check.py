"""Issue 12, "Certificates are trusted from the file": `pwapv check`, the loaders' re-check,
the sanity rules of the loader, the integrity field and the report's wording.

Every tampering that the issue lists is applied to a committed artifact (the certified
virtual-target design, or the not-certified robust one) and must be detected by `pwapv check`
and by both loaders (`simulate`, `sweep`), each with an error that names the field. The
untampered files are the reference: the same commands accept them.
"""

import argparse
import json
import re
from pathlib import Path

import numpy as np
import pytest

import pwapv_contract as pc
import pwapv_jax as pj
import synthesis
from pwapv import _check
from pwapv.cli import main
from pwapv_jax import _lyapunov as ly, _roc as roc


DATA = Path(__file__).parent / "data"
VT = DATA / "thesis_vt_controller.json"  # certified on its region; no integrity field
ROBUST = DATA / "thesis_robust_controller.json"  # not certified; integrity field
SAMPLES = "2000"  # the sampled check's size in these tests (the LMIs are checked in full)


@pytest.fixture(autouse=True)
def small_loader_samples(monkeypatch):
    monkeypatch.setattr(_check, "LOADER_SAMPLES", int(SAMPLES))


def _raw(path):
    return json.loads(Path(path).read_text())


def _write(tmp_path, obj, name="tampered.json"):
    f = tmp_path / name
    f.write_text(json.dumps(obj))
    return str(f)


def _scale(obj, key, factor):
    for c in ("c0", "c1"):
        obj["decision"][key][c] = (np.asarray(obj["decision"][key][c]) * factor).tolist()


def _scale_slab(obj, key, slab, factor):
    for c in ("c0", "c1"):
        values = np.asarray(obj["decision"][key][c])
        values[slab] *= factor
        obj["decision"][key][c] = values.tolist()


def _shift_A(obj, certified):
    # the attack: a stabilising shift of A, no uncertainty, containment claimed
    M, n = obj["M"], obj["n"]
    obj["system"]["A"]["c0"] = (np.asarray(obj["system"]["A"]["c0"])
                                - 10 * np.eye(n)[None]).tolist()
    obj["uncertainty"]["W_A"] = np.zeros((M, n, n)).tolist()
    obj["uncertainty"]["W_a"] = np.zeros((M, n, n)).tolist()
    obj["uncertainty"]["containment"]["contained"] = [True] * M
    obj["certificate"]["certified"] = certified


def _set(obj, value, *keys):
    for k in keys[:-1]:
        obj = obj[k]
    obj[keys[-1]] = value


def _indefinite(obj):
    obj["decision"]["Q"]["c0"] = np.diag([1.0, -1.0, 1.0]).tolist()
    obj["decision"]["Q"]["c1"] = np.zeros((3, 3)).tolist()


def _edges(obj):
    obj["regions"]["edges"][0], obj["regions"]["edges"][-1] = -10.0, 10.0


def _huge_Y(obj):
    obj["decision"]["Y"]["c0"][0][0][0] = 1e300


CLAIM = r"certificate\.certified: the file says True"
# (id, base file, tampering, the field the error must name)
TAMPERINGS = [
    ("certified-by-hand", ROBUST, lambda o: _set(o, True, "certificate", "certified"),
     CLAIM),
    ("Q-times-0.1", VT, lambda o: _scale(o, "Q", 0.1), CLAIM),
    ("Y-times-50", VT, lambda o: _scale(o, "Y", 50.0), CLAIM),
    ("Y-negated", VT, lambda o: _scale(o, "Y", -1.0), CLAIM),
    ("alpha-5", VT, lambda o: _set(o, 5.0, "parameters", "alpha"), r"parameters\.alpha.*\[0, 1\]"),
    ("A-shifted", ROBUST, lambda o: _shift_A(o, True), r"system\.A\.c0"),
    ("Q-negative-definite", VT, lambda o: _scale(o, "Q", -1.0), r"decision\.Q.*positive definite"),
    ("Q-indefinite", VT, _indefinite, r"decision\.Q.*positive definite"),
    ("edges-10", VT, _edges, r"regions\.edges.*partition \(-pi, pi\]"),
    ("Y-1e300", VT, _huge_Y, r"decision\.Y\.c0.*magnitude"),
    # claims the re-check re-derives: the rate bound, and the stated bounds on gains and region
    ("rate-max-halved", VT, lambda o: _set(o, 3.5, "rho", "rate_max"),
     r"rho\.rate_max: differs by 3\.5"),
    ("central-gain-doubled", VT, lambda o: _scale_slab(o, "Y", 2, 2.0),
     r"certificate\.max_abs_K: the file says 0\.655"),
    ("max-abs-K-understated", VT, lambda o: _set(o, 0.1, "certificate", "max_abs_K"),
     r"certificate\.max_abs_K: the file says 0\.1, the re-check finds 0\.655"),
    ("cond-Q-understated", VT, lambda o: _set(o, 1.0, "certificate", "cond_Q"),
     r"certificate\.cond_Q: the file says 1, the re-check finds 1\.8"),
    ("reach-overstated", VT, lambda o: _set(o, [4.0, 3.0, 3.0], "certificate", "region", "reach"),
     r"certificate\.region\.reach: the file says \[4\.0, 3\.0, 3\.0\]"),
    ("r-tilde-bound-understated", VT, lambda o: _set(o, 1.0, "certificate", "region",
                                                    "max_abs_r_tilde_bound"),
     r"certificate\.region\.max_abs_r_tilde_bound: the file says 1, the re-check "
     r"finds 3\.069"),
]
IDS = [t[0] for t in TAMPERINGS]


@pytest.fixture()
def profile(tmp_path):
    f = tmp_path / "profile.json"
    f.write_text(json.dumps({"t": [0.0, 10.0], "c": [0.0, 0.5]}))
    return str(f)


def _one_error_line(err, match):
    # one error line naming the field; a file with an integrity field also warns that it was
    # modified after synthesis
    lines = [ln for ln in err.strip().splitlines() if ln]
    errors = [ln for ln in lines if ": error: " in ln]
    assert len(errors) == 1 and "Traceback" not in err, err
    assert all("modified after synthesis" in ln for ln in lines if ln not in errors), err
    assert re.search(match, errors[0]), errors[0]


@pytest.mark.slow
@pytest.mark.parametrize("name,base,tamper,match", TAMPERINGS, ids=IDS)
def test_pwapv_check_detects(name, base, tamper, match, tmp_path, capsys):
    obj = _raw(base)
    tamper(obj)
    rc = main(["check", _write(tmp_path, obj), "--samples", SAMPLES])
    out, err = capsys.readouterr()
    assert rc == 2
    assert "certified (re-checked" not in out
    _one_error_line(err, match)


@pytest.mark.slow
@pytest.mark.parametrize("name,base,tamper,match", TAMPERINGS, ids=IDS)
@pytest.mark.parametrize("command", ["simulate", "sweep"])
def test_loaders_detect(command, name, base, tamper, match, tmp_path, profile, capsys):
    obj = _raw(base)
    tamper(obj)
    controller = _write(tmp_path, obj)
    if command == "simulate":
        argv = ["simulate", "--controller", controller, "--profile", profile, "--x0", "0.1,0,0",
                "--t-final", "1", "--out", str(tmp_path / "t.npz")]
    else:
        argv = ["sweep", str(Path(__file__).parents[1] / "pwapv" / "examples" / "sweep-vt.toml"),
                "--controller", controller, "--out", str(tmp_path / "s.nc")]
    rc = main(argv)
    _, err = capsys.readouterr()
    assert rc == 2
    _one_error_line(err, match)
    assert not list(tmp_path.glob("t.npz")) and not list(tmp_path.glob("s.nc"))


def test_the_shifted_A_is_no_longer_certified_by_recheck():
    # before issue 12 this returned certified = True with margin -3.9e-10
    obj = _raw(ROBUST)
    _shift_A(obj, False)
    art = pc.validate_artifact(pc._artifact._from_json(obj))
    rc = synthesis.recheck(art, sample_points=int(SAMPLES))
    assert rc["certified"] is False
    assert not rc["checks"]["system_rederived"]["ok"]
    assert "system.A.c0" in rc["checks"]["system_rederived"]["value"]
    assert not rc["checks"]["bounds_contained_dense"]["ok"]
    assert not rc["checks"]["sampled_lyapunov"]["ok"]
    # the LMIs use the re-derived A, not the file's: the margin is that of the same file with
    # only the uncertainty removed, A untouched
    only_W = _raw(ROBUST)
    _shift_A(only_W, False)
    only_W["system"] = _raw(ROBUST)["system"]
    plain = synthesis.recheck(pc.validate_artifact(pc._artifact._from_json(only_W)),
                              sample_points=int(SAMPLES))
    assert plain["checks"]["system_rederived"]["ok"]
    assert rc["margin"] == pytest.approx(plain["margin"], rel=1e-12)
    # and without the certified flag, `pwapv check` still names the field
    assert main(["check", _write_tmp(obj), "--samples", SAMPLES]) == 2


def _write_tmp(obj):
    import tempfile

    f = Path(tempfile.mkdtemp()) / "a.json"
    f.write_text(json.dumps(obj))
    return str(f)


def test_untampered_files(capsys):
    assert main(["check", str(VT), "--samples", SAMPLES]) == 0
    out, _ = capsys.readouterr()
    assert "certified (re-checked: margin -1.015e-04" in out
    assert "no integrity field" in out  # an older file: the re-check, not the hash, counts
    assert main(["check", str(ROBUST), "--samples", SAMPLES]) == 3
    out, _ = capsys.readouterr()
    assert "NOT certified (failed: lmi_grid, lmi_dense, bounds_contained_dense" in out
    assert "integrity intact" in out


def test_the_loader_rechecks_a_claim(capsys):
    art = pc.load_artifact(VT)
    args = argparse.Namespace(verbosity=0)
    assert _check.trusted_certificate(args, "simulate", art, str(VT)) is True
    assert "certificate re-checked" in capsys.readouterr().err
    robust = pc.load_artifact(ROBUST)  # no claim: nothing to re-check, used as not certified
    assert _check.trusted_certificate(args, "simulate", robust, str(ROBUST)) is False


def test_integrity_field(tmp_path, capsys):
    art = pc.load_artifact(VT)
    assert pc.integrity_status(art) == "absent"
    path = pc.save_artifact(art, tmp_path / "vt.json")
    back = pc.load_artifact(path)
    assert back["integrity"]["status"] == "intact"
    assert back["integrity"]["pwapv_version"] == pc.__version__
    assert back["integrity"]["sha256"] == pc.content_digest(_raw(path))
    # the same numbers written differently (1 as 1.0, another indent) are the same content
    obj = _raw(path)
    assert obj["rho"]["min"] == -1.0
    obj["rho"]["min"] = -1
    (tmp_path / "same.json").write_text(json.dumps(obj, indent=4))
    assert pc.load_artifact(tmp_path / "same.json")["integrity"]["status"] == "intact"
    # one entry changed by one ulp is a change
    obj["decision"]["k"]["c0"][0][0] = float(np.nextafter(obj["decision"]["k"]["c0"][0][0], 1))
    f = _write(tmp_path, obj, "changed.json")
    changed = pc.load_artifact(f)
    assert changed["integrity"]["status"] == "modified after synthesis"
    # ... which `pwapv check` says, and re-checks instead of trusting (the numbers still hold)
    assert main(["check", f, "--samples", SAMPLES]) == 0
    out, _ = capsys.readouterr()
    assert "modified after synthesis" in out and "certified (re-checked" in out
    with pytest.warns(UserWarning, match="modified after synthesis.*re-checked, not trusted"):
        _check.trusted_certificate(argparse.Namespace(verbosity=-1), "sweep", changed, f)
    bad = _raw(path)
    bad["integrity"]["sha256"] = "xyz"
    with pytest.raises(pc.ArtifactError, match=r"integrity\.sha256.*64 lower-case hex"):
        pc.validate_artifact(bad)


def test_report_section_states_certified_only_from_the_recheck():
    art = pc.load_artifact(VT)
    ctl = pj.PWAPVController.from_artifact(art)
    lyap = ly.sampled_check(ctl, speed=0.1, rho_min=-1, rho_max=1, rho_bar=2, n_samples=256)
    s = roc.summary(np.ones((1, 4), bool), np.zeros((1, 4), bool))
    kw = dict(level="kinematic", ic_box={"theta": [-3, 3]}, n_profiles=1, definition="d")
    # the file's claim alone is not enough
    text = roc.report_section(art, lyap, s, **kw)
    assert "NOT re-checked" in text and "certified by" not in text and "globally" not in text
    res = _check.check_artifact(art, sample_points=int(SAMPLES))
    text = roc.report_section(art, lyap, s, recheck=_check.report_recheck(res), **kw)
    assert "certified by the numpy re-check" in text and "on the region stated" in text
    assert "globally" not in text
    assert "E(c) = {xᵀQ(c)⁻¹x ≤ 1} inside abs(θ) ≤ 3.1415 rad" in text
    assert "| region |" in text and "| result |" in text
    # a failed re-check says NOT certified with the failed checks and contradicted claims
    tampered = art.to_dict()  # the loaded Artifact is read-only
    tampered["decision"]["Y"]["c0"] = -tampered["decision"]["Y"]["c0"]
    tampered["decision"]["Y"]["c1"] = -tampered["decision"]["Y"]["c1"]
    res = _check.check_artifact(tampered, sample_points=int(SAMPLES))
    text = roc.report_section(tampered, lyap, s, recheck=_check.report_recheck(res), **kw)
    assert "NOT certified (failed: lmi_grid" in text
    assert "the file's claims do not hold: certificate.certified" in text
    # "globally" only where the certificate's region is global (fixed target) and re-checked
    robust = pc.load_artifact(ROBUST)
    text = roc.report_section(robust, lyap, s, recheck={"certified": True, "margin": -1.0,
                                                        "checks": {}}, **kw)
    assert "globally" in text and "every x" in text


def test_a_smaller_sampled_check_never_overrules_the_files(tmp_path, capsys):
    # the file's own 10^6-sample check found a violation and says not certified; a re-check
    # with fewer samples that happens to find none must not print "certified"
    obj = _raw(VT)
    obj["certificate"]["certified"] = False
    obj["certificate"]["checks"]["sampled_inside_E"] = {"ok": False, "value": 1}
    assert main(["check", _write(tmp_path, obj), "--samples", SAMPLES]) == 3
    out, _ = capsys.readouterr()
    assert "NOT certified (failed: sampled_as_recorded)" in out


def test_a_region_covering_the_sampling_box_ends_the_outside_sampling(tmp_path, capsys):
    """Q scaled x10 makes E(c) cover the whole outside-E sampling box, so no draw has V > 1:
    the sampler stops after its bounded number of draws and says so, and `pwapv check`
    answers (before the bound existed it looped for ever). An alarm turns a regression into a
    failure instead of a hang."""
    import signal

    obj = _raw(VT)
    _scale(obj, "Q", 10.0)
    obj["certificate"]["certified"] = False
    path = _write(tmp_path, obj)

    def hang(*_):
        raise TimeoutError("the re-check did not end within 120 s")

    old = signal.signal(signal.SIGALRM, hang)
    signal.alarm(120)
    try:
        rc = synthesis.recheck(pc.load_artifact(path), sample_points=int(SAMPLES))
        assert main(["check", path, "--samples", SAMPLES]) == 2  # claims no longer hold
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    outside = rc["sampled"]["outside"]
    assert outside["samples"] == 0 and outside["violations"] == 0
    assert outside["drawn"] == synthesis._certificate.MAX_DRAWS_PER_SAMPLE * int(SAMPLES)
    assert "covers the sampling box" in outside["note"] and "skipped" in outside["note"]
    # every draw is inside E: the region does reach beyond the box on each axis
    assert all(r > b for r, b in zip(rc["region"]["reach"], (np.pi, 2.0, 2.0)))
    assert rc["certified"] is False
    assert "certificate.sampled.inside.violations" in capsys.readouterr().err
