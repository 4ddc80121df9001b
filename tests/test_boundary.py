"""The artifact is validated once, where it enters, and serialised once (issue 10).

A `pwapv synthesize` run counts every call of `validate_artifact` (the package's name and the
module's, which `Artifact` uses) and every serialisation of the whole artifact (`_to_jsonable`
called on the top-level mapping): one each, and the file written is the one the run held.
"""

import json

import numpy as np
import pytest

import pwapv_contract
import synthesis
from pwapv.cli import main
from pwapv_contract import _artifact


@pytest.fixture
def counted(monkeypatch):
    """Counting wrappers around the validator and the serialiser; returns the counts."""
    counts = {"validate": 0, "serialise": 0}
    validate, to_jsonable = _artifact.validate_artifact, _artifact._to_jsonable

    def counting_validate(*args, **kwargs):
        counts["validate"] += 1
        return validate(*args, **kwargs)

    def counting_to_jsonable(value):
        if isinstance(value, dict) and "format" in value:  # the whole artifact, not a part
            counts["serialise"] += 1
        return to_jsonable(value)

    monkeypatch.setattr(_artifact, "validate_artifact", counting_validate)
    monkeypatch.setattr(pwapv_contract, "validate_artifact", counting_validate)
    monkeypatch.setattr(_artifact, "_to_jsonable", counting_to_jsonable)
    return counts


# Small versions of the two kinds of synthesis (fixed target, virtual target), for speed.
SMALL = {"fixed": lambda: synthesis.preset("thesis").replace(grid_points=5),
         "soeanto": lambda: synthesis.preset("thesis-vt").replace(
             grid_points=3, iterations=2, sample_points=2000)}


@pytest.mark.slow
@pytest.mark.parametrize("mode", sorted(SMALL))
def test_synthesize_validates_once_and_serialises_once(mode, tmp_path, monkeypatch, counted,
                                                       capsys):
    import pwapv._synthesize as cmd

    held = {}
    real_run = synthesis.Synthesizer.run

    def run(self, *args, **kwargs):
        held["art"] = real_run(self, *args, **kwargs)
        return held["art"]

    monkeypatch.setattr(cmd, "_config", lambda args: SMALL[mode]())
    monkeypatch.setattr(synthesis.Synthesizer, "run", run)
    out = tmp_path / "c.json"
    assert main(["-q", "synthesize", "--out", str(out)]) == 0
    assert counted == {"validate": 1, "serialise": 1}
    art = held["art"]
    assert isinstance(art, pwapv_contract.Artifact) and art.target_mode == mode
    # the re-check's outcome is part of the one validated artifact, and of the file
    assert art["certificate"]["margin"] == art["certificate"]["margin"]  # not NaN
    assert "recheck_time_s" in art["certificate"] and art["certificate"]["checks"]
    back = pwapv_contract.load_artifact(out)
    assert back.integrity_status == "intact"
    assert json.loads(out.read_text())["certificate"]["certified"] == art.certified
    np.testing.assert_array_equal(back["decision"]["Y"]["c0"], art["decision"]["Y"]["c0"])


def test_an_artifact_given_again_is_not_validated_again(counted):
    art = pwapv_contract.load_artifact(_demo_path())
    assert counted["validate"] == 1
    again = pwapv_contract.Artifact(art)
    assert counted["validate"] == 1 and again == art
    # a plain dict is validated (and a plain validated dict comes back, mutable)
    plain = pwapv_contract.validate_artifact(art)
    assert counted["validate"] == 2 and type(plain) is dict
    plain["decision"]["Q"]["c0"][0, 0] = 0.0  # a copy: the artifact is unchanged
    assert art["decision"]["Q"]["c0"][0, 0] != 0.0


def test_controller_rules_still_apply_to_an_artifact_given_again():
    draft = pwapv_contract.load_artifact(_demo_path()).to_dict()
    draft["parameters"]["alpha"] = 5.0  # outside ALPHA_RANGE: not a controller
    recorded = pwapv_contract.Artifact(draft)  # a record may hold it
    with pytest.raises(pwapv_contract.ArtifactError, match=r"parameters\.alpha"):
        pwapv_contract.Artifact(recorded, controller=True)


def test_failed_bounds_are_a_recorded_outcome(monkeypatch, tmp_path):
    # Problem 3.2 failing leaves NaN bounds; the synthesis records that (it never raises),
    # and the record is saved and read back like any unsolved artifact.
    from synthesis import _bounds
    from synthesis._solve import SolveRecord

    def failing(model, poly_order, solver="CLARABEL"):
        n, M = 3, model.M
        rec = SolveRecord(solver, "solver_error: injected", None, 0.0,
                          [(solver, "solver_error: injected")])
        nan = np.nan
        return (np.full((M, n, n), nan), np.full((M, n, n), nan),
                np.full((M, poly_order + 1, n), nan), rec)

    monkeypatch.setattr(_bounds, "solve_bounds", failing)
    art = synthesis.synthesize(synthesis.preset("thesis").replace(grid_points=5))
    assert not art.solved and "problem 3.2 failed" in art["certificate"]["status"]
    back = pwapv_contract.load_artifact(art.save(tmp_path / "f.json"))
    assert np.all(np.isnan(back["uncertainty"]["W_A"])) and not back.solved
    # a solved artifact still needs finite bounds
    draft = back.to_dict()
    draft["certificate"]["solved"] = True
    with pytest.raises(pwapv_contract.ArtifactError, match=r"uncertainty\.W_A.*finite"):
        pwapv_contract.Artifact(draft)


def _demo_path():
    from pathlib import Path

    return Path(__file__).parent / "data" / "jax_demo_controller.json"
