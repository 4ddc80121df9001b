"""Comparing two `pwapv sweep` results files: what a resumed run must reproduce.

A resumed file and an uninterrupted run's file differ only in their provenance attributes
(`date_created`, when the file was created, and `history`, one line per run that wrote it);
everything else, every variable's bytes and attributes and every other global attribute, is
the same."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np


PROVENANCE = ("date_created", "history")
# HDF5 dimension-scale links: object references, which compare by file, not by content
_LINKS = ("DIMENSION_LIST", "REFERENCE_LIST")


def _attrs(obj, skip=()) -> dict:
    return {k: np.asarray(v) for k, v in obj.attrs.items() if k not in skip + _LINKS}


def _objects(f: h5py.File) -> dict:
    out = {}

    def add(name, obj):  # returns None: visititems stops at the first other return value
        out[name] = obj

    f.visititems(add)
    return out


def assert_same_sweep_file(a: str | Path, b: str | Path) -> None:
    """Assert that the sweep files `a` and `b` hold the same HDF5 objects with the same
    bytes and attributes, global ones included, `PROVENANCE` aside."""
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        ga, gb = _attrs(fa, PROVENANCE), _attrs(fb, PROVENANCE)
        assert ga.keys() == gb.keys()
        for k in ga:
            assert ga[k].dtype == gb[k].dtype and np.array_equal(ga[k], gb[k]), k
        oa, ob = _objects(fa), _objects(fb)
        assert oa.keys() == ob.keys()
        for name, x in oa.items():
            y = ob[name]
            assert type(x) is type(y), name
            if isinstance(x, h5py.Dataset):
                assert x.dtype == y.dtype and x.shape == y.shape, name
                assert np.asarray(x[()]).tobytes() == np.asarray(y[()]).tobytes(), name
            xa, ya = _attrs(x), _attrs(y)
            assert xa.keys() == ya.keys(), name
            for k in xa:
                assert np.array_equal(xa[k], ya[k], equal_nan=xa[k].dtype.kind == "f"), \
                    (name, k)
