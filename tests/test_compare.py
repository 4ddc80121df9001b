"""`pwapv compare` and `pwapv.compare_sweeps` on small synthetic sweep files (written with the
sweep file's own writer, no simulation): every number against one computed here with numpy
from the pairs' values, the interval re-derived from its documented formula, the exit codes
and messages of bad input."""

import csv
import importlib.util
import io
import math
from pathlib import Path
from statistics import NormalDist

import numpy as np
import pytest
import xarray as xr
from _configs import sweep_toml
from scipy import stats

import pwapv
import pwapv_jax as pj
from pwapv import _sweep_file
from pwapv.cli import main
from pwapv_jax import _evaluate as ev


ROOT = Path(__file__).resolve().parents[1]
CONTROLLER = ROOT / "tests" / "data" / "jax_demo_controller.json"
P, I, CHUNK = 4, 18, 5  # profiles, initial conditions (the 3 x 2 x 3 grid), pairs per chunk


def _empty(d: Path, level: str, profiles: int = P) -> xr.Dataset:
    (d / f"{level}.toml").write_text(sweep_toml(chunk_size=CHUNK, level=level)
                                     .replace("count = 2", f"count = {profiles}"))
    cfg = pwapv.load_sweep_config(d / f"{level}.toml")
    problem = pj.build_problem(cfg, pwapv.load_artifact(CONTROLLER))
    return _sweep_file.empty_dataset(cfg, problem, "0" * 64, None, command="test")


@pytest.fixture(scope="module")
def empties(tmp_path_factory):
    """Empty Datasets of the small sweep: level -> Dataset (4 profiles x 18 initial
    conditions), and "other": 2 profiles at the kinematic level."""
    d = tmp_path_factory.mktemp("compare")
    out = {level: _empty(d, level) for level in ("kinematic", "actuator")}
    out["other"] = _empty(d, "kinematic", profiles=2)
    return out


def _values(n: int, seed: int, p_conv=(0.9, 0.2, 0.6, 0.75), n_ic: int = I) -> dict:
    """Metrics of `n` flat pairs (profile-major), converged with a per-profile probability,
    some failed (NaN peaks, as a failed trajectory's), peaks |V| around 20 V."""
    rng = np.random.default_rng(seed)
    prof = np.arange(n) // n_ic
    out = {k: rng.uniform(0.5, 3.0, n) for k in ev.METRICS}
    out["failed"] = rng.random(n) < 0.08
    out["converged"] = ~out["failed"] & (rng.random(n) < np.asarray(p_conv)[prof % len(p_conv)])
    out["settling_time"] = np.where(out["converged"], rng.uniform(5.0, 19.0, n), np.nan)
    out["peak_V"] = np.where(out["failed"], np.nan, rng.uniform(12.0, 26.0, n))
    out["switches"] = rng.integers(0, 9, n)
    return out


def _write(path: Path, ds: xr.Dataset, vals: dict, n_done: int | None = None) -> Path:
    """A sweep file of `ds`'s layout with the flat pairs [0, n_done) written (whole chunks;
    all of them by default) and marked complete when they are all."""
    _sweep_file.create_file(path, ds)
    n_pairs = ds["finished"].size
    n_done = n_pairs if n_done is None else n_done
    f = _sweep_file.SweepFile(path, ds.sizes["ic"], CHUNK)
    for j, start in enumerate(range(0, n_done, CHUNK)):
        stop = min(start + CHUNK, n_pairs)
        f.write_chunk(j, start, {k: v[start:stop] for k, v in vals.items()})
    f.close()
    _sweep_file.mark_complete(path)
    return path


def _wilson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson's score interval, from its formula."""
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def test_an_actuator_sweep_row_matches_numpy(tmp_path, empties):
    vals = _values(P * I, 0)
    path = _write(tmp_path / "a.nc", empties["actuator"], vals)
    row = pwapv.compare_sweeps([path]).iloc[0]
    conv, failed, v = vals["converged"], vals["failed"], vals["peak_V"]
    assert (row["file"], row["law"], row["level"]) == (str(path), "pwapv", "actuator")
    assert bool(row["include_s1"]) is True  # the default convergence definition
    assert (row["pairs"], row["finished"]) == (P * I, P * I)
    assert row["failed"] == failed.sum() > 0 and row["converged"] == conv.sum()
    assert row["fraction"] == pytest.approx(conv.mean(), abs=1e-15)
    assert row["settling_median"] == pytest.approx(np.median(vals["settling_time"][conv]))
    ok = v[~np.isnan(v)]
    assert row["peak_V_median"] == pytest.approx(np.median(ok))
    assert row["peak_V_p99"] == pytest.approx(np.percentile(ok, 99))
    assert row["peak_V_max"] == pytest.approx(ok.max())
    # a failed pair's NaN peak counts as over 20 V
    assert row["peak_V_within_limit"] == pytest.approx(np.sum(ok <= 20.0) / v.size)
    # the interval: BCa bootstrap over whole profiles of the pooled fraction (its docstring),
    # on per-profile counts counted here
    k = conv.reshape(P, I).sum(axis=1).astype(float)
    n = np.full(P, float(I))
    assert len(set(k / n)) > 1  # else the interval would be Wilson's
    res = stats.bootstrap((k, n), lambda a, b, axis=-1: a.sum(axis) / b.sum(axis),
                          paired=True, vectorized=True, method="BCa", confidence_level=0.95,
                          n_resamples=9999, rng=np.random.default_rng(0))
    assert row["ci_low"] == pytest.approx(max(0.0, res.confidence_interval.low), abs=1e-12)
    assert row["ci_high"] == pytest.approx(min(1.0, res.confidence_interval.high), abs=1e-12)
    assert row["ci_low"] < row["fraction"] < row["ci_high"]
    assert "BCa bootstrap" in row["interval"] and f"over {P} profiles" in row["interval"]


def test_every_pair_converged_gives_wilson_over_profiles(tmp_path, empties):
    vals = _values(P * I, 1, p_conv=(1.0,))
    vals["failed"][:] = False
    vals["converged"][:] = True
    vals["settling_time"] = np.random.default_rng(2).uniform(5.0, 19.0, P * I)
    path = _write(tmp_path / "k.nc", empties["kinematic"], vals)
    table = pwapv.compare_sweeps({"design": path})
    row = table.iloc[0]
    assert row["file"] == "design" and row["fraction"] == 1.0
    low, high = _wilson(P, P)  # each profile one trial, all of them converged
    assert row["ci_low"] == pytest.approx(low, abs=1e-12) and low == pytest.approx(P / (
        P + NormalDist().inv_cdf(0.975) ** 2))
    assert row["ci_high"] == pytest.approx(min(1.0, high), abs=1e-12)
    assert math.isnan(row["peak_V_median"]) and math.isnan(row["peak_V_within_limit"])
    text = pwapv._compare.markdown_table(table)
    assert "converged, s1 counted [95 % CI]" in text.splitlines()[0]
    assert (f"| design | pwapv | kinematic | {P * I} | 1.000 [{low:.3f}, 1.000] "
            f"({row['interval']}) | {np.median(vals['settling_time']):.1f} | — | — |") in text


def test_a_partial_sweep_counts_its_finished_pairs_and_says_so(tmp_path, empties):
    vals = _values(P * I, 3)
    n_done = 30
    path = _write(tmp_path / "part.nc", empties["actuator"], vals, n_done=n_done)
    with pytest.warns(UserWarning, match=rf"'{path}' is an incomplete sweep: 30 of 72 pairs "
                                         rf"finished"):
        row = pwapv.compare_sweeps([path]).iloc[0]
    conv = vals["converged"][:n_done]
    assert (row["pairs"], row["finished"]) == (P * I, n_done)
    assert row["converged"] == conv.sum()
    assert row["fraction"] == pytest.approx(conv.mean(), abs=1e-15)
    assert row["failed"] == vals["failed"][:n_done].sum()
    v = vals["peak_V"][:n_done]
    assert row["peak_V_max"] == pytest.approx(np.nanmax(v))
    assert row["peak_V_within_limit"] == pytest.approx(np.sum(v[~np.isnan(v)] <= 20) / n_done)
    with pytest.warns(UserWarning):
        table = pwapv.compare_sweeps([path])
    assert "| 30 of 72 finished (" in pwapv._compare.markdown_table(table)


def _run(capsys, *argv):
    code = main(["compare", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_the_command_prints_markdown_and_csv(tmp_path, empties, capsys):
    va, vb = _values(P * I, 4), _values(P * I, 5, p_conv=(0.5,))
    a = _write(tmp_path / "vt.nc", empties["kinematic"], va)
    b = _write(tmp_path / "base.nc", empties["kinematic"], vb)
    code, out, err = _run(capsys, a, b)
    assert code == 0 and err == ""
    lines = out.splitlines()
    assert len(lines) == 4 and lines[0].startswith("| file | law | level | pairs |")
    assert lines[2].startswith(f"| {a} |") and lines[3].startswith(f"| {b} |")
    assert f"{va['converged'].mean():.3f} [" in lines[2]
    code, out, err = _run(capsys, a, b, "--format", "csv")
    assert code == 0 and err == ""
    rows = list(csv.DictReader(io.StringIO(out)))
    assert [r["file"] for r in rows] == [str(a), str(b)]
    assert tuple(rows[0]) == pwapv._compare.COLUMNS
    for r, v in zip(rows, (va, vb), strict=True):
        assert float(r["fraction"]) == pytest.approx(v["converged"].mean(), abs=1e-15)
        assert int(r["failed"]) == v["failed"].sum()


def test_bad_input_is_one_line_naming_the_file(tmp_path, empties, capsys):
    good = _write(tmp_path / "ok.nc", empties["kinematic"], _values(P * I, 6))
    (tmp_path / "notes.txt").write_text("not a sweep\n")
    xr.Dataset({"x": ("n", np.arange(3.0))}).to_netcdf(tmp_path / "other.nc",
                                                       engine="h5netcdf")
    cases = {tmp_path / "missing.nc": "no such file", tmp_path: "is a directory",
             tmp_path / "notes.txt": "cannot read", tmp_path / "other.nc": "not a pwapv sweep"}
    for path, words in cases.items():
        code, out, err = _run(capsys, good, path)
        assert code == 2 and out == "", path
        assert len(err.strip().splitlines()) == 1, err
        assert err.startswith("pwapv compare: error: ") and str(path) in err, err
        assert words in err, err
    code, out, err = _run(capsys, good, "--format", "html")
    assert code == 2 and "invalid choice: 'html'" in err
    code, out, err = _run(capsys)
    assert code == 2 and "FILE" in err


def test_the_command_warns_on_a_partial_sweep_and_on_other_pairs(tmp_path, empties, capsys):
    full = _write(tmp_path / "full.nc", empties["kinematic"], _values(P * I, 7))
    part = _write(tmp_path / "part.nc", empties["kinematic"], _values(P * I, 8), n_done=20)
    other = _write(tmp_path / "two.nc", empties["other"], _values(2 * I, 9))
    code, out, err = _run(capsys, full, part)
    assert code == 0
    assert err.strip() == (f"pwapv compare: warning: '{part}' is an incomplete sweep: 20 of 72 "
                           f"pairs finished; its row counts those only (continue it with "
                           f"`pwapv sweep ... --resume`)")
    assert "| 20 of 72 finished" in out
    code, out, err = _run(capsys, full, other)
    assert code == 0 and len(out.splitlines()) == 4
    assert "do not hold the same pairs" in err and f"'{other}' 2 x {I}" in err
    code, _, err = _run(capsys, full, full)
    assert code == 0 and err == ""
    # the same sizes, other initial values
    shifted = empties["kinematic"].assign_coords(theta_0=empties["kinematic"]["theta_0"] + 0.1)
    moved = _write(tmp_path / "moved.nc", shifted, _values(P * I, 7))
    code, _, err = _run(capsys, full, moved)
    assert code == 0 and f"(each {P} profiles x {I} initial conditions, but other profiles or " \
                         f"initial values)" in err


def test_the_experiments_script_prints_the_same_table(tmp_path, empties, capsys):
    a = _write(tmp_path / "a.nc", empties["actuator"], _values(P * I, 10))
    spec = importlib.util.spec_from_file_location("sweep_table",
                                                  ROOT / "experiments" / "sweep_table.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert script.main([str(a)]) == 0
    out = capsys.readouterr().out
    assert out.rstrip("\n") == pwapv._compare.markdown_table(pwapv.compare_sweeps([a]))
