"""Configuration: every bad value gets an error naming the key, the value and the rule."""

import dataclasses
import math
import re
from pathlib import Path

import pytest

import synthesis
from pwapv.cli import main
from pwapv_contract import ABSENT, ConfigInputError, InputError, REQUIRED, Schema


ROOT = Path(__file__).resolve().parents[1]


PI = math.pi
GOOD_EDGES = [-PI, -PI / 2, -PI / 4, PI / 4, PI / 2, PI]


def write(tmp_path, text):
    p = tmp_path / "cfg.toml"
    p.write_text(text)
    return p


def test_thesis_file_equals_preset():
    cfg = synthesis.load_config(ROOT / "pwapv" / "examples" / "thesis.toml")
    assert cfg == synthesis.preset("thesis")
    assert cfg.vehicle.half_track == 0.10


def test_robust_file_equals_recommended_preset():
    cfg = synthesis.load_config(ROOT / "pwapv" / "examples" / "robust.toml")
    assert cfg == synthesis.preset("thesis-robust")


def test_vt_file_equals_preset():
    cfg = synthesis.load_config(ROOT / "pwapv" / "examples" / "thesis-vt.toml")
    assert cfg == synthesis.preset("thesis-vt")
    assert cfg.target.mode == "soeanto" and cfg.target.k1 == 0.1 and cfg.lmi.alpha == 0.02
    assert cfg.region.box_theta < PI and cfg.lmi.grid_points % 2 == 1  # the grid holds c = 0


def test_vt_integral_file_equals_preset():
    cfg = synthesis.load_config(ROOT / "pwapv" / "examples" / "thesis-vt-integral.toml")
    assert cfg == synthesis.preset("thesis-vt-integral")
    assert cfg.integral.enabled and cfg.integral.box == 30.0 and cfg.target.mode == "soeanto"
    assert not synthesis.preset("thesis-vt").integral.enabled
    # without integral action the recorded config has no [integral] section, as before
    assert "integral" not in synthesis.preset("thesis-vt").to_dict()
    assert cfg.to_dict()["integral"] == {"enabled": True, "box": 30.0}
    assert synthesis.config_from_dict(cfg.to_dict()) == cfg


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
    ({"path": {"curvature_rate_max": -1.0}},
     r"path\.curvature_rate_max' = -1\.0: must be in \[0, 10000\] 1/\(m s\)"),
    ({"path": {"speed": 0.0}}, r"path\.speed' = 0\.0: must be in \[0\.0001, 100\] m/s"),
    ({"lmi": {"mu": 0.0}}, r"lmi\.mu\[0\]' = 0\.0: must be a number in \[-1e6, 0\)"),
    ({"lmi": {"mu": [-1.0, -1.0, 5.0, -1.0, -1.0]}},
     r"lmi\.mu\[2\]' = 5\.0: must be a number in \[-1e6, 0\)"),
    ({"lmi": {"mu": [-1.0, -1.0]}}, r"lmi\.mu.*list of 5"),
    ({"lmi": {"eps": [1.0, 1.0, 1.0, 1.0, 1.0]}}, r"lmi\.eps.*6 numbers"),
    ({"lmi": {"eps": [1.0, 1.0, 0.0, 1.0, 1.0, 1.0]}},
     r"lmi\.eps\[2\]' = 0\.0: must be a number in \[1e-12, 1e12\]"),
    ({"lmi": {"eps": [1.0, 1.0, 1.0, -2.0, 1.0, 1.0]}}, r"lmi\.eps\[3\]' = -2\.0"),
    ({"lmi": {"Y_lim": [20.0, 20.0]}}, r"lmi\.Y_lim.*3 numbers"),
    ({"lmi": {"alpha": -0.1}}, r"lmi\.alpha' = -0\.1"),
    ({"lmi": {"formulation": "magic"}}, r"lmi\.formulation' = 'magic'.*thesis, two-sided, robust"),
    ({"lmi": {"grid_points": 1}}, r"lmi\.grid_points' = 1"),
    ({"lmi": {"dense_factor": 3}}, r"lmi\.dense_factor' = 3: must be an integer >= 10"),
    ({"lmi": {"solver": "MOSEK"}}, r"lmi\.solver' = 'MOSEK'"),
    ({"lmi": {"k_lim": 0}}, r"lmi\.k_lim' = 0: must be a number in \(0, 1e6\]"),
    ({"approximation": {"samples": 5}}, r"approximation\.samples' = 5"),
    ({"approximation": {"check_factor": 5}}, r"approximation\.check_factor' = 5.*>= 20"),
    ({"approximation": {"method": "spline"}}, r"approximation\.method' = 'spline'"),
    ({"approximation": {"method": "thesis-table"}, "partition": {"edges": [-PI, -1.0, 1.0, PI]}},
     r"approximation\.method.*only valid for the thesis partition"),
    ({"vehicle": {"mass": -6.0}}, r"vehicle\.mass' = -6\.0: must be in \[0\.01, 10000\] kg"),
    ({"vehicle": {"mass": "heavy"}}, r"vehicle\.mass' = 'heavy': must be a finite number"),
    ({"motor": {"L_a": 0.0}}, r"motor\.L_a' = 0\.0: must be in \[1e-09, 10\] H"),
    ({"lmi": {"colour": 1}}, r"config key 'lmi\.colour' is unknown"),
    ({"target": {"mode": "moving"}}, r"target\.mode' = 'moving': allowed: fixed, soeanto, lmi"),
    ({"target": {"mode": "soeanto", "k1": 0.0}}, r"target\.k1' = 0\.0: must be > 0 for mode"),
    ({"target": {"mode": "lmi", "v_max": 0.0}}, r"target\.v_max' = 0\.0: must be > 0"),
    ({"target": {"k1": -1.0}}, r"target\.k1' = -1\.0: must be a number in \[0, 100\] 1/s"),
    ({"target": {"curvature_slope_max": "x"}}, r"target\.curvature_slope_max' = 'x'"),
    ({"region": {"box_theta": 3.2}}, r"region\.box_theta' = 3\.2: must be < pi"),
    ({"region": {"box_s1": 0.0}}, r"region\.box_s1' = 0\.0: must be a number in \(0, 1000\] m"),
    ({"region": {"tradeoff": "both"}}, r"region\.tradeoff' = 'both': allowed: region-first"),
    ({"region": {"relax": 1.5}}, r"region\.relax' = 1\.5: must be a number in \(0, 1\]"),
    ({"region": {"contains": [[1.0, 2.0]]}}, r"region\.contains.*list of \[theta, s1, y1\]"),
    ({"region": {"contains": [[0.0, 3.0, 0.0]]}}, r"region\.contains\[0\]' = \[0\.0, 3\.0"),
    ({"region": {"sample_points": 10}}, r"region\.sample_points' = 10: must be an integer"),
    ({"region": {"ellipsoid_multiplier": -1.0}}, r"region\.ellipsoid_multiplier' = -1\.0"),
    ({"lmx": {}}, r"config section '\[lmx\]' is unknown"),
    # sane physical ranges (issue 12): each names its own key, not one it overflows into
    ({"vehicle": {"mass": 1e308}}, r"vehicle\.mass' = 1e\+308: must be in \[0\.01, 10000\] kg"),
    ({"vehicle": {"inertia": 1e9}},
     r"vehicle\.inertia' = 1000000000\.0: must be in \[1e-06, 100000\]"),
    ({"vehicle": {"half_track": 50.0}},
     r"vehicle\.half_track' = 50\.0: must be in \[0\.001, 10\] m"),
    ({"vehicle": {"wheel_radius": 1e-320}}, r"vehicle\.wheel_radius' = 1e-320"),
    ({"motor": {"K_m": 1e200}}, r"motor\.K_m' = 1e\+200: must be in \[1e-06, 100\] N m/A"),
    ({"motor": {"R_a": -1.0}}, r"motor\.R_a' = -1\.0: must be in \[0, 1000\] ohm"),
    ({"path": {"speed": 1e300}}, r"path\.speed' = 1e\+300: must be in \[0\.0001, 100\] m/s"),
    ({"path": {"curvature_max": 1e9}}, r"path\.curvature_max' = 1000000000\.0: must be in \[-1000"),
    ({"path": {"curvature_rate_max": 1e30}}, r"path\.curvature_rate_max' = 1e\+30"),
    # size caps: refused before anything is allocated
    ({"approximation": {"samples": 10**12}},
     r"approximation\.samples' = 1000000000000: must be an integer in \[10, 1,000,000\]"),
    ({"approximation": {"poly_order": 10**6}}, r"poly_order' = 1000000: .*\[0, 16\]"),
    ({"approximation": {"check_factor": 10**9}}, r"check_factor' = 1000000000: .*\[20, 1,000\]"),
    ({"lmi": {"grid_points": 10**9}}, r"lmi\.grid_points' = 1000000000: .*\[2, 10,000\]"),
    ({"lmi": {"dense_factor": 10**7}}, r"lmi\.dense_factor' = 10000000: .*\[10, 1,000\]"),
    ({"region": {"sample_points": 10**12}}, r"region\.sample_points' = 1000000000000"),
    ({"region": {"iterations": 10**6}}, r"region\.iterations' = 1000000: .*\[1, 100\]"),
    ({"approximation": {"samples": 1e12}},
     r"approximation\.samples' = 1000000000000\.0: must be an integer"),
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


def test_physical_ranges_hold_the_thesis_values():
    # the ranges refuse typos, not the thesis robot: its every value lies inside
    cfg = synthesis.preset("thesis").to_dict()
    for key, (low, high, _unit) in synthesis.PHYSICAL_RANGES.items():
        section, name = key.split(".")
        assert low <= cfg[section][name] <= high, key


def test_memory_estimate_grows_with_the_sizes_and_refuses_above_the_limit():
    base = synthesis.preset("thesis")
    est = synthesis.memory_estimate(base)
    # linear in samples (problem 3.2 holds one pair of LMIs per sample)
    big = synthesis.memory_estimate(base.replace(samples=2000))
    assert big["approximation.samples"] == pytest.approx(10 * est["approximation.samples"])
    # grid points times regions
    assert synthesis.memory_estimate(base.replace(grid_points=40))["lmi.grid_points"] == \
        pytest.approx(2 * est["lmi.grid_points"])
    synthesis.check_size(base)  # the thesis needs well under the default 8 GB
    assert sum(est.values()) < 0.2e9
    with pytest.raises(synthesis.ConfigError, match=r"approximation\.samples' = 100000 needs "
                       r"about 20\.\d GB of memory, above the limit of 8 GB \(--max-memory\)"):
        synthesis.check_size(base.replace(samples=100_000))
    with pytest.raises(synthesis.ConfigError, match=r"above the limit of 0\.01 GB"):
        synthesis.check_size(base, max_memory_gb=0.01)
    synthesis.check_size(base.replace(samples=100_000), max_memory_gb=30.0)  # configurable


# ---- one config mechanism (issue 10): each error form, for each of the three config kinds --
def _kinds():
    from pwapv import _sweep_config, _tune

    sweep_doc = {"initial_conditions": {"theta": [-1.0, 1.0], "s1": [-0.1, 0.1],
                                        "y1": [-0.1, 0.1],
                                        "counts": {"theta": 1, "s1": 1, "y1": 1}}}
    return {  # kind: (build from parsed TOML, its schema, its error class, a valid document)
        "synthesis": (synthesis.config_from_dict, synthesis.CONFIG_SCHEMA,
                      synthesis.ConfigError, {}),
        "sweep": (_sweep_config.SweepConfig.from_dict, _sweep_config.SCHEMA,
                  _sweep_config.SweepInputError,
                  sweep_doc),
        "tune": (_tune.tune_config_from_dict, _tune.SCHEMA, _tune.TuneConfigError, {}),
    }


def _with(doc, section, key, value):
    out = {s: dict(keys) for s, keys in doc.items()}
    out.setdefault(section, {})[key] = value
    return out


# kind, section, key, bad value, the rule the message must state after the value
FORMS = {
    "wrong type": [("synthesis", "lmi", "alpha", "x", "must be a finite number"),
                   ("sweep", "simulation", "dt", "x", "must be a finite number"),
                   ("tune", "objective", "dt", "x", "must be a finite number"),
                   ("synthesis", "approximation", "inflate", 1, "must be true or false"),
                   ("sweep", "simulation", "chunk_size", 5.0, "must be an integer"),
                   ("tune", "heldout", "sets", True, "must be an integer")],
    "out of range": [("synthesis", "vehicle", "mass", 1e308,
                      r"must be in [0.01, 10000] kg (a physical range"),
                     ("sweep", "profiles", "n_pieces", 10**6, "must be an integer in [1, 1000]"),
                     ("tune", "heldout", "sets", 10**6, "must be <= 1,000"),
                     ("synthesis", "lmi", "solver", "MOSEK", "allowed: CLARABEL, SCS"),
                     ("sweep", "simulation", "level", "wheel",
                      "allowed: kinematic, dynamic, actuator"),
                     ("tune", "objective", "level", "wheel",
                      "allowed: kinematic, dynamic, actuator")],
}
CASES = [(form, *case) for form, cases in FORMS.items() for case in cases]


@pytest.mark.parametrize("form,kind,section,key,value,rule", CASES,
                         ids=[f"{c[0]}-{c[1]}-{c[3]}" for c in CASES])
def test_one_error_form_for_a_bad_value(form, kind, section, key, value, rule):
    build, schema, error, doc = _kinds()[kind]
    build(doc)  # the document itself is valid
    expected = f"{schema.what} key '{section}.{key}' = {value!r}: {rule}"
    with pytest.raises(error) as info:
        build(_with(doc, section, key, value))
    assert str(info.value).startswith(expected), (str(info.value), expected)
    assert isinstance(info.value, InputError) and isinstance(info.value, ConfigInputError)


UNKNOWN = [("synthesis", "lmi", "alpah", "alpha"), ("sweep", "simulation", "dtt", "dt"),
           ("tune", "search", "alpah", "alpha")]


@pytest.mark.parametrize("kind,section,key,close", UNKNOWN, ids=[u[0] for u in UNKNOWN])
def test_one_error_form_for_an_unknown_key_and_section(kind, section, key, close):
    build, schema, error, doc = _kinds()[kind]
    allowed = ", ".join(schema.sections[section])
    with pytest.raises(error) as info:
        build(_with(doc, section, key, 1))
    assert str(info.value) == (f"{schema.what} key '{section}.{key}' is unknown; did you mean "
                               f"'{close}'? allowed: {allowed}")
    with pytest.raises(error, match=re.escape(
            f"{schema.what} section '[{section}s]' is unknown; did you mean '[{section}]'?")):
        build({**doc, f"{section}s": {}})
    with pytest.raises(error, match=re.escape(
            f"{schema.what} section '[{section}]' must be a table, found 3")):
        build({**doc, section: 3})


@pytest.mark.parametrize("kind", ["synthesis", "sweep", "tune"])
def test_one_error_form_for_a_missing_required_key(kind):
    build, schema, error, doc = _kinds()[kind]
    if kind == "sweep":  # the sweep's initial-condition box is required
        doc = {"initial_conditions": {k: v for k, v in doc["initial_conditions"].items()
                                      if k != "s1"}}
        with pytest.raises(error, match=re.escape(
                "sweep config key 'initial_conditions.s1' is required")):
            build(doc)
        return
    # every synthesis and tune key has a default (an empty file is the default config); the
    # same schema with one key made required refuses a file without it
    assert not any(k.default is REQUIRED for keys in schema.sections.values()
                   for k in keys.values())
    section, (key, k) = next(iter(schema.sections.items()))[0], next(iter(
        next(iter(schema.sections.values())).items()))
    strict = Schema(schema.what, {**schema.sections, section: {
        **schema.sections[section], key: dataclasses.replace(k, default=REQUIRED)}},
        schema.error)
    with pytest.raises(error, match=re.escape(
            f"{schema.what} key '{section}.{key}' is required")):
        strict.parse(doc)
    assert strict.parse({section: {key: k.default}})[section][key] == k.default


@pytest.mark.parametrize("kind", ["synthesis", "sweep", "tune"])
def test_the_defaults_are_the_results_own(kind):
    """The schema's defaults are those of the result an empty (or minimal) file gives."""
    build, schema, _, doc = _kinds()[kind]
    cfg = build(doc)
    for section, keys in schema.sections.items():
        for name, k in keys.items():
            if kind == "synthesis":
                got = getattr(getattr(cfg, section), name)
            elif kind == "sweep":
                got = getattr(cfg, section).get(name, ABSENT)
            else:
                got = cfg
                for part in (k.field or name).split("."):
                    got = getattr(got, part)
            if kind == "sweep" and name in doc.get(section, {}):
                continue
            assert got == k.default, (section, name)
