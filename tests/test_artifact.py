"""The pwapv-controller/2 artifact: round trip, validation errors, and the CLI that writes it."""

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import pwapv
import pwapv_contract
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


@pytest.mark.slow
@pytest.mark.parametrize("formulation", ["thesis", "robust"])
def test_round_trip(synthesized, tmp_path, formulation):
    art, _ = synthesized(formulation)
    path = pwapv.save_artifact(art, tmp_path / "c.json")
    back = pwapv.load_artifact(path).to_dict()  # a mutable copy of the frozen Artifact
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


@pytest.mark.slow
def test_cli_synthesize_preset(tmp_path, capsys):
    out = tmp_path / "controller.json"
    assert main(["synthesize", "--preset", "thesis-robust", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    art = pwapv.load_artifact(out)
    assert art["parameters"]["formulation"] == "robust"
    # "certified" is printed only for a certified artifact.
    assert ("NOT certified" in text) == (not art["certificate"]["certified"])
    assert "cond(Q)" in text and "uncontrollable" in text


@pytest.mark.slow
def test_cli_reports_unsolved_as_exit_1(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[lmi]\nk_lim = 0.05\n")
    out = tmp_path / "c.json"
    assert main(["synthesize", str(cfg), "--out", str(out)]) == 1
    assert "NOT SOLVED" in capsys.readouterr().out
    assert pwapv.load_artifact(out)["certificate"]["solved"] is False


# The typed, frozen Artifact (issue 10)
DEMO = Path(__file__).parent / "data" / "jax_demo_controller.json"


def test_artifact_accessors_read_the_file():
    raw = json.loads(DEMO.read_text())  # the file itself, read independently
    art = pwapv.load_artifact(DEMO)
    assert isinstance(art, pwapv.Artifact) and isinstance(art, dict)
    assert art.version == raw["format"] and art.target_mode == "fixed"
    assert art.certified is raw["certificate"]["certified"] and art.solved is True
    assert art.integrity_status == "absent"  # the file has no integrity field
    assert dataclasses.asdict(art.vehicle) == raw["vehicle"]
    assert dataclasses.asdict(art.motor) == raw["motor"]
    assert dataclasses.asdict(art.path) == raw["path"]
    dec = art.decision
    for name in ("Q", "Y", "k"):
        for c in ("c0", "c1"):
            np.testing.assert_array_equal(getattr(getattr(dec, name), c),
                                          np.asarray(raw["decision"][name][c], dtype=float))
    assert dec.Y_v is None


MUTATE_FROZEN = [
    (lambda a: a.__setitem__("format", "x"), TypeError),
    (lambda a: a.pop("decision"), TypeError),
    (lambda a: a.update(M=2), TypeError),
    (lambda a: a["decision"]["Q"].update(c0=None), TypeError),
    (lambda a: a["regions"].__delitem__("istar"), TypeError),
    (lambda a: a["state_names"].append("z"), TypeError),
    (lambda a: a["state_names"].__setitem__(0, "z"), TypeError),
    (lambda a: a["certificate"].setdefault("certified", True), TypeError),
    (lambda a: a["decision"]["Y"]["c0"].__setitem__((0, 0, 0), 1.0), ValueError),  # numpy's
]


@pytest.mark.parametrize("mutate,error", MUTATE_FROZEN)
def test_artifact_is_deeply_read_only(mutate, error):
    art = pwapv.load_artifact(DEMO)
    before = art.to_json()
    with pytest.raises(error, match="read-only"):
        mutate(art)
    assert art.to_json() == before
    assert copy.deepcopy(art) is art  # immutable: a copy is the same value


def test_artifact_replace_makes_a_new_validated_one(tmp_path):
    art = pwapv.load_artifact(pwapv.save_artifact(pwapv.load_artifact(DEMO), tmp_path / "a.json"))
    assert art.integrity_status == "intact"
    new = art.replace({"parameters.alpha": 0.02}, certificate={**art["certificate"],
                                                              "note": "changed"})
    assert isinstance(new, pwapv.Artifact) and new is not art
    assert new["parameters"]["alpha"] == 0.02 and new["certificate"]["note"] == "changed"
    assert art["parameters"]["alpha"] == 0.01 and art["certificate"]["note"] != "changed"
    assert new.integrity_status == "modified after synthesis"
    # the same rules as at load (controller rules included), naming the key
    with pytest.raises(pwapv.ArtifactError, match=r"parameters\.alpha.*decay rate"):
        art.replace({"parameters.alpha": -1.0})
    with pytest.raises(pwapv.ArtifactError, match=r"'rho\.min' is not an object"):
        art.replace({"rho.min.x": 1.0})
    draft = art.to_dict()  # a mutable deep copy
    draft["decision"]["Q"]["c0"][0, 0] += 1.0
    assert art["decision"]["Q"]["c0"][0, 0] == draft["decision"]["Q"]["c0"][0, 0] - 1.0


def test_artifact_json_round_trip_and_the_callers_arrays(tmp_path):
    art = pwapv.load_artifact(DEMO)
    text = art.to_json()
    back = pwapv.Artifact.from_json(text)
    assert back.integrity_status == "intact" and back.to_json() == text
    assert json.loads(text)["integrity"]["sha256"] == pwapv_contract.content_digest(art)
    path = back.save(tmp_path / "b.json")
    assert path.read_text() == text and pwapv.Artifact.load(path).integrity_status == "intact"
    # building an Artifact copies the arrays: the caller's own stay writeable
    draft = art.to_dict()
    frozen = pwapv.Artifact(draft)
    assert draft["decision"]["Q"]["c0"].flags.writeable
    assert not frozen["decision"]["Q"]["c0"].flags.writeable
    with pytest.raises(pwapv.ArtifactError, match="not valid JSON"):
        pwapv.Artifact.from_json("{nope")


def test_from_json_turns_only_numbers_into_nan_and_inf():
    raw = json.loads(DEMO.read_text())
    raw["state_names"] = ["nan", "inf", "-inf"]  # names that look like numbers
    raw["certificate"].update(status="nan", solver="inf", margin="inf", solved=False)
    raw["decision"]["Q"]["c0"][0][0] = "nan"  # an unsolved synthesis writes NaN gains
    raw["parameters"]["formulation"] = "inf"
    art = pwapv.Artifact.from_json(json.dumps(raw), controller=False)
    assert art["state_names"] == ["nan", "inf", "-inf"]
    assert art["certificate"]["status"] == "nan" and art["certificate"]["solver"] == "inf"
    assert art["parameters"]["formulation"] == "inf"
    assert art["certificate"]["margin"] == float("inf")
    assert np.isnan(art["decision"]["Q"]["c0"][0, 0])
    # and the text written back keeps the names as names
    again = pwapv.Artifact.from_json(art.to_json(), controller=False)
    assert again["state_names"] == ["nan", "inf", "-inf"] and np.isnan(
        again["decision"]["Q"]["c0"][0, 0])
