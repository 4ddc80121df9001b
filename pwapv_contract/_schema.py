"""One way to declare and check a config file: sections of keys, each with its type, default,
rules, unit and meaning; one error form; one reader (`read_config`).

Every config of the project (synthesis, sweep, tune) declares a `Schema` and checks with it,
so every bad key reads the same: `<what> key '<section>.<key>' = <value>: <rule>`, raised as
the config's own subclass of `ConfigInputError` (an `InputError`). A key's own checks (type,
range, choices) are declared; checks across keys stay code in the config, and use `fail`.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from ._errors import InputError


class ConfigInputError(InputError):
    """A config file's section, key or value that is not allowed; the message names the key,
    the value and the rule (`<what> key '<section>.<key>' = <value>: <rule>`)."""


class _Marker:
    def __init__(self, name: str):
        self.name = name

    def __repr__(self) -> str:
        return self.name


REQUIRED = _Marker("REQUIRED")  # a key the file must give
ABSENT = _Marker("ABSENT")  # an optional key with no default: left out of the result


@dataclasses.dataclass(frozen=True)
class Rule:
    """A check of one value: `test(value)` is true where it is allowed; `text` says what is
    allowed, as the error prints it after the value (e.g. "must be > 0")."""

    test: Callable[[Any], bool]
    text: str


def finite_number(v: Any) -> bool:
    """An int or float (never a bool) that is finite."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


FINITE = Rule(finite_number, "must be a finite number")


def above(low: float, text: str = "") -> Rule:
    """A finite number > `low`."""
    return Rule(lambda v: finite_number(v) and v > low, text or f"must be a number > {low:g}")


def at_least(low: float, text: str = "") -> Rule:
    """A finite number >= `low`."""
    return Rule(lambda v: finite_number(v) and v >= low, text or f"must be a number >= {low:g}")


def at_most(high: float, text: str = "") -> Rule:
    """A number <= `high`."""
    return Rule(lambda v: v <= high, text or f"must be <= {high:,}")


def within(low: float, high: float, text: str) -> Rule:
    """A number in [low, high] (refuses nan)."""
    return Rule(lambda v: low <= v <= high, text)


def _short(x: float) -> str:
    """A number as a person writes it: 10000, 0.5, 1e6, 1e-12 (no "+" or leading zeros)."""
    return f"{x:g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def interval_text(low: float, high: float, unit: str = "", low_open: bool = False,
                  high_open: bool = False) -> str:
    """An interval as the messages write it, e.g. "[0, 1) 1/s"."""
    text = f"{'(' if low_open else '['}{_short(low)}, {_short(high)}{')' if high_open else ']'}"
    return f"{text} {unit}".rstrip()


def between(low: float, high: float, unit: str = "", low_open: bool = False,
            high_open: bool = False, what: str = "a number") -> Rule:
    """A finite number in the interval from `low` to `high`, each end closed unless `*_open`;
    its text "must be <what> in [low, high] <unit>" states the range."""
    def test(v: Any) -> bool:
        return (finite_number(v) and (v > low if low_open else v >= low)
                and (v < high if high_open else v <= high))
    return Rule(test, f"must be {what} in {interval_text(low, high, unit, low_open, high_open)}")


# Seeds are 32-bit unsigned integers: numpy's and JAX's generators are seeded with them, and
# a larger seed would be reduced (two seeds giving one draw) or refused deep in the work.
SEED_MAX = 2**32 - 1
SEED = Rule(lambda v: isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= SEED_MAX,
            f"must be a seed, an integer in [0, {SEED_MAX}] (32 bits)")


def one_of(choices: Iterable[str]) -> Rule:
    """One of `choices`."""
    choices = tuple(choices)
    return Rule(lambda v: v in choices, f"allowed: {', '.join(choices)}")


INT_MIN, INT_MAX = -(2**63), 2**63 - 1  # the 64-bit integers

# The type of each kind of key, and what its error says.
KINDS: dict[str, tuple[type | tuple[type, ...], str]] = {
    "number": ((int, float), "a finite number"),
    "integer": (int, "an integer"),
    "bool": (bool, "true or false"),
    "string": (str, "a string"),
    "list": ((list, tuple), "a list"),
    "table": (dict, "a table"),
}


@dataclasses.dataclass(frozen=True)
class Key:
    """One config key.

    - `kind`: "number", "integer", "bool", "string", "list" or "table", or a tuple of them;
      a bool is never a number or an integer.
    - `rules`: checked in order after the type; the first that fails is the error.
    - `default`: the value when the file omits the key; `REQUIRED` or `ABSENT` (left out).
    - `unit`, `doc`: what the value means, for readers of the schema.
    - `each`: rules of every element of a list, whose errors name `<key>[i]`.
    - `field`: the result's attribute where it differs from the key's name.
    """

    kind: str | tuple[str, ...]
    rules: tuple[Rule, ...] = ()
    default: Any = REQUIRED
    unit: str = ""
    doc: str = ""
    each: tuple[Rule, ...] = ()
    field: str | None = None

    def type_text(self) -> str:
        kinds = (self.kind,) if isinstance(self.kind, str) else self.kind
        return "must be " + " or ".join(KINDS[k][1] for k in kinds)

    def has_type(self, v: Any) -> bool:
        kinds = (self.kind,) if isinstance(self.kind, str) else self.kind
        if isinstance(v, bool):
            return "bool" in kinds
        return any(isinstance(v, KINDS[k][0]) for k in kinds)


def declare(kind: str | tuple[str, ...], *rules: Rule, **kw: Any) -> Key:
    """`Key(kind, rules, **kw)`, with the rules as arguments."""
    return Key(kind, rules, **kw)


def with_defaults(keys: dict[str, Key], source: Any) -> dict[str, Key]:
    """`keys` with each default read from the result's own default `source` (its attribute
    `field`, dotted for a nested one, or the key's name), so that a default is declared once,
    in the result's dataclass."""
    def read(path: str) -> Any:
        value = source
        for part in path.split("."):
            value = getattr(value, part)
        return value
    return {name: dataclasses.replace(k, default=read(k.field or name))
            for name, k in keys.items()}


def _shown(value: Any) -> Any:
    return [_shown(v) for v in value] if isinstance(value, tuple) else value


def _did_you_mean(name: str, allowed: Iterable[str], fmt: str = "{}") -> str:
    close = difflib.get_close_matches(name, list(allowed), n=1, cutoff=0.6)
    return f"did you mean '{fmt.format(close[0])}'? " if close else ""


def _passes(rule: Rule, value: Any) -> bool:
    """Whether `value` passes `rule`; an integer too large for a float (10**400) that a rule
    cannot compare passes it, and is refused as outside the 64-bit integers instead."""
    try:
        return bool(rule.test(value))
    except OverflowError:
        return True


class Schema:
    """The sections and keys of one config file, and its one error form.

    **Arguments:**

    - `what`: the file's name in messages, e.g. "sweep config".
    - `sections`: `{section: {key: Key}}`.
    - `error`: the `ConfigInputError` subclass raised.
    - `floats`: whether an integer given for a "number" key becomes a float.
    """

    def __init__(self, what: str, sections: dict[str, dict[str, Key]],
                 error: type[ConfigInputError] = ConfigInputError, floats: bool = False):
        self.what, self.sections, self.error, self.floats = what, sections, error, floats

    def error_for(self, name: str, value: Any, rule: str) -> ConfigInputError:
        """The one error form: `<what> key '<name>' = <value>: <rule>`, the value as Python
        writes it, with tuples shown as the TOML file's lists."""
        return self.error(f"{self.what} key '{name}' = {_shown(value)!r}: {rule}")

    def fail(self, name: str, value: Any, rule: str) -> None:
        """Raise `error_for(name, value, rule)`."""
        raise self.error_for(name, value, rule)

    def unknown(self, name: str, allowed: Iterable[str], section: str | None = None
                ) -> ConfigInputError:
        """An unknown section (`section` None) or key, with the closest allowed name."""
        allowed = list(allowed)
        if section is None:
            return self.error(f"{self.what} section '[{name}]' is unknown; "
                              f"{_did_you_mean(name, allowed, '[{}]')}allowed: "
                              + ", ".join(f"[{s}]" for s in allowed))
        full = f"{section}.{name}" if section else name
        return self.error(f"{self.what} key '{full}' is unknown; "
                          f"{_did_you_mean(name, allowed)}allowed: {', '.join(allowed)}")

    def given(self, data: Any) -> dict[str, dict[str, Any]]:
        """The sections and keys of parsed TOML `data`, refusing anything undeclared.

        **Raises:** `error` if `data` is not a table, a section is unknown or not a table, or
        a key is unknown (each naming the closest allowed name).
        """
        if not isinstance(data, Mapping):
            raise self.error(f"{self.what} must be a table of sections, found "
                             f"{type(data).__name__}")
        out = {}
        for section, table in data.items():
            if section not in self.sections:
                raise self.unknown(section, self.sections)
            if not isinstance(table, Mapping):
                raise self.error(f"{self.what} section '[{section}]' must be a table, found "
                                 f"{table!r}")
            for name in table:
                if name not in self.sections[section]:
                    raise self.unknown(name, self.sections[section], section)
            out[section] = dict(table)
        return out

    def check(self, section: str, name: str, value: Any) -> Any:
        """One value checked against its key's type and rules; returns it (an integer as a
        float for a "number" key where `floats`)."""
        k = self.sections[section][name]
        if not k.has_type(value):
            self.fail(f"{section}.{name}", value, k.type_text())
        for rule in k.rules:
            if not _passes(rule, value):
                self.fail(f"{section}.{name}", value, rule.text)
        if isinstance(value, int) and not isinstance(value, bool) and not (
                INT_MIN <= value <= INT_MAX):
            # every integer becomes a 64-bit one somewhere (numpy, JAX, netCDF)
            self.fail(f"{section}.{name}", value, f"must be an integer in [{INT_MIN}, {INT_MAX}]")
        for i, item in enumerate(value if k.each and isinstance(value, (list, tuple)) else ()):
            for rule in k.each:
                if not rule.test(item):
                    self.fail(f"{section}.{name}[{i}]", item, rule.text)
        if self.floats and k.kind == "number" and isinstance(value, int):
            return float(value)
        return value

    def check_section(self, section: str, values: Mapping[str, Any]) -> dict[str, Any]:
        """Every value of `values` (a section's keys) checked, in declaration order."""
        return {name: self.check(section, name, values[name])
                for name in self.sections[section] if name in values}

    def parse(self, data: Any) -> dict[str, dict[str, Any]]:
        """Parsed TOML checked and completed: `{section: {key: value}}` for every declared
        section, each key given or its default (an `ABSENT` key only where given).

        **Raises:** `error` as `given` does, or naming the key, value and rule of the first
        value not allowed, or "<what> key '<section>.<key>' is required".
        """
        given = self.given(data)
        out = {}
        for section, keys in self.sections.items():
            table = given.get(section, {})
            for name, k in keys.items():
                if name not in table and k.default is REQUIRED:
                    raise self.error(f"{self.what} key '{section}.{name}' is required")
            values = self.check_section(section, table)
            out[section] = {name: values[name] if name in values else k.default
                            for name, k in keys.items()
                            if name in values or k.default is not ABSENT}
        return out
