"""The example configs ship as package data: `pwapv example list | write`, and every example
loads through its own schema.

The per-kind checks of the sweep configs (size limits) are those of tests/test_experiments.py;
this file covers every example, of every kind, as `pwapv example write` puts it in a folder.
"""

from pathlib import Path

import pytest

import pwapv
import pwapv.cli as cli
import synthesis
from pwapv._examples import DESCRIPTIONS, example_names, write_example
from pwapv._robustness import load_study
from pwapv._tune import load_tune_config
from pwapv_contract._io import parse_text


FOLDER = Path(__file__).resolve().parents[1] / "pwapv" / "examples"
FILES = sorted(p.stem for p in FOLDER.glob("*.toml"))


def _kind(name: str) -> str:
    data = parse_text((FOLDER / f"{name}.toml").read_text(), name, fmt="toml")
    if "axis" in data:
        return "robustness"
    if "objective" in data or "search" in data:
        return "tune"
    if "simulation" in data or "initial_conditions" in data:
        return "sweep"
    return "synthesis"


def test_every_shipped_file_is_listed_with_a_description(capsys):
    assert example_names() == tuple(FILES) and len(FILES) >= 17
    assert set(DESCRIPTIONS) == set(FILES)
    assert cli.main(["example", "list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == FILES
    assert all(len(line.split(None, 1)[1]) > 10 for line in lines)


def test_the_kinds_are_those_the_names_say():
    kinds = {name: _kind(name) for name in FILES}
    assert {n for n, k in kinds.items() if k == "robustness"} == {
        n for n in FILES if n.startswith("robustness") and n != "robustness-base"}
    assert {n for n, k in kinds.items() if k == "tune"} == {"tune", "tune-vt"}
    assert {n for n, k in kinds.items() if k == "synthesis"} == {"thesis", "thesis-vt", "robust",
                                                                   "thesis-vt-integral"}


@pytest.mark.parametrize("name", FILES)
def test_every_example_written_out_loads_through_its_schema(name, tmp_path, capsys):
    assert cli.main(["example", "write", name, str(tmp_path)]) == 0
    path = tmp_path / f"{name}.toml"
    assert path.read_text() == (FOLDER / f"{name}.toml").read_text()
    assert f"wrote {path}" in capsys.readouterr().out
    kind = _kind(name)
    if kind == "sweep":
        cfg = pwapv.load_sweep_config(path)
        cfg.check_size()
        assert cfg.n_pairs >= 1
    elif kind == "robustness":  # its base, by relative path, written beside it
        study = load_study(path)
        assert study.axes and all(len(a.levels) >= 2 for a in study.axes)
    elif kind == "tune":
        assert load_tune_config(path).base_preset is not None
    else:
        assert synthesis.load_config(path).lmi.alpha > 0


def test_write_brings_the_base_sweep_a_study_names(tmp_path, capsys):
    assert 'base = "robustness-base.toml"' in (FOLDER / "robustness-plant.toml").read_text()
    written = write_example("robustness-plant", tmp_path)
    assert [p.name for p in written] == ["robustness-plant.toml", "robustness-base.toml"]
    # a second study beside it reuses the identical base and writes only itself
    assert [p.name for p in write_example("robustness", tmp_path)] == ["robustness.toml"]
    # an edited base is not overwritten without --force
    (tmp_path / "robustness-base.toml").write_text("# mine\n")
    assert cli.main(["example", "write", "robustness-plant2", str(tmp_path)]) == 2
    assert "robustness-base.toml' exists; pass --force" in capsys.readouterr().err
    assert not (tmp_path / "robustness-plant2.toml").exists()  # checked before any write


def test_write_refuses_to_overwrite_without_force(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["example", "write", "sweep-vt"]) == 0  # DIR defaults to "."
    (tmp_path / "sweep-vt.toml").write_text("# edited\n")
    assert cli.main(["example", "write", "sweep-vt.toml"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "exists; pass --force" in err
    assert (tmp_path / "sweep-vt.toml").read_text() == "# edited\n"
    assert cli.main(["example", "write", "sweep-vt", "--force"]) == 0
    assert (tmp_path / "sweep-vt.toml").read_text() == (FOLDER / "sweep-vt.toml").read_text()


def test_an_unknown_name_or_folder_is_one_line_exit_2(tmp_path, capsys):
    assert cli.main(["example", "write", "swep", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith("pwapv example: error: example 'swep' is unknown; allowed: robust, ")
    assert "sweep-vt, " in err
    assert cli.main(["example", "write", "sweep", str(tmp_path / "no")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", ["synthesize", "sweep", "robustness", "tune"])
def test_the_config_commands_point_to_the_examples(command, capsys):
    assert cli.main([command, "--help"]) == 0
    assert "pwapv example list" in " ".join(capsys.readouterr().out.split())
