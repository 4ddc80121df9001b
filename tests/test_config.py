"""Configuration: every bad value gets an error naming the key, the value and the rule."""

import math
from pathlib import Path

import pytest

import synthesis
from pwapv.cli import main


ROOT = Path(__file__).resolve().parents[1]


PI = math.pi
GOOD_EDGES = [-PI, -PI / 2, -PI / 4, PI / 4, PI / 2, PI]


def write(tmp_path, text):
    p = tmp_path / "cfg.toml"
    p.write_text(text)
    return p


def test_thesis_file_equals_preset():
    cfg = synthesis.load_config(ROOT / "experiments" / "thesis.toml")
    assert cfg == synthesis.preset("thesis")
    assert cfg.vehicle.half_track == 0.10


def test_robust_file_equals_recommended_preset():
    cfg = synthesis.load_config(ROOT / "experiments" / "robust.toml")
    assert cfg == synthesis.preset("thesis-robust")


def test_vt_file_equals_preset():
    cfg = synthesis.load_config(ROOT / "experiments" / "thesis-vt.toml")
    assert cfg == synthesis.preset("thesis-vt")
    assert cfg.target.mode == "soeanto" and cfg.target.k1 == 0.1 and cfg.lmi.alpha == 0.02
    assert cfg.region.box_theta < PI and cfg.lmi.grid_points % 2 == 1  # the grid holds c = 0


def test_fixed_target_is_the_default_and_thesis_is_unchanged():
    assert synthesis.preset("thesis").target.mode == "fixed"
    assert synthesis.preset("thesis-robust").target.mode == "fixed"
    cfg = synthesis.preset("thesis")
    assert synthesis.config_from_dict(cfg.to_dict()) == cfg  # nested lists round-trip too


def test_scalar_mu_is_broadcast_to_regions():
    cfg = synthesis.config_from_dict({"partition": {"edges": list(
        [-PI, -2.0, -1.0, 0.5, 1.5, 2.5, PI])}, "lmi": {"mu": -7.0}})
    assert cfg.lmi.mu == (-7.0,) * 6
    cfg = synthesis.config_from_dict({"partition": {"edges": [-PI, -1.0, 1.0, PI]}})
    assert cfg.lmi.mu == (-100.0,) * 3


BAD = [
    ({"partition": {"edges": [-PI, PI / 4, -PI / 4, PI]}}, r"edges.*strictly increasing"),
    ({"partition": {"edges": [-3.0, -1.0, 1.0, PI]}}, r"partition\.edges.*cover \[-pi, pi\]"),
    ({"partition": {"edges": [-PI, -1.0, 1.0, 3.0]}}, r"partition\.edges.*cover"),
    ({"partition": {"edges": [-PI, 0.0, 1.0, PI]}}, r"edges.*0 must lie strictly inside"),
    ({"path": {"curvature_min": 1.0, "curvature_max": 1.0}}, r"path\.curvature_min.*must be <"),
    ({"path": {"curvature_min": 2.0}}, r"path\.curvature_min' = 2\.0"),
    ({"path": {"curvature_rate_max": -1.0}}, r"path\.curvature_rate_max' = -1\.0: must be >= 0"),
    ({"path": {"speed": 0.0}}, r"path\.speed' = 0\.0: must be > 0"),
    ({"lmi": {"mu": 0.0}}, r"lmi\.mu\[0\]' = 0\.0: must be < 0"),
    ({"lmi": {"mu": [-1.0, -1.0, 5.0, -1.0, -1.0]}}, r"lmi\.mu\[2\]' = 5\.0: must be < 0"),
    ({"lmi": {"mu": [-1.0, -1.0]}}, r"lmi\.mu.*list of 5"),
    ({"lmi": {"eps": [1.0, 1.0, 1.0, 1.0, 1.0]}}, r"lmi\.eps.*6 numbers"),
    ({"lmi": {"eps": [1.0, 1.0, 0.0, 1.0, 1.0, 1.0]}}, r"lmi\.eps\[2\]' = 0\.0: must be > 0"),
    ({"lmi": {"eps": [1.0, 1.0, 1.0, -2.0, 1.0, 1.0]}}, r"lmi\.eps\[3\]' = -2\.0"),
    ({"lmi": {"Y_lim": [20.0, 20.0]}}, r"lmi\.Y_lim.*3 numbers"),
    ({"lmi": {"alpha": -0.1}}, r"lmi\.alpha' = -0\.1"),
    ({"lmi": {"formulation": "magic"}}, r"lmi\.formulation' = 'magic'.*thesis, two-sided, robust"),
    ({"lmi": {"grid_points": 1}}, r"lmi\.grid_points' = 1"),
    ({"lmi": {"dense_factor": 3}}, r"lmi\.dense_factor' = 3: must be an integer >= 10"),
    ({"lmi": {"solver": "MOSEK"}}, r"lmi\.solver' = 'MOSEK'"),
    ({"lmi": {"k_lim": 0}}, r"lmi\.k_lim' = 0: must be > 0"),
    ({"approximation": {"samples": 5}}, r"approximation\.samples' = 5"),
    ({"approximation": {"check_factor": 5}}, r"approximation\.check_factor' = 5.*>= 20"),
    ({"approximation": {"method": "spline"}}, r"approximation\.method' = 'spline'"),
    ({"approximation": {"method": "thesis-table"}, "partition": {"edges": [-PI, -1.0, 1.0, PI]}},
     r"approximation\.method.*only valid for the thesis partition"),
    ({"vehicle": {"mass": -6.0}}, r"vehicle\.mass' = -6\.0: must be > 0"),
    ({"vehicle": {"mass": "heavy"}}, r"vehicle\.mass' = 'heavy': must be a finite number"),
    ({"motor": {"L_a": 0.0}}, r"motor\.L_a' = 0\.0: must be > 0"),
    ({"lmi": {"colour": 1}}, r"config key 'lmi\.colour' is unknown"),
    ({"target": {"mode": "moving"}}, r"target\.mode' = 'moving': allowed: fixed, soeanto, lmi"),
    ({"target": {"mode": "soeanto", "k1": 0.0}}, r"target\.k1' = 0\.0: must be > 0 for mode"),
    ({"target": {"mode": "lmi", "v_max": 0.0}}, r"target\.v_max' = 0\.0: must be > 0"),
    ({"target": {"k1": -1.0}}, r"target\.k1' = -1\.0: must be a number >= 0"),
    ({"target": {"curvature_slope_max": "x"}}, r"target\.curvature_slope_max' = 'x'"),
    ({"region": {"box_theta": 3.2}}, r"region\.box_theta' = 3\.2: must be < pi"),
    ({"region": {"box_s1": 0.0}}, r"region\.box_s1' = 0\.0: must be a number > 0"),
    ({"region": {"tradeoff": "both"}}, r"region\.tradeoff' = 'both': allowed: region-first"),
    ({"region": {"relax": 1.5}}, r"region\.relax' = 1\.5: must be in \(0, 1\]"),
    ({"region": {"contains": [[1.0, 2.0]]}}, r"region\.contains.*list of \[theta, s1, y1\]"),
    ({"region": {"contains": [[0.0, 3.0, 0.0]]}}, r"region\.contains\[0\]' = \[0\.0, 3\.0"),
    ({"region": {"sample_points": 10}}, r"region\.sample_points' = 10: must be an integer"),
    ({"region": {"ellipsoid_multiplier": -1.0}}, r"region\.ellipsoid_multiplier' = -1\.0"),
    ({"lmx": {}}, r"config section '\[lmx\]' is unknown"),
]


@pytest.mark.parametrize("data,match", BAD, ids=[m for _, m in BAD])
def test_bad_config_values(data, match):
    with pytest.raises(synthesis.ConfigError, match=match):
        synthesis.config_from_dict(data)


def test_bad_toml_file_and_cli_exit(tmp_path, capsys):
    p = write(tmp_path, "[lmi]\nalpha = = 1\n")
    with pytest.raises(synthesis.ConfigError, match="not valid TOML"):
        synthesis.load_config(p)
    p = write(tmp_path, "[lmi]\neps = [1.0, 2.0]\n")
    out = tmp_path / "c.json"
    assert main(["synthesize", str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "lmi.eps" in err and "6 numbers" in err and "Traceback" not in err
    assert not out.exists()


def test_unknown_preset_and_missing_file(tmp_path, capsys):
    assert main(["synthesize", "--preset", "nope", "--out", str(tmp_path / "c.json")]) == 2
    assert "preset 'nope' is unknown" in capsys.readouterr().err
    assert main(["synthesize", str(tmp_path / "none.toml"), "--out", str(tmp_path / "c.json")]) == 2
    assert "cannot read config" in capsys.readouterr().err


def test_replace_rejects_unknown_keys():
    with pytest.raises(synthesis.ConfigError, match="'gain' is unknown"):
        synthesis.preset("thesis").replace(gain=1.0)
