"""The pwapv-controller/2 artifact: round trip, validation errors, and the CLI that writes it."""

import copy
import json

import numpy as np
import pytest

import pwapv
from pwapv.cli import main
from pwapv_contract._artifact import _to_jsonable


def _equal(a, b, path=""):
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _equal(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float),
                                      err_msg=path)
    elif isinstance(a, float) and np.isnan(a):
        assert np.isnan(b), path
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for j, (x, y) in enumerate(zip(a, b)):
            _equal(x, y, f"{path}[{j}]")
    else:
        assert a == b, path


@pytest.mark.parametrize("formulation", ["thesis", "robust"])
def test_round_trip(synthesized, tmp_path, formulation):
    art, _ = synthesized(formulation)
    path = pwapv.save_artifact(art, tmp_path / "c.json")
    back = pwapv.load_artifact(path)
    # the file adds the integrity field; everything else reads back exactly
    assert back.pop("integrity")["status"] == "intact"
    direct = pwapv.validate_artifact(json.loads(json.dumps(_to_jsonable(art))))
    assert direct.pop("integrity") == {"status": "absent"}
    _equal(direct, back)
    np.testing.assert_array_equal(back["decision"]["Q"]["c0"], art["decision"]["Q"]["c0"])
    assert back["format"] == "pwapv-controller/2"
    assert back["target"]["mode"] == "fixed" and back["target"]["feedforward"] is False
    assert back["certificate"]["certified"] is False
    assert len(pwapv.artifact_hash(path)) == 64


MUTATIONS = [
    (lambda a: a.update(format="pwapv-controller/0"), r"'format'.*pwapv-controller/1"),
    (lambda a: a.pop("decision"), r"'decision' is missing"),
    (lambda a: a["decision"]["Q"].update(c0=np.eye(2)), r"decision\.Q\.c0.*shape \(3, 3\)"),
    (lambda a: a["regions"].update(edges=a["regions"]["edges"][::-1]),
     r"regions\.edges.*strictly increasing"),
    (lambda a: a["regions"].update(istar=0), r"regions\.istar.*holding 0"),
    (lambda a: a["rho"].update(rate_max=-1.0), r"rho\.rate_max.*>= 0"),
    (lambda a: a["vehicle"].update(mass=0.0), r"vehicle\.mass.*positive"),
    (lambda a: a["parameters"].update(eps=[1.0, 2.0]), r"parameters\.eps.*shape \(6,\)"),
    (lambda a: a["certificate"].update(certified="yes"), r"certificate\.certified.*true or false"),
    (lambda a: a["system"]["A"]["c1"].__setitem__((0, 0, 0), np.nan),
     r"system\.A\.c1.*finite"),
    (lambda a: a.update(integrity={"scheme": "md5", "sha256": "0" * 64,
                                   "pwapv_version": "0.1.0"}), r"integrity\.scheme"),
]

# issue 12: what cannot be a controller, rejected by every loader (`load_artifact`)
NOT_CONTROLLERS = [
    (lambda a: a["decision"]["Q"].update(c0=-a["decision"]["Q"]["c0"]),
     r"decision\.Q.*positive definite on \[rho\.min, rho\.max\]"),
    (lambda a: a["regions"]["edges"].__setitem__(-1, 3.0), r"regions\.edges.*partition"),
    (lambda a: a["parameters"].update(alpha=-0.1), r"parameters\.alpha.*decay rate in \[0, 1\]"),
    (lambda a: a["decision"]["k"]["c1"].__setitem__((0, 0), 2e6),
     r"decision\.k\.c1.*magnitude 2e\+06"),
    (lambda a: a["system"]["B"]["c0"].__setitem__((0, 0, 0), -1e7), r"system\.B\.c0.*magnitude"),
]


@pytest.mark.parametrize("mutate,match", MUTATIONS, ids=[m for _, m in MUTATIONS])
def test_validation_names_the_key(synthesized, mutate, match):
    art = copy.deepcopy(synthesized("thesis")[0])
    mutate(art)
    with pytest.raises(pwapv.ArtifactError, match=match):
        pwapv.validate_artifact(art)


@pytest.mark.parametrize("mutate,match", NOT_CONTROLLERS, ids=[m for _, m in NOT_CONTROLLERS])
def test_loader_rejects_what_cannot_be_a_controller(synthesized, mutate, match, tmp_path):
    art = copy.deepcopy(synthesized("thesis")[0])
    pwapv.validate_artifact(art, controller=True)  # the untampered one is accepted
    mutate(art)
    with pytest.raises(pwapv.ArtifactError, match=match):
        pwapv.validate_artifact(art, controller=True)
    # a synthesis still writes what its solver returned; loading the file refuses it
    path = tmp_path / "c.json"
    path.write_text(pwapv.dumps_artifact(art))
    with pytest.raises(pwapv.ArtifactError, match="c.json: .*" + match):
        pwapv.load_artifact(path)


def test_load_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(pwapv.ArtifactError, match="bad.json.*not valid JSON"):
        pwapv.load_artifact(bad)
    with pytest.raises(pwapv.ArtifactError, match="cannot read"):
        pwapv.load_artifact(tmp_path / "missing.json")


def test_cli_synthesize_preset(tmp_path, capsys):
    out = tmp_path / "controller.json"
    assert main(["synthesize", "--preset", "thesis-robust", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    art = pwapv.load_artifact(out)
    assert art["parameters"]["formulation"] == "robust"
    # "certified" is printed only for a certified artifact.
    assert ("NOT certified" in text) == (not art["certificate"]["certified"])
    assert "cond(Q)" in text and "uncontrollable" in text


def test_cli_reports_unsolved_as_exit_1(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[lmi]\nk_lim = 0.05\n")
    out = tmp_path / "c.json"
    assert main(["synthesize", str(cfg), "--out", str(out)]) == 1
    assert "NOT SOLVED" in capsys.readouterr().out
    assert pwapv.load_artifact(out)["certificate"]["solved"] is False
