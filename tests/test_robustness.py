"""`pwapv robustness`: the study command, its files, its summary logic, resume and errors."""

import dataclasses
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import pwapv
from pwapv import _sweep_run, cli
from pwapv._robustness import (
    Axis,
    Cell,
    interval_verdict,
    kept_through,
    load_study,
    render_report,
    StudyResult,
    summarize,
    summary_table,
)
from pwapv_contract import load_artifact


DATA = Path(__file__).parent / "data"
ROBUST = str(DATA / "thesis_robust_controller.json")


def _toml(value) -> str:
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + " }"
    return json.dumps(value)


def write_study(folder: Path, base: dict, axes: list[dict], name="study.toml") -> Path:
    """A robustness TOML with the base sweep inline ([base.section] tables)."""
    lines = []
    for section, table in base.items():
        lines.append(f"[base.{section}]")
        lines += [f"{k} = {_toml(v)}" for k, v in table.items()]
    for axis in axes:
        lines.append("[[axis]]")
        lines += [f"{k} = {_toml(v)}" for k, v in axis.items()]
    path = folder / name
    path.write_text("\n".join(lines) + "\n")
    return path


# 2 initial conditions x 2 constant-curvature profiles, 3 s: a few seconds per sweep
TINY_IC = {"sampling": "grid", "theta": [-2.5, 1.0], "s1": [0.0, 0.0], "y1": [0.3, 0.3],
           "counts": {"theta": 2, "s1": 1, "y1": 1}}
TINY_PROFILES = {"kind": "constant", "curvatures": [0.0, 0.5]}
# RK4 at its stable step for the clip (its compile is smaller than exp-motor's, which the
# real study uses and test_baseline.py / test_integrate.py check against stiff references)
ACTUATOR = {"simulation": {"level": "actuator", "t_final": 0.5, "dt": 2.5e-4,
                           "dt_save": 0.05, "k_vel": 1.0, "k_torque": 1.0, "chunk_size": 4,
                           "sharding": "none"},
            "convergence": {"window": 0.1, "include_s1": False, "pos_tol": 0.5,
                            "theta_tol": 1.0},
            "initial_conditions": TINY_IC, "profiles": TINY_PROFILES}
KINEMATIC = {"simulation": {"level": "kinematic", "t_final": 4.0, "dt": 0.05, "dt_save": 0.5,
                            "chunk_size": 2, "sharding": "none"},
             "convergence": {"window": 1.0, "include_s1": False},
             "initial_conditions": TINY_IC, "profiles": TINY_PROFILES}


@pytest.mark.slow
def test_tiny_saturation_study_writes_files_report_and_figures(tmp_path, capsys):
    """Two saturation levels at the actuator level: one file per level, the figure and
    report.md; each file's clip holds and the 3 V clip is reached.
    (The baseline's saturated run is checked against a stiff reference in test_baseline.py,
    and it runs in the study in the kinematic test below: each actuator compile costs.)"""
    cfg = write_study(tmp_path, ACTUATOR, [{"name": "sat", "key": "simulation.saturation",
                                            "levels": [20.0, 3.0]}])
    out = tmp_path / "study"
    assert cli.main(["robustness", str(cfg), "--controller", ROBUST, "--out", str(out)]) == 0
    assert "2 sweeps ran, 0 resumed, 0 finished before" in capsys.readouterr().out
    files = sorted(p.name for p in out.glob("*.nc"))
    assert files == ["thesis_robust_controller__sat=20.nc", "thesis_robust_controller__sat=3.nc"]
    assert (out / "fig_sat.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    assert "![sat](fig_sat.png)" in report and "| controller | axis (key) |" in report
    for name in files:
        ds = pwapv.open_sweep(out / name, complete=True)
        limit = json.loads(ds.attrs["config"])["simulation"]["saturation"]
        # the applied voltages obey each level's clip, and the 3 V clip is reached
        assert np.nanmax(ds["peak_V"].values) <= limit + 1e-9
        assert (np.nanmax(ds["saturation_time"].values) > 0) == (limit == 3.0)
        conv = ds["converged"].values == 1
        # the report's row holds this file's own fraction, counted here from the file
        assert f"| {limit:g} | thesis_robust_controller | {conv.mean():.3f} [" in report


def _cells(fractions: dict[str, list[float]], axis: Axis) -> StudyResult:
    cells = tuple(Cell(axis.name, k, axis.level_text(k), c, f"{c}.nc", f, max(f - 0.1, 0),
                       min(f + 0.1, 1), "hand-made", 100, 0, 10.0, 5.0, 9.0, 0.5)
                  for c, fr in fractions.items() for k, f in enumerate(fr))
    return StudyResult((axis,), tuple(fractions), cells, 0.9)


def test_summary_against_hand_computed_fractions():
    axis = Axis("sat", "simulation.saturation", ("off", 20.0, 12.0, 8.0))
    # nominal 0.5: a level keeps when its fraction >= 0.45 (exactly 0.45 keeps)
    result = summarize(_cells({"a": [0.5, 0.45, 0.449, 0.5],   # breaks at 12 (recovers at 8)
                               "b": [0.8, 0.9, 0.75, 0.73],    # every level >= 0.72
                               "c": [1.0, 0.5, 0.99, 1.0],     # already 20 V is below
                               "d": [0.0, 0.0, 0.0, 0.0]},     # nothing converges nominally
                              axis))
    got = {k.controller: (k.through, k.breaks, k.nominal) for k in result.kept}
    assert got == {"a": ("20", "12", 0.5), "b": ("all levels", None, 0.8),
                   "c": ("none", "20", 1.0), "d": ("undefined", None, 0.0)}
    table = summary_table(result)
    assert "| a | sat (simulation.saturation) | 0.500 | 20 | 12 |" in table
    assert "| b | sat (simulation.saturation) | 0.800 | all levels | — |" in table
    assert "| c | sat (simulation.saturation) | 1.000 | none | 20 |" in table
    report = render_report(result, {"sat": "fig_sat.png"}, "hand-made")
    assert "| 12 | a | 0.449 [0.349, 0.549] | 0.90 |" in report  # 0.449 / 0.5 = 0.898
    # another threshold moves the breakdown: at 0.95, b breaks at 12 V (0.75 < 0.76)
    assert kept_through(axis, [0.8, 0.9, 0.75, 0.73], 0.95) == ("20", "12")


def test_interval_rule_against_hand_computed_intervals():
    axis = Axis("sat", "simulation.saturation", ("off", 20.0, 12.0, 8.0))
    # (fraction, low, high) per level, nominal first; threshold 0.9
    given = {
        # nominal [0.7, 0.9]: keeps needs low >= 0.81, below needs high < 0.63
        "a": [(0.8, 0.7, 0.9), (0.88, 0.82, 0.95), (0.6, 0.5, 0.7), (0.45, 0.3, 0.6)],
        # 4 profiles: nominal [0.75, 1]; 0.95 keeps by point, the intervals cannot decide
        "b": [(1.0, 0.75, 1.0), (0.95, 0.7, 1.0), (0.95, 0.7, 1.0), (0.9, 0.6, 1.0)],
        # every level shown to keep: low >= 0.9 x 0.5 = 0.45
        "c": [(0.45, 0.4, 0.5), (0.5, 0.46, 0.54), (0.5, 0.47, 0.53), (0.48, 0.45, 0.51)],
        "d": [(0.0, 0.0, 0.2)] * 4,  # nothing converges nominally
    }
    cells = tuple(Cell(axis.name, k, axis.level_text(k), c, f"{c}.nc", f, lo, hi, "hand",
                       100, 0, 10.0, 5.0, 9.0, 0.5)
                  for c, rows in given.items() for k, (f, lo, hi) in enumerate(rows))
    result = summarize(StudyResult((axis,), tuple(given), cells, 0.9))
    got = {k.controller: (k.through, k.breaks, k.shown_through, k.shown_below)
           for k in result.kept}
    assert got == {"a": ("20", "12", "20", "8"),            # point breaks at 12 (0.6 < 0.72)
                   "b": ("all levels", None, "none", None),
                   "c": ("all levels", None, "all levels", None),
                   "d": ("undefined", None, "undefined", None)}
    verdicts = [interval_verdict(result.cell("sat", k, "a"), result.cell("sat", 0, "a"), 0.9)
                for k in (1, 2, 3)]
    assert verdicts == ["keeps", "undecided", "below"]
    table = summary_table(result)
    assert "| a | sat (simulation.saturation) | 0.800 | 20 | 12 | 20 | 8 |" in table
    assert "| b | sat (simulation.saturation) | 1.000 | all levels | — | none | — |" in table
    report = render_report(result, {"sat": "fig_sat.png"}, "hand-made")
    for level, verdict in (("off", "nominal"), ("20", "keeps"), ("12", "undecided"),
                           ("8", "below")):
        assert re.search(rf"\| {level} \| a \| .* \| {verdict} \|", report), (level, verdict)
    # NaN interval ends decide nothing
    nan = dataclasses.replace(result.cell("sat", 1, "a"), low=math.nan, high=math.nan)
    assert interval_verdict(nan, result.cell("sat", 0, "a"), 0.9) == "undecided"


@pytest.mark.slow
def test_resume_after_an_interruption_skips_finished_sweeps(tmp_path, capsys, monkeypatch):
    cfg = write_study(tmp_path, KINEMATIC, [{"name": "tol", "key": "convergence.pos_tol",
                                             "levels": [0.02, 0.01, 0.005]}])
    out = tmp_path / "study"
    real = _sweep_run.sweep
    calls = []
    stopped = []

    def interrupted(cfg, artifact, sha, path, **kw):
        calls.append(Path(path).name)
        if len(calls) == 2 and not stopped:  # stop the second sweep after its first chunk
            stopped.append(True)

            def stop(j):
                raise KeyboardInterrupt
            kw = {**kw, "on_chunk": stop}
        return real(cfg, artifact, sha, path, **kw)

    monkeypatch.setattr(_sweep_run, "sweep", interrupted)
    args = ["robustness", str(cfg), "--controller", ROBUST, "--baseline", "soeanto", "--out",
            str(out)]
    assert cli.main(args) == 130
    first, second = out / calls[0], out / calls[1]
    before = first.read_bytes()
    with pytest.warns(UserWarning, match="incomplete sweep"):
        assert int(pwapv.open_sweep(second)["finished"].values.sum()) == 2
    capsys.readouterr()
    assert cli.main(args) == 2  # a non-empty folder needs --resume
    assert "pass --resume" in capsys.readouterr().err
    calls.clear()
    assert cli.main(args + ["--resume"]) == 0
    assert "4 sweeps ran, 1 resumed, 1 finished before" in capsys.readouterr().out
    assert calls == [second.name] + [f"{law}__tol={level}.nc" for level in ("0.01", "0.005")
                                     for law in ("thesis_robust_controller", "soeanto")]
    assert first.read_bytes() == before  # the finished sweep was not touched
    # every law ran the same seeded scenarios
    ref = pwapv.open_sweep(first, complete=True)
    for path in out.glob("*.nc"):
        ds = pwapv.open_sweep(path, complete=True)
        for k in ("theta_0", "s1_0", "y1_0", "profile_t", "profile_c"):
            np.testing.assert_array_equal(ds[k].values, ref[k].values)
    done = pwapv.open_sweep(second, complete=True)
    # resumed chunk by chunk, the file equals a fresh run of the same sweep
    fresh = tmp_path / "fresh.nc"
    assert json.loads(done.attrs["config"])["simulation"]["law"] == "soeanto"
    real(pwapv.SweepConfig.from_dict(json.loads(done.attrs["config"])), load_artifact(ROBUST),
         done.attrs["artifact_sha256"], fresh, progress=False)
    np.testing.assert_array_equal(pwapv.open_sweep(fresh)["converged"].values,
                                  done["converged"].values)


BAD = [
    ({"key": "simulation.saturaton"}, r"axis\[0\]\.key' = 'simulation\.saturaton': is not a "
                                      r"sweep config key \(did you mean 'saturation'\?"),
    ({"key": "simulations.saturation"}, r"axis\[0\]\.key' = 'simulations\.saturation': "
                                        r"names no sweep config section"),
    ({"levels": [20.0]}, r"axis\[0\]\.levels' = \[20\.0\]: must be a list of at least 2"),
    ({"levels": ["off", -3.0]}, r"axis 'sat' level -3: .*simulation\.saturation' = -3\.0: "
                                r"must be a voltage in \(0, 10000\] V"),
    ({"levels": ["none", 3.0]}, r"axis 'sat' level none: sweep config key "
                                r"'simulation\.saturation' = 'none': must be a finite number"),
    ({"name": "a b"}, r"axis\[0\]\.name' = 'a b': must be a name"),
    ({"step": 1}, r"axis\[0\]\.step' = 1: is unknown; allowed: name, key, levels"),
]


@pytest.mark.parametrize("change, message", BAD)
def test_bad_axes_are_one_line_errors(tmp_path, capsys, change, message):
    axis = {"name": "sat", "key": "simulation.saturation", "levels": ["off", 3.0], **change}
    cfg = write_study(tmp_path, ACTUATOR, [axis])
    out = tmp_path / "study"
    assert cli.main(["robustness", str(cfg), "--controller", ROBUST, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pwapv robustness: error: ")
    assert re.search(message, err[0]), err[0]
    assert not out.exists()


def test_bad_controller_and_folder_in_use(tmp_path, capsys):
    cfg = write_study(tmp_path, KINEMATIC, [{"name": "tol", "key": "convergence.pos_tol",
                                             "levels": [0.02, 0.01]}])
    out = tmp_path / "study"
    assert cli.main(["robustness", str(cfg), "--controller", str(tmp_path / "none.json"),
                     "--out", str(out)]) == 2
    assert "none.json" in capsys.readouterr().err and not out.exists()
    assert cli.main(["robustness", str(cfg), "--controller", ROBUST, "--baseline", "pid",
                     "--out", str(out)]) == 2
    assert "invalid choice: 'pid'" in capsys.readouterr().err
    out.mkdir()
    # another process holds the study folder (the lock is re-entrant within one process)
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from "
                               "pwapv_contract._lock import hold_output\nwith "
                               "hold_output(sys.argv[1]):\n print('held', flush=True); "
                               "time.sleep(120)", str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert cli.main(["robustness", str(cfg), "--controller", ROBUST, "--out",
                         str(out), "--resume"]) == 2
    finally:
        holder.kill()
        holder.wait()
    assert "is in use by another run" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] in ([], [".lock"])


def test_documented_study_loads():
    study = load_study(Path(__file__).parent.parent / "pwapv" / "examples" / "robustness.toml")
    assert [a.key for a in study.axes] == ["simulation.saturation", "simulation.dead_zone",
                                           "perturbation.control_rate"]
    assert study.axes[1].levels[0] == "off" and study.threshold == 0.9
    assert study.base["simulation"]["integrator"] == "exp-motor"
    assert math.isclose(study.base["simulation"]["dt"], 0.01)


def test_an_axis_that_changes_the_scenarios_is_refused(tmp_path, capsys):
    cfg = write_study(tmp_path, KINEMATIC, [{"name": "ics", "key": "initial_conditions.y1",
                                             "levels": [[0.3, 0.3], [0.5, 0.5]]}])
    out = tmp_path / "study"
    assert cli.main(["robustness", str(cfg), "--controller", ROBUST, "--out", str(out)]) == 2
    assert "has other initial conditions or profiles" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("name, level, keys", [
    ("robustness-plant2.toml", "actuator", [f"perturbation.{k}" for k in (
        "inertia", "inertia", "half_track", "half_track", "K_b", "K_b", "L_a", "L_a")]),
    ("robustness-torque.toml", "dynamic", ["perturbation.torque_limit"]),
])
def test_shipped_plant_studies_load(name, level, keys):
    """The shipped studies of the remaining perturbation keys: every level a valid sweep
    config (`load_study` builds each), the nominal level "off" (the design robot), and the
    torque limit at the dynamic level, the only one it exists at; an axis per sign (its
    levels one-signed, monotone in size), so that "keeps through" reads along one direction."""
    study = load_study(Path(__file__).parent.parent / "pwapv" / "examples" / name)
    assert [a.key for a in study.axes] == keys
    assert all(a.levels[0] == "off" for a in study.axes)
    for a in study.axes:
        sizes = np.abs(a.levels[1:])
        assert len(set(np.sign(a.levels[1:]))) == 1
        assert len(set(np.sign(np.diff(sizes)))) <= 1 and np.all(np.diff(sizes) != 0)
    assert study.base["simulation"]["level"] == level
