"""The sweep results file's encoding without running a sweep: bool flags, the per-pair
`finished` flag written chunk by chunk, the provenance attributes, files of the older format
(no `finished`, flags stored as int8 with fill value -1)."""

from datetime import datetime
from pathlib import Path

import h5py
import numpy as np
import pytest
import xarray as xr
from _configs import sweep_toml
from _sweepfiles import assert_same_sweep_file

import pwapv
import pwapv_jax as pj
from pwapv import _sweep_file
from pwapv_jax import _evaluate as ev


CONTROLLER = Path(__file__).parent / "data" / "jax_demo_controller.json"
FLAGS = ("failed", "converged", "finished")


@pytest.fixture(scope="module")
def empty(tmp_path_factory):
    """(config, empty Dataset) of the small sweep: 2 profiles x 18 initial conditions,
    chunks of 5 pairs."""
    d = tmp_path_factory.mktemp("sweepfile")
    (d / "small.toml").write_text(sweep_toml())
    cfg = pwapv.load_sweep_config(d / "small.toml")
    problem = pj.build_problem(cfg, pwapv.load_artifact(CONTROLLER))
    return cfg, _sweep_file.empty_dataset(cfg, problem, "0" * 64, None, command="make it")


def _utc(text: str) -> datetime:
    t = datetime.fromisoformat(text)
    assert t.utcoffset() is not None and t.utcoffset().total_seconds() == 0, text
    return t


def _values(n: int, seed: int) -> dict[str, np.ndarray]:
    """Metrics of `n` pairs as `evaluate` returns them (flags bool, switches int)."""
    rng = np.random.default_rng(seed)
    out = {k: rng.normal(size=n) for k in ev.METRICS}
    out["failed"] = rng.random(n) < 0.3
    out["converged"] = ~out["failed"] & (rng.random(n) < 0.5)
    out["switches"] = rng.integers(0, 9, n)
    return out


def test_flags_decode_as_bool_and_provenance_attributes(tmp_path, empty):
    _, ds = empty
    out = tmp_path / "new.nc"
    _sweep_file.create_file(out, ds)
    with xr.open_dataset(out, engine="h5netcdf") as raw:
        for k in FLAGS:
            assert raw[k].dtype == bool, k
            assert not raw[k].values.any(), k  # nothing computed yet
            assert raw[k].attrs["flag_meanings"] == "false true", k
            np.testing.assert_array_equal(raw[k].attrs["flag_values"], [0, 1])
            assert "_FillValue" not in raw[k].encoding, k
            assert raw[k].encoding["dtype"] == "bool", k  # int8 on disk, xarray's bool code
        assert raw["settling_time"].dtype == np.float64
        assert np.isnan(raw["settling_time"].values).all()
        assert "not converged" in raw["settling_time"].attrs["comment"]
        a = raw.attrs
    with h5py.File(out, "r") as f:
        assert all(f[k].dtype == np.int8 for k in FLAGS)  # CF flags, any netCDF reader
    assert a["Conventions"].startswith("CF-")
    created = _utc(a["date_created"])
    assert abs((datetime.now(created.tzinfo) - created).total_seconds()) < 600
    when, command = a["history"].split(": ", 1)
    assert _utc(when) == created and command == "make it" and "\n" not in a["history"]
    assert "LeBel" in a["references"] and "thesis" in a["references"]
    assert "Concordia University" in a["references"] and "2007" in a["references"]


def test_a_chunk_marks_exactly_its_pairs_finished(tmp_path, empty):
    cfg, ds = empty
    out = tmp_path / "part.nc"
    _sweep_file.create_file(out, ds)
    vals = _values(5, 0)
    f = _sweep_file.SweepFile(out, 18, 5)
    f.write_chunk(3, 15, vals)  # flat pairs 15..19: the end of profile 0, the start of 1
    f.append_history("2026-01-02T03:04:05Z: resumed")
    f.close()
    with pytest.warns(UserWarning, match=r"5 of 36 pairs finished \(1 of 8 chunks\)"):
        got = pwapv.open_sweep(out)
    assert all(got[k].dtype == bool for k in FLAGS)
    finished = got["finished"].values.ravel()
    assert np.flatnonzero(finished).tolist() == [15, 16, 17, 18, 19]
    for k in ("failed", "converged"):
        np.testing.assert_array_equal(got[k].values.ravel()[15:20], vals[k], err_msg=k)
        assert not got[k].values.ravel()[~finished].any(), k
    np.testing.assert_array_equal(got["switches"].values.ravel()[15:20], vals["switches"])
    assert np.isnan(got["settling_time"].values.ravel()[~finished]).all()
    lines = got.attrs["history"].split("\n")
    assert lines[0].endswith(": make it") and lines[1] == "2026-01-02T03:04:05Z: resumed"


def _old_format(ds: xr.Dataset, n_done: int) -> tuple[xr.Dataset, dict]:
    """`ds` as the previous format wrote it after `n_done` pairs: no `finished`, no
    provenance attributes, the flags as 0/1 with NaN (int8, fill value -1) for the pairs not
    computed; and the values of the pairs computed."""
    old = ds.drop_vars("finished").copy(deep=True)
    for k in ("date_created", "history", "references"):
        del old.attrs[k]
    vals = _values(n_done, 1)
    for k in ev.METRICS:
        flat = np.full(old[k].size, np.nan)
        flat[:n_done] = vals[k]
        attrs, enc = old[k].attrs, dict(old[k].encoding)
        old[k] = (("profile", "ic"), flat.reshape(old[k].shape))
        old[k].attrs.update(attrs)
        old[k].encoding.update(enc)
    for k in ("failed", "converged"):
        old[k].encoding.update({"dtype": "int8", "_FillValue": -1})
    done = np.zeros(old.sizes["chunk"], np.int8)
    done[: n_done // 5] = 1
    old["chunk_done"].values[:] = done
    return old, vals


def test_an_old_format_file_still_reads(tmp_path, empty):
    _, ds = empty
    out = tmp_path / "old.nc"
    old, vals = _old_format(ds, 10)
    old.to_netcdf(out, engine="h5netcdf")
    with xr.open_dataset(out, engine="h5netcdf") as raw:  # what the older format decodes to
        assert "finished" not in raw and raw["converged"].dtype.kind == "f"
    with pytest.warns(UserWarning, match="10 of 36 pairs finished"):
        got = pwapv.open_sweep(out)
    assert all(got[k].dtype == bool for k in FLAGS)
    assert got["finished"].values.ravel().tolist() == [True] * 10 + [False] * 26
    for k in ("failed", "converged"):
        np.testing.assert_array_equal(got[k].values.ravel()[:10], vals[k], err_msg=k)
        assert not got[k].values.ravel()[10:].any(), k
    # a resume of such a file writes its chunks without `finished` and starts its history
    f = _sweep_file.SweepFile(out, 18, 5)
    f.write_chunk(2, 10, _values(5, 2))
    f.append_history("2026-01-02T03:04:05Z: resumed")
    f.close()
    with pytest.warns(UserWarning, match="15 of 36 pairs finished"):
        again = pwapv.open_sweep(out)
    assert again["finished"].values.ravel().tolist() == [True] * 15 + [False] * 21
    assert again.attrs["history"] == "2026-01-02T03:04:05Z: resumed"


def test_the_file_comparison_sees_values_and_flags_but_not_provenance(tmp_path, empty):
    """`assert_same_sweep_file`, which the resume tests use: a file equals itself with
    another history, and differs once one chunk (values and flags) is written."""
    _, ds = empty
    a, b = tmp_path / "a.nc", tmp_path / "b.nc"
    _sweep_file.create_file(a, ds)
    _sweep_file.create_file(b, ds)
    f = _sweep_file.SweepFile(b, 18, 5)
    f.append_history("2026-01-02T03:04:05Z: resumed")
    f.close()
    assert_same_sweep_file(a, b)
    f = _sweep_file.SweepFile(b, 18, 5)
    f.write_chunk(0, 0, _values(5, 3))
    f.close()
    with pytest.raises(AssertionError):
        assert_same_sweep_file(a, b)
