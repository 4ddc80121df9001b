"""Deeply read-only containers: what a validated `Artifact` is built from.

`FrozenDict` and `FrozenList` subclass `dict` and `list`, so that every reader of the
nested-dict layout (`art["decision"]["Q"]["c0"]`, `json.dumps`, `isinstance(x, dict)`) keeps
working, while every mutating method raises a `TypeError` that says how to make a changed copy.
Arrays are copied once and marked `writeable = False`.
"""

from __future__ import annotations

from typing import Any, NoReturn

import numpy as np


_HOW = "make a new artifact with Artifact.replace(...), or edit the mutable copy from to_dict()"


def _read_only(self, *args, **kwargs) -> NoReturn:
    raise TypeError(f"{type(self).__name__} is read-only: {_HOW}")


class FrozenDict(dict):
    """A `dict` whose contents cannot change (its values are frozen by `freeze`)."""

    __slots__ = ()
    __setitem__ = __delitem__ = __ior__ = _read_only
    update = pop = popitem = setdefault = clear = _read_only

    def __copy__(self):
        return self  # immutable: a copy is the same value

    def __deepcopy__(self, memo):
        return self

    def __reduce__(self):
        return (type(self), (dict(self),))


class FrozenList(list):
    """A `list` whose items cannot change; it compares equal to a list of the same items."""

    __slots__ = ()
    __setitem__ = __delitem__ = __iadd__ = __imul__ = _read_only
    append = extend = insert = pop = remove = clear = sort = reverse = _read_only

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    def __reduce__(self):
        return (type(self), (list(self),))


def freeze(value: Any) -> Any:
    """A deeply read-only copy of `value`: dicts become `FrozenDict`, lists `FrozenList`,
    tuples stay tuples of frozen items, numpy arrays become read-only copies (so that the
    caller's own arrays stay writeable); scalars and strings are immutable already."""
    if isinstance(value, np.ndarray):
        out = np.array(value, copy=True)
        out.setflags(write=False)
        return out
    if isinstance(value, dict):
        return FrozenDict({k: freeze(v) for k, v in value.items()})
    if isinstance(value, list):
        return FrozenList(freeze(v) for v in value)
    if isinstance(value, tuple):
        return tuple(freeze(v) for v in value)
    return value


def thaw(value: Any) -> Any:
    """A mutable deep copy of `value`: plain dicts and lists, writeable array copies."""
    if isinstance(value, np.ndarray):
        return np.array(value, copy=True)
    if isinstance(value, dict):
        return {k: thaw(v) for k, v in value.items()}
    if isinstance(value, list):
        return [thaw(v) for v in value]
    if isinstance(value, tuple):
        return tuple(thaw(v) for v in value)
    return value
