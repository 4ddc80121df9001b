"""The `pwapv-controller/2` artifact: the one data boundary between synthesis and simulation.

Version 2 adds the virtual target (`target`, `decision.Y_v`, `certificate.region`); version 1
files still load, unchanged, as target mode "fixed".

This module uses only the standard library and numpy, so that `synthesis` (cvxpy, never JAX)
and `pwapv_jax` (JAX, never cvxpy) can both read and write the same file. The format is
documented in `docs/artifact.md`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ._errors import InputError
from ._frozen import freeze, FrozenDict, thaw
from ._io import parse_text, read_file


FORMAT = "pwapv-controller/2"
FORMATS_READ = ("pwapv-controller/1", FORMAT)
TARGET_MODES = ("fixed", "soeanto", "lmi")
FIXED_TARGET = {"mode": "fixed", "k1": None, "v_max": None, "feedforward": False}

# Entries beyond these cannot come from a synthesis of this robot: a bound on |entry| of the
# gains and matrices (Y_lim, k_lim, q_min * cond_max and the kinematics keep every synthesized
# value many orders of magnitude below it) and the decay rates [1/s] any preset or tuning range
# uses (thesis 0.01, virtual target 0.02, tune.toml [0, 0.05]).
ABSURD_ENTRY = 1e6
ALPHA_RANGE = (0.0, 1.0)
# The integrity field: what it covers and which scheme wrote it (docs/artifact.md).
INTEGRITY_SCHEME = "sha256/canonical-1"


class ArtifactError(InputError):
    """An artifact that does not follow `pwapv-controller/2` (or /1); the message names the key."""


def _fail(key: str, found: Any, expected: str) -> None:
    text = repr(found)
    if len(text) > 80:
        text = text[:77] + "..."
    raise ArtifactError(f"artifact key '{key}': expected {expected}, found {text}")


def _get(obj: dict, key: str, path: str) -> Any:
    if not isinstance(obj, dict):
        _fail(path, obj, "an object")
    if key not in obj:
        raise ArtifactError(f"artifact key '{path}.{key}' is missing" if path else
                            f"artifact key '{key}' is missing")
    return obj[key]


def _array(obj: dict, key: str, path: str, shape: tuple[int, ...], *, finite: bool = True,
           dtype=float) -> np.ndarray:
    full = f"{path}.{key}" if path else key
    value = _get(obj, key, path)
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        _fail(full, value, f"a numeric array of shape {shape}")
    if arr.shape != shape:
        _fail(full, f"shape {arr.shape}", f"shape {shape}")
    if finite and dtype is float and not np.all(np.isfinite(arr)):
        _fail(full, "non-finite entries", "finite numbers")
    return arr


def _scalar(obj: dict, key: str, path: str, *, finite: bool = True) -> float:
    full = f"{path}.{key}" if path else key
    value = _get(obj, key, path)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(full, value, "a number")
    if finite and not math.isfinite(value):
        _fail(full, value, "a finite number")
    return float(value)


def _affine(obj: dict, key: str, path: str, shape: tuple[int, ...],
            finite: bool = True) -> dict[str, np.ndarray]:
    full = f"{path}.{key}"
    value = _get(obj, key, path)
    return {c: _array(value, c, full, shape, finite=finite) for c in ("c0", "c1")}


def validate_artifact(obj: Any, controller: bool = False) -> dict:
    """Check an artifact already parsed from JSON and return it with arrays as numpy.

    One validator per section, in the order of the format (so the first offending key is
    the one reported): header, regions, rho, system, approximation, uncertainty, parameters,
    certificate, decision, target, the physical constants, integrity.

    **Arguments:**

    - `obj`: the parsed JSON object.
    - `controller`: also apply `check_controller` (what cannot be a controller at all);
      `load_artifact` does.

    **Returns:** a new dict of the same layout, in which every array field is an `np.ndarray`
    of float64 (int for index fields) with the documented shape. (`Artifact` freezes it.)

    **Raises:** `ArtifactError` (a `ValueError`) naming the first offending key, the value
    found and what is allowed.
    """
    if isinstance(obj, FrozenDict):
        obj = thaw(obj)  # an Artifact given again: the result is a plain, mutable dict
    out = _header(obj)
    n, m, M = out["n"], out["m"], out["M"]
    out["regions"] = _regions(_get(obj, "regions", ""), n, M)
    out["rho"] = _rho(_get(obj, "rho", ""))
    out["system"] = _system(_get(obj, "system", ""), n, m, M)
    out["approximation"] = _approximation(_get(obj, "approximation", ""))
    out["uncertainty"] = _uncertainty(_get(obj, "uncertainty", ""), n, M, _solved_claim(obj))
    out["parameters"] = _parameters(_get(obj, "parameters", ""), n, M)
    out["certificate"] = _certificate(_get(obj, "certificate", ""))
    solved = out["certificate"].get("solved", True)
    dec = _get(obj, "decision", "")
    out["decision"] = _decision(dec, n, m, M, solved)
    out["target"] = _target(obj, n, M, out["decision"], dec, solved)
    integral = _integral(obj, out)
    if integral is not None:
        out["integral"] = integral
    if "region" in out["certificate"]:
        out["certificate"]["region"] = _region(out["certificate"]["region"], n,
                                               integral is not None)
    out.update(_physical(obj))
    for key in obj:
        if key not in out:
            out[key] = obj[key]
    out["integrity"] = _integrity(obj)
    if controller:
        check_controller(out)
    return out


def _header(obj: Any) -> dict:
    """`format`, the sizes `n`, `m`, `M` and the state and input names."""
    if not isinstance(obj, dict):
        _fail("<root>", type(obj).__name__, "a JSON object")
    fmt = _get(obj, "format", "")
    if fmt not in FORMATS_READ:
        _fail("format", fmt, " or ".join(f"'{f}'" for f in FORMATS_READ))
    out: dict[str, Any] = {"format": fmt}
    for key in ("n", "m", "M"):
        value = _get(obj, key, "")
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            _fail(key, value, "a positive integer")
        out[key] = value
    for key, length in (("state_names", out["n"]), ("input_names", out["m"])):
        names = _get(obj, key, "")
        if not (isinstance(names, list) and len(names) == length
                and all(isinstance(s, str) for s in names)):
            _fail(key, names, f"a list of {length} strings")
        out[key] = list(names)
    return out


def _regions(reg: Any, n: int, M: int) -> dict:
    """`regions`: increasing slab edges, the partitioned state, the central slab, the cover."""
    edges = _array(reg, "edges", "regions", (M + 1,))
    if not np.all(np.diff(edges) > 0):
        _fail("regions.edges", edges.tolist(), "strictly increasing values")
    state_index = _get(reg, "state_index", "regions")
    if (isinstance(state_index, bool) or not isinstance(state_index, int)
            or not 0 <= state_index < n):
        _fail("regions.state_index", state_index, f"an integer in [0, {n - 1}]")
    istar = _get(reg, "istar", "regions")
    if isinstance(istar, bool) or not isinstance(istar, int) or not 0 <= istar < M:
        _fail("regions.istar", istar, f"an integer in [0, {M - 1}]")
    if not edges[istar] < 0.0 < edges[istar + 1]:
        _fail("regions.istar", istar, "the index of the region holding 0 strictly inside")
    return {"edges": edges, "state_index": state_index, "istar": istar,
            "L": _array(reg, "L", "regions", (M, n)), "l": _array(reg, "l", "regions", (M,))}


def _rho(rho: Any) -> dict:
    """`rho`: the curvature range, its rate bound and the synthesis grid."""
    rmin, rmax = _scalar(rho, "min", "rho"), _scalar(rho, "max", "rho")
    if not rmin < rmax:
        _fail("rho.max", rmax, f"a value greater than rho.min = {rmin}")
    rate = _scalar(rho, "rate_max", "rho")
    if rate < 0:
        _fail("rho.rate_max", rate, "a value >= 0")
    grid = np.asarray(_get(rho, "grid", "rho"), dtype=float)
    if grid.ndim != 1 or grid.size < 1:
        _fail("rho.grid", grid.tolist(), "a non-empty list of numbers")
    return {"min": rmin, "max": rmax, "rate_max": rate, "grid": grid}


def _system(sys_: Any, n: int, m: int, M: int) -> dict:
    """`system`: the affine A_i, a_i, B_i of every region."""
    return {"A": _affine(sys_, "A", "system", (M, n, n)),
            "a": _affine(sys_, "a", "system", (M, n)),
            "B": _affine(sys_, "B", "system", (M, n, m))}


def _approximation(approx: Any) -> dict:
    """`approximation`: its method (the rest is a record, kept as it is)."""
    method = _get(approx, "method", "approximation")
    if method not in ("fit", "thesis-table"):
        _fail("approximation.method", method, "'fit' or 'thesis-table'")
    return dict(approx)


def _solved_claim(obj: dict) -> bool:
    """`certificate.solved` as claimed, read ahead of the certificate's own check (which
    reports a malformed value): True unless it is exactly False."""
    cert = obj.get("certificate")
    return not (isinstance(cert, dict) and cert.get("solved", True) is False)


def _uncertainty(unc: Any, n: int, M: int, solved: bool = True) -> dict:
    """`uncertainty`: the bounds W_A, W_a (the rest is a record, kept as it is). An unsolved
    synthesis may record NaN bounds (problem 3.2 failed), as its decision values are NaN."""
    out = dict(unc)
    out["W_A"] = _array(unc, "W_A", "uncertainty", (M, n, n), finite=solved)
    out["W_a"] = _array(unc, "W_a", "uncertainty", (M, n, n), finite=solved)
    return out


def _parameters(par: Any, n: int, M: int) -> dict:
    """`parameters`: the hyperparameters of problem 5.1 that the loop and re-check read."""
    out = dict(par)
    out["alpha"] = _scalar(par, "alpha", "parameters")
    out["mu"] = _array(par, "mu", "parameters", (M,))
    out["eps"] = _array(par, "eps", "parameters", (6,))
    out["k_lim"] = _scalar(par, "k_lim", "parameters")
    out["lambda_max"] = _scalar(par, "lambda_max", "parameters")
    out["Y_lim"] = _array(par, "Y_lim", "parameters", (n,))
    if not isinstance(_get(par, "formulation", "parameters"), str):
        _fail("parameters.formulation", par["formulation"], "a string")
    return out


def _certificate(cert: Any) -> dict:
    """`certificate`: the flags `certified` and `solved` (the rest is checked on use)."""
    certified = _get(cert, "certified", "certificate")
    if not isinstance(certified, bool):
        _fail("certificate.certified", certified, "true or false")
    solved = cert.get("solved", True)
    if not isinstance(solved, bool):
        _fail("certificate.solved", solved, "true or false")
    return dict(cert)


def _decision(dec: Any, n: int, m: int, M: int, solved: bool) -> dict:
    """`decision`: Q (symmetric), Y, k and the robust multipliers. A failed synthesis is
    still a valid record of the outcome; its decision values are NaN."""
    out = {"Q": _affine(dec, "Q", "decision", (n, n), finite=solved),
           "Y": _affine(dec, "Y", "decision", (M, m, n), finite=solved),
           "k": _affine(dec, "k", "decision", (M, m), finite=solved)}
    if solved:
        for c in ("c0", "c1"):
            Qc = out["Q"][c]
            if not np.allclose(Qc, Qc.T, rtol=0, atol=1e-9 * max(1.0, np.abs(Qc).max())):
                _fail(f"decision.Q.{c}", "a non-symmetric matrix", "a symmetric matrix")
    if "multipliers" in dec:
        mult = _get(dec, "multipliers", "decision")
        out["multipliers"] = {}
        for name in ("sigma", "nu"):
            arr = _get(mult, name, "decision.multipliers")
            c0 = np.asarray(_get(arr, "c0", f"decision.multipliers.{name}"), dtype=float)
            if c0.ndim != 2 or c0.shape[0] != M:
                _fail(f"decision.multipliers.{name}.c0", f"shape {c0.shape}", f"shape ({M}, V)")
            out["multipliers"][name] = _affine(mult, name, "decision.multipliers", c0.shape,
                                               finite=solved)
    return out


# Which physical constants must be > 0 (strict) or >= 0.
_PHYSICAL = (
    ("vehicle", ("mass", "inertia", "half_track", "wheel_radius"),
     {"mass": True, "inertia": True, "half_track": True, "wheel_radius": True}),
    ("motor", ("K_b", "K_m", "R_a", "L_a"),
     {"K_b": False, "K_m": True, "R_a": False, "L_a": True}),
    ("path", ("speed", "curvature_min", "curvature_max", "curvature_rate_max"),
     {"speed": True, "curvature_rate_max": False}),
)


def _physical(obj: dict) -> dict:
    """`vehicle`, `motor` and `path`: finite numbers, the signs they must have, and a
    curvature range that is not empty."""
    out = {}
    for section, keys, _ in _PHYSICAL:
        sec = _get(obj, section, "")
        out[section] = {k: _scalar(sec, k, section) for k in keys}
    for section, _, signs in _PHYSICAL:
        for key, strict in signs.items():
            value = out[section][key]
            if value < 0.0 or (strict and value == 0.0):
                _fail(f"{section}.{key}", value,
                      "a positive number" if strict else "a number >= 0")
    if not out["path"]["curvature_min"] < out["path"]["curvature_max"]:
        _fail("path.curvature_max", out["path"]["curvature_max"],
              f"a value greater than path.curvature_min = {out['path']['curvature_min']}")
    return out


def check_controller(art: dict) -> None:
    """Reject a validated artifact that cannot be a controller, whatever it claims (issue 12).

    The rules: `regions.edges` partition (-pi, pi] when the partitioned state is the angle
    theta (the law wraps theta there and must find a slab); `parameters.alpha` in
    `ALPHA_RANGE` [1/s]; every entry of `system.*` and (when solved) of `decision.Q`, `Y`,
    `k`, `Y_v` of magnitude at most `ABSURD_ENTRY`; Q(rho) positive definite on
    [rho.min, rho.max]. `load_artifact` applies them to every file; a synthesis still records
    (and saves) whatever its solver returned.

    **Raises:** `ArtifactError` naming the key, the value and what is allowed.
    """
    edges = art["regions"]["edges"]
    if art["state_names"][art["regions"]["state_index"]] == "theta" and not (
            abs(edges[0] + math.pi) <= 1e-9 and abs(edges[-1] - math.pi) <= 1e-9):
        # edges that do not span exactly (-pi, pi] leave headings without a slab (or, as
        # [-10, 10], turn the wrapping of theta off)
        _fail("regions.edges", [float(edges[0]), float(edges[-1])],
              "slabs that partition (-pi, pi] (first edge -pi, last edge pi) for the angle "
              "theta")
    alpha = art["parameters"]["alpha"]
    if not ALPHA_RANGE[0] <= alpha <= ALPHA_RANGE[1]:
        _fail("parameters.alpha", alpha,
              f"a decay rate in [{ALPHA_RANGE[0]:g}, {ALPHA_RANGE[1]:g}] 1/s")
    for name in ("A", "a", "B"):
        for c in ("c0", "c1"):
            _not_absurd(art["system"][name][c], f"system.{name}.{c}")
    if art["certificate"].get("solved", True):
        _sane_decision(art)


def _not_absurd(arr: np.ndarray, key: str) -> None:
    big = float(np.max(np.abs(arr))) if arr.size else 0.0
    if big > ABSURD_ENTRY:
        _fail(key, f"an entry of magnitude {big:.3g}", f"entries of magnitude <= {ABSURD_ENTRY:g}")


def _sane_decision(out: dict) -> None:
    """What a solved artifact's decision values must be to be a controller at all: entries of
    a sane size, and Q(rho) positive definite on [rho.min, rho.max]. Q is affine in rho and
    the positive definite matrices are a convex cone, so both ends decide."""
    dec = out["decision"]
    for name in ("Q", "Y", "k", "Y_v"):
        if name in dec:
            for c in ("c0", "c1"):
                _not_absurd(dec[name][c], f"decision.{name}.{c}")
    for end in ("min", "max"):
        rho = out["rho"][end]
        Q = dec["Q"]["c0"] + rho * dec["Q"]["c1"]
        lam = float(np.linalg.eigvalsh((Q + Q.T) / 2).min())
        if not lam > 0:
            _fail("decision.Q", f"smallest eigenvalue {lam:.3g} at rho = rho.{end} = {rho:g}",
                  "Q(rho) positive definite on [rho.min, rho.max]")


def _canonical(value: Any) -> Any:
    """The canonical numeric form that the integrity digest covers: every number a float
    written by repr (exact, and the same whether the file said 1 or 1.0), non-finite numbers
    as "inf"/"-inf"/"nan", arrays as nested lists, keys sorted when dumped."""
    if isinstance(value, np.ndarray):
        return _canonical(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, float, np.integer, np.floating)):
        v = float(value)
        return repr(v) if math.isfinite(v) else str(v)
    if isinstance(value, str) and value in ("inf", "-inf", "nan"):
        return value
    if isinstance(value, dict):
        return {str(k): _canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    return value


def content_digest(artifact: dict) -> str:
    """SHA-256 of an artifact's canonical content: every key but `integrity` (hex).

    **Arguments:** `artifact`: parsed JSON or a validated artifact (numpy arrays and the
    strings "inf"/"nan" give the same digest as the numbers they stand for).
    """
    body = {k: v for k, v in artifact.items() if k != "integrity"}
    text = json.dumps(_canonical(body), sort_keys=True, separators=(",", ":"),
                      ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def _integrity(obj: dict) -> dict:
    """The `integrity` field checked: its `status` is "intact", "modified after synthesis"
    or "absent" (an older file: unverified). Accidents only, not a security boundary."""
    if "integrity" not in obj:
        return {"status": "absent"}
    rec = obj["integrity"]
    if not isinstance(rec, dict):
        _fail("integrity", rec, "an object")
    if set(rec) == {"status"} and rec["status"] == "absent":
        return {"status": "absent"}  # an artifact validated before, in memory
    digest = rec.get("sha256")
    if not (isinstance(digest, str) and len(digest) == 64
            and all(ch in "0123456789abcdef" for ch in digest)):
        _fail("integrity.sha256", digest, "64 lower-case hex digits")
    if rec.get("scheme") != INTEGRITY_SCHEME:
        _fail("integrity.scheme", rec.get("scheme"), f"'{INTEGRITY_SCHEME}'")
    version = rec.get("pwapv_version")
    if not isinstance(version, str):
        _fail("integrity.pwapv_version", version, "a version string")
    status = "intact" if content_digest(obj) == digest else "modified after synthesis"
    return {"scheme": INTEGRITY_SCHEME, "sha256": digest, "pwapv_version": version,
            "status": status}


def integrity_status(artifact: dict) -> str:
    """"intact", "modified after synthesis" or "absent" for a validated artifact."""
    return artifact.get("integrity", {}).get("status", "absent")


def with_integrity(artifact: dict) -> dict:
    """A shallow copy of `artifact` with a fresh `integrity` field over its content."""
    from ._version import __version__

    body = {k: v for k, v in artifact.items() if k != "integrity"}
    body["integrity"] = {"scheme": INTEGRITY_SCHEME, "sha256": content_digest(body),
                         "pwapv_version": __version__}
    return body


def _optional_positive(obj: dict, key: str, path: str, needed: bool) -> float | None:
    value = obj.get(key)
    if value is None:
        if needed:
            _fail(f"{path}.{key}", value, "a positive number")
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
            value) or value <= 0:
        _fail(f"{path}.{key}", value, "a positive number or null")
    return float(value)


def _target(obj: dict, n: int, M: int, decision: dict, dec: dict, solved: bool) -> dict:
    """The `target` object (how the virtual target moves); absent means mode "fixed"."""
    if "target" not in obj:
        return dict(FIXED_TARGET)
    tgt = _get(obj, "target", "")
    mode = _get(tgt, "mode", "target")
    if mode not in TARGET_MODES:
        _fail("target.mode", mode, " or ".join(f"'{m}'" for m in TARGET_MODES))
    out = dict(tgt)
    out["k1"] = _optional_positive(tgt, "k1", "target", mode == "soeanto")
    out["v_max"] = _optional_positive(tgt, "v_max", "target", mode == "lmi")
    ff = _get(tgt, "feedforward", "target")
    if not isinstance(ff, bool):
        _fail("target.feedforward", ff, "true or false")
    if mode != "fixed" and not ff:
        _fail("target.feedforward", ff, f"true for mode '{mode}' (r = c s_dot + K x + k)")
    if mode == "lmi":
        decision["Y_v"] = _affine(dec, "Y_v", "decision", (M, 1, n), finite=solved)
    return out


# The design states: the kinematic errors, and with integral action z = integral of y1 dt.
STATE_NAMES = ("theta", "s1", "y1")
INTEGRAL_STATE_NAMES = STATE_NAMES + ("z",)


def _integral(obj: dict, out: dict) -> dict | None:
    """The `integral` object (integral action: z = integral of y1 dt is the last design
    state), or None where absent; only then may the design state differ from the 3 errors."""
    n, names = out["n"], out["state_names"]
    if "integral" not in obj:
        if n != len(STATE_NAMES):
            _fail("n", n, f"{len(STATE_NAMES)} (the states {list(STATE_NAMES)}); "
                          f"{len(INTEGRAL_STATE_NAMES)} only with an 'integral' object")
        return None
    integ = _get(obj, "integral", "")
    if not isinstance(integ, dict):
        _fail("integral", integ, "an object {of, state, box}")
    if n != len(INTEGRAL_STATE_NAMES) or names != list(INTEGRAL_STATE_NAMES):
        _fail("state_names", names, f"{list(INTEGRAL_STATE_NAMES)} (n = "
                                    f"{len(INTEGRAL_STATE_NAMES)}) with an 'integral' object")
    if _get(integ, "of", "integral") != "y1":
        _fail("integral.of", integ["of"], "'y1' (the integrated error)")
    if _get(integ, "state", "integral") != "z":
        _fail("integral.state", integ["state"], "'z' (the last design state)")
    box = _scalar(integ, "box", "integral")
    if box <= 0:
        _fail("integral.box", box, "a positive half-width [m s]")
    if out["target"]["mode"] == "fixed":
        _fail("integral", "target mode 'fixed'", "a virtual-target mode ('soeanto' or 'lmi')")
    extra = sorted(set(integ) - {"of", "state", "box"})
    if extra:
        _fail(f"integral.{extra[0]}", integ[extra[0]], "no such key (allowed: of, state, box)")
    return {"of": "y1", "state": "z", "box": box}


def _region(reg: Any, n: int, integral: bool = False) -> dict:
    """The `certificate.region` object: E(c) = {x^T Q(c)^-1 x <= gamma} inside a box (with
    `integral`, the box holds z's half-width too)."""
    if not isinstance(reg, dict):
        _fail("certificate.region", reg, "an object")
    out = dict(reg)
    gamma = _scalar(reg, "gamma", "certificate.region")
    if gamma <= 0:
        _fail("certificate.region.gamma", gamma, "a positive number")
    box = _get(reg, "box", "certificate.region")
    out["box"] = {}
    for key in ("theta", "s1", "y1") + (("z",) if integral else ()):
        v = _scalar(box, key, "certificate.region.box")
        if v <= 0:
            _fail(f"certificate.region.box.{key}", v, "a positive half-width")
        out["box"][key] = v
    if out["box"]["theta"] >= math.pi:
        _fail("certificate.region.box.theta", out["box"]["theta"], "a half-width < pi")
    if "extents" in reg:
        out["extents"] = _array(reg, "extents", "certificate.region", (n,), finite=False)
    pts = reg.get("contains", [])
    try:
        arr = np.asarray(pts, dtype=float).reshape(-1, n)
    except (TypeError, ValueError):
        _fail("certificate.region.contains", pts, f"a list of points of {n} numbers")
    out["contains"] = arr
    return out


def _to_jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, dict):
        return {k: _to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        # JSON has no inf/nan; store them as strings so the file stays standard JSON.
        return str(value)
    return value


def dumps_artifact(artifact: dict) -> str:
    """Serialise an artifact (validated first) to JSON text, with a fresh `integrity` field
    (the SHA-256 of its canonical content and the version of pwapv that wrote it)."""
    if isinstance(artifact, Artifact):
        return artifact.to_json()  # validated at construction
    text = json.dumps(_to_jsonable(with_integrity(artifact)), indent=1)
    validate_artifact(_from_json(json.loads(text)))  # what a reader of the file will see
    return text


def save_artifact(artifact: dict, path: str | Path) -> Path:
    """Validate and write an artifact to `path` atomically (a partial file is never left)."""
    path = Path(path)
    text = dumps_artifact(artifact)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a failed write leaves nothing behind
        raise
    return path


# The keys whose values are names, never numbers: a string "nan" or "inf" there is a name (a
# state called "inf", a solver status), not a non-finite number written as a string.
NAME_KEYS = frozenset({
    "format", "state_names", "input_names", "method", "formulation", "mode", "solver",
    "status", "scheme", "sha256", "pwapv_version", "name", "names", "label", "preset", "note",
    "kind",
})
_NON_FINITE = ("inf", "-inf", "nan")


def _from_json(obj: Any, key: str | None = None) -> Any:
    """Parsed JSON with the non-finite numbers back as floats: the strings "inf", "-inf",
    "nan" that `_to_jsonable` writes for them, wherever a number can stand; a value under a
    key of `NAME_KEYS` (or ending in "_name"/"_names") is a name and stays a string."""
    if isinstance(obj, dict):
        return {k: _from_json(v, k) for k, v in obj.items()}
    names = key is not None and (key in NAME_KEYS or key.endswith(("_name", "_names")))
    if isinstance(obj, list):
        return list(obj) if names else [_from_json(v, key) for v in obj]
    if isinstance(obj, str) and obj in _NON_FINITE and not names:
        return float(obj)
    return obj


def load_artifact(path: str | Path) -> "Artifact":
    """Read and validate a `pwapv-controller/2` (or /1) file (the same as `Artifact.load`).

    **Arguments:**

    - `path`: the JSON file written by `pwapv synthesize`.

    **Returns:** the frozen, validated `Artifact`, controller rules included
    (`check_controller`).

    **Raises:** `ArtifactError` with the file name and the offending key.
    """
    path = Path(path)
    obj = read_file(path, "controller artifact", ArtifactError)
    try:
        return Artifact(_from_json(obj), controller=True)
    except ArtifactError as err:
        raise ArtifactError(f"{path}: {err}") from None


class Affine(NamedTuple):
    """An affine quantity X(rho) = c0 + rho * c1 of the artifact (read-only arrays)."""

    c0: np.ndarray
    c1: np.ndarray


@dataclasses.dataclass(frozen=True)
class Vehicle:
    """The artifact's `vehicle` (2.13): mass [kg], inertia [kg m^2], half-track c [m],
    wheel radius [m]."""

    mass: float
    inertia: float
    half_track: float
    wheel_radius: float


@dataclasses.dataclass(frozen=True)
class Motor:
    """The artifact's `motor` (2.14)-(2.16): back-EMF K_b [V s/rad], torque constant K_m
    [N m/A], armature resistance R_a [Ohm] and inductance L_a [H]."""

    K_b: float
    K_m: float
    R_a: float
    L_a: float


@dataclasses.dataclass(frozen=True)
class PathSpec:
    """The artifact's `path`: forward speed u [m/s], curvature range [1/m] and rate bound
    |c_dot| [1/(m s)] of the design."""

    speed: float
    curvature_min: float
    curvature_max: float
    curvature_rate_max: float


@dataclasses.dataclass(frozen=True)
class Decision:
    """The artifact's `decision`: Q(rho) (n x n), Y_i(rho) (M x m x n), k_i(rho) (M x m), and
    Y_v,i(rho) (M x 1 x n, target mode "lmi" only, else None)."""

    Q: Affine
    Y: Affine
    k: Affine
    Y_v: Affine | None = None


class Artifact(FrozenDict):
    """A validated `pwapv-controller` artifact that never changes (docs/artifact.md).

    It is validated once, at construction, by `validate_artifact`, and deeply read-only: it
    reads as the nested mapping of the format (`art["decision"]["Q"]["c0"]`, with read-only
    numpy arrays), and every mutation raises `TypeError`. A change makes a new one
    (`replace`); `to_dict` gives a mutable deep copy. The typed accessors (`version`,
    `target_mode`, `certified`, `solved`, `integrity_status`, `vehicle`, `motor`, `path`,
    `decision`) name what consumers read most.

    **Arguments:**

    - `obj`: the parsed JSON object (non-finite numbers as floats: `_from_json`), or an
      in-memory artifact dict (a synthesis's result), or another `Artifact`.
    - `controller`: also apply `check_controller` (what cannot be a controller at all), as
      every loader does; a synthesis's own record of an unsolved or absurd result is kept
      with the default False.

    **Raises:** `ArtifactError` (a `ValueError`) naming the key, the value and what is
    allowed.
    """

    __slots__ = ("_controller",)

    def __init__(self, obj: Any, *, controller: bool = False):
        if isinstance(obj, Artifact):
            # validated when it was made: only the controller rules can be new
            if controller and not obj._controller:
                check_controller(obj)
            dict.__init__(self, obj)  # its values are frozen already
            controller = controller or obj._controller
        else:
            dict.__init__(self, freeze(validate_artifact(obj, controller=controller)))
        self._controller = controller

    @classmethod
    def from_synthesis(cls, draft: Mapping[str, Any],
                       certify: Callable[[dict], Mapping[str, Any]] | None = None
                       ) -> "Artifact":
        """A synthesis's artifact, validated once: the draft in full, then the certificate
        that `certify` computes from the validated form.

        **Arguments:**

        - `draft`: the artifact dict the synthesizer built (its `certificate` holds the
          solver's record; `certified` False).
        - `certify`: called with the validated (plain, mutable) dict when the draft is solved;
          returns the whole new `certificate` section (the numpy re-check's outcome merged
          in). Only that section is checked again (`certified`, `solved`, `region`).

        **Returns:** the frozen `Artifact` (without the controller rules: a synthesis records
        whatever its solver returned). **Raises:** `ArtifactError` naming the key.
        """
        valid = validate_artifact(draft)
        if certify is not None and valid["certificate"].get("solved", True):
            cert = _certificate(dict(certify(valid)))
            if "region" in cert:
                cert["region"] = _region(cert["region"], valid["n"], "integral" in valid)
            valid["certificate"] = cert
        return _rebuild(freeze(valid), False)

    def __reduce__(self):
        return (_rebuild, (dict(self), self._controller))

    @classmethod
    def from_json(cls, text: str, *, controller: bool = True) -> "Artifact":
        """Parse and validate artifact JSON text (what `to_json` writes).

        **Raises:** `ArtifactError` for text that is not JSON, or naming the offending key.
        """
        obj = parse_text(text, "controller artifact", ArtifactError)
        return cls(_from_json(obj), controller=controller)

    @classmethod
    def load(cls, path: str | Path) -> "Artifact":
        """Read and validate a file (see `load_artifact`)."""
        return load_artifact(path)

    def to_json(self) -> str:
        """The JSON text of the file, with a fresh `integrity` field over its content."""
        return json.dumps(_to_jsonable(with_integrity(self)), indent=1)

    def save(self, path: str | Path) -> Path:
        """Write the file atomically (see `save_artifact`); returns `path`."""
        return save_artifact(self, path)

    def to_dict(self) -> dict:
        """A mutable deep copy (plain dicts and lists, writeable arrays)."""
        return thaw(self)

    def replace(self, changes: Mapping[str, Any] | None = None, /,
                **sections: Any) -> "Artifact":
        """A new, re-validated artifact with some values changed; this one stays as it is.

        **Arguments:**

        - `changes`: values by dotted key, e.g. `{"certificate.solver_margin": None}`; the
          parent of each key must exist.
        - `sections`: whole top-level values, e.g. `decision={...}`.

        The new artifact is checked by the same rules (`controller` included) as this one.
        Its content differs from the one the `integrity` digest was made for, so its
        integrity status reads "modified after synthesis" until it is saved again.
        """
        draft = self.to_dict()
        for key, value in {**(changes or {}), **sections}.items():
            *parents, last = key.split(".")
            node = draft
            for depth, part in enumerate(parents):
                if not isinstance(node.get(part), dict):
                    raise ArtifactError(f"artifact key '{'.'.join(parents[:depth + 1])}' is "
                                        f"not an object; cannot set '{key}'")
                node = node[part]
            node[last] = thaw(value)
        return Artifact(draft, controller=self._controller)

    @property
    def version(self) -> str:
        """The `format` the file was written in, e.g. "pwapv-controller/2"."""
        return self["format"]

    @property
    def target_mode(self) -> str:
        """How the virtual target moves: "fixed" (the thesis), "soeanto" or "lmi"."""
        return self["target"]["mode"]

    @property
    def certified(self) -> bool:
        """The stored claim `certificate.certified` (re-checked by `pwapv check`, never
        trusted)."""
        return self["certificate"]["certified"]

    @property
    def solved(self) -> bool:
        """False when the synthesis found no gains (decision values NaN)."""
        return self["certificate"].get("solved", True)

    @property
    def integrity_status(self) -> str:
        """"intact", "modified after synthesis" or "absent"."""
        return integrity_status(self)

    @property
    def vehicle(self) -> Vehicle:
        """The vehicle constants (SI units)."""
        return Vehicle(**self["vehicle"])

    @property
    def motor(self) -> Motor:
        """The motor constants (SI units)."""
        return Motor(**self["motor"])

    @property
    def path(self) -> PathSpec:
        """The design's speed and curvature range."""
        return PathSpec(**self["path"])

    @property
    def decision(self) -> Decision:
        """The decision values Q, Y, k (and Y_v in target mode "lmi") as read-only arrays."""
        dec = self["decision"]

        def affine(name: str) -> Affine:
            return Affine(dec[name]["c0"], dec[name]["c1"])

        return Decision(affine("Q"), affine("Y"), affine("k"),
                        affine("Y_v") if "Y_v" in dec else None)


def _rebuild(items: dict, controller: bool) -> Artifact:
    """An `Artifact` of items already validated and frozen (unpickling, `from_synthesis`)."""
    art = Artifact.__new__(Artifact)
    dict.__init__(art, items)
    art._controller = controller
    return art


def artifact_hash(path: str | Path) -> str:
    """SHA-256 of the artifact file's bytes, for provenance in results files."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
