"""`pwapv check` and the loaders' trust rule: a certificate is re-derived, never read.

A controller file says many things about itself: that it is certified, its margin, its system
matrices, that its bounds are contained. None of it is trusted. `check_artifact` re-derives the
PWA model, the system matrices and the containment of the bounds from the file's own vehicle,
path, partition and approximation settings, re-checks the LMIs on the dense grid and runs the
sampled Lyapunov check on the true nonlinear loop (`synthesis.recheck`, numpy), then compares
each result with the file's claim. "Certified" is printed only where this passes.

Where it lives: here, in the application layer, because the re-derivation is the synthesis's
own numpy code (`synthesis._approximation`, `_bounds`, `_certificate`) and `pwapv_jax` may not
import `synthesis`. `pwapv_jax` therefore never decides "certified" itself:
`pwapv_jax.report_section` states it only from a re-check result passed to it.

The loaders (`pwapv simulate`, `pwapv sweep`) call `trusted_certificate` whenever a file claims
`certificate.certified = true`; with fewer samples than `pwapv check` (`LOADER_SAMPLES`) so that
a load stays a few seconds (README, "Trusting a controller file").
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from pwapv_contract import ArtifactError, integrity_status, load_artifact

from ._console import note, verbosity_of, warn
from ._errors import EXIT_NOT_CERTIFIED, EXIT_OK


# (x, rho) samples of the sampled Lyapunov check in a loader; `pwapv check` uses the file's
# `parameters.sample_points` (10^6 for the virtual target) unless --samples says otherwise.
LOADER_SAMPLES = 100_000
MARGIN_RTOL = 1e-6  # a re-check on another machine differs by rounding only


@dataclasses.dataclass(frozen=True)
class Mismatch:
    """One claim of the file that the re-check does not reproduce."""

    field: str
    claimed: Any
    found: Any

    def text(self) -> str:
        if self.claimed is None:  # a stored field that the re-derivation does not reproduce
            return f"{self.field}: {self.found}"
        return f"{self.field}: the file says {_short(self.claimed)}, the re-check finds " \
               f"{_short(self.found)}"


@dataclasses.dataclass(frozen=True)
class CheckResult:
    """The outcome of `check_artifact`.

    **Fields:** `integrity` ("intact", "modified after synthesis", "absent"); `claimed`
    (the file's `certificate.certified`); `recheck` (the `synthesis.recheck` dict, or None for
    an unsolved file); `mismatches` (each claim the re-check contradicts); `seconds` (the cost).
    """

    integrity: str
    claimed: bool
    recheck: dict | None
    mismatches: list[Mismatch]
    seconds: float

    @property
    def certified(self) -> bool:
        """True only if the re-check passed and the file claims nothing it contradicts."""
        return bool(self.recheck and self.recheck["certified"] and not self.mismatches)

    def failed_checks(self) -> list[str]:
        checks = (self.recheck or {}).get("checks", {})
        return [k for k, v in checks.items() if not v.get("ok", False)]

    def error_text(self, source: str) -> str:
        found = "; ".join(m.text() for m in self.mismatches)
        return f"{source}: the file's claims do not hold ({found})"


def _short(value: Any) -> str:
    text = (f"{value:.6g}" if isinstance(value, float) else value if isinstance(value, str)
            else repr(value))
    return text if len(text) <= 120 else text[:117] + "..."


def _close(a: Any, b: Any) -> bool:
    try:
        a, b = float(a), float(b)
    except (TypeError, ValueError):
        return False
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    if math.isinf(a) or math.isinf(b):
        return a == b
    return abs(a - b) <= MARGIN_RTOL * max(abs(a), abs(b)) + 1e-12


def compare(art: dict, rc: dict | None) -> list[Mismatch]:
    """Each claim of `art` that the re-check `rc` contradicts (None: unsolved, not checked).

    Compared: `certificate.certified`; `certificate.margin` (and `margin_grid`,
    `margin_between`); every `certificate.checks.<name>.ok` the file states; the re-derived
    fields (`system.*`, `regions.L`, `regions.l`, `approximation.slope`/`offset`, `rho.*`);
    `uncertainty.containment.contained`; the stated bounds (`STATED_BOUNDS`: max |K|,
    cond Q, the region's reach and extents, max |r~| on E); and whether the sampled check
    found violations (`certificate.sampled`).
    """
    cert = art["certificate"]
    claimed = bool(cert["certified"])
    if rc is None:
        return [Mismatch("certificate.certified", True, False)] if claimed else []
    out = []
    if not claimed and rc["certified"] and _stored_sampled_failed(art):
        pass  # the file's own, larger sampled check found violations this one missed
    elif claimed != bool(rc["certified"]):
        failed = [k for k, v in rc.get("checks", {}).items() if not v["ok"]]
        out.append(Mismatch("certificate.certified", claimed,
                            f"{rc['certified']} (failed: {', '.join(failed)})" if failed
                            else rc["certified"]))
    for key in ("margin", "margin_grid", "margin_between"):
        said = cert.get(key)
        if isinstance(said, float) and math.isnan(said):
            continue  # no margin stated (a hand-written file): no claim to compare
        if key in cert and key in rc and not _close(said, rc[key]):
            out.append(Mismatch(f"certificate.{key}", cert[key], rc[key]))
    stored_checks = cert.get("checks") if isinstance(cert.get("checks"), dict) else {}
    for name, check in rc.get("checks", {}).items():
        said = stored_checks.get(name)
        if not (isinstance(said, dict) and "ok" in said):
            continue
        # a sampled check with fewer samples may miss violations the file found: only a
        # claim of none, contradicted, is a mismatch there
        sampled = name.startswith("sampled")
        if (bool(said["ok"]) and not check["ok"]) or (
                not sampled and bool(said["ok"]) != bool(check["ok"])):
            out.append(Mismatch(f"certificate.checks.{name}.ok", said["ok"], check["ok"]))
    for field, check in rc.get("rederived", {}).items():
        if not check["ok"]:
            out.append(Mismatch(field, None,
                                f"differs by {_short(check['value'])} from the value "
                                f"re-derived from path.speed, regions.edges and "
                                f"approximation"))
    out += _stated_bounds(cert, rc)
    stored = art["uncertainty"].get("containment")
    if isinstance(stored, dict) and "contained" in stored and "containment" in rc:
        found = rc["containment"].get("contained")
        if [bool(x) for x in stored["contained"]] != [bool(x) for x in (found or [])]:
            out.append(Mismatch("uncertainty.containment.contained", stored["contained"],
                                found))
    return out + _sampled_claims(cert, rc)


def _sampled_claims(cert: dict, rc: dict) -> list[Mismatch]:
    """A file's claim of no sampled violation (overall, or inside E) that the re-check's own
    sampled check contradicts."""
    out = []
    said, found = cert.get("sampled"), rc.get("sampled")
    if isinstance(said, dict) and isinstance(found, dict):
        for where in ("inside", None):
            s = said.get(where) if where else said
            f = found.get(where) if where else found
            if isinstance(s, dict) and isinstance(f, dict) and "violations" in s:
                if s["violations"] == 0 and f.get("violations") != 0:
                    key = "certificate.sampled" + (f".{where}" if where else "") + ".violations"
                    out.append(Mismatch(key, s["violations"], f.get("violations")))
    return out


# The bounds a file states about its gains and region, each re-derived by the re-check.
STATED_BOUNDS = ("max_abs_K", "cond_Q", "region.reach", "region.extents",
                 "region.max_abs_r_tilde_bound")


def _stated_bounds(cert: dict, rc: dict) -> list[Mismatch]:
    """Each bound of `STATED_BOUNDS` that the file states and the re-check finds otherwise."""
    out = []
    for key in STATED_BOUNDS:
        said, found = cert, rc
        for part in key.split("."):
            said = said.get(part) if isinstance(said, dict) else None
            found = found.get(part) if isinstance(found, dict) else None
        if said is None or found is None:
            continue  # not stated (an older or hand-written file), or not re-derived
        said_v = np.atleast_1d(np.asarray(said, dtype=float))
        found_v = np.atleast_1d(np.asarray(found, dtype=float))
        if said_v.shape != found_v.shape or not all(
                _close(float(a), float(b)) for a, b in zip(said_v, found_v)):
            out.append(Mismatch(f"certificate.{key}", said, found))
    return out


def _stored_sampled_failed(art: dict) -> bool:
    """Whether the file records a failed sampled check (which a smaller one may not see)."""
    checks = art["certificate"].get("checks")
    return isinstance(checks, dict) and any(
        name.startswith("sampled") and isinstance(c, dict) and c.get("ok") is False
        for name, c in checks.items())


def check_artifact(art: dict, sample_points: int | None = None, seed: int = 0) -> CheckResult:
    """Re-derive and re-check a validated artifact and compare it with its claims.

    **Arguments:** `art`: from `load_artifact`; `sample_points`: samples of the sampled
    Lyapunov check (default the file's `parameters.sample_points`, else 100 000); `seed`.

    **Raises:** `ArtifactError` when the re-derivation itself cannot run (a bad setting).
    """
    import synthesis  # numpy re-check; imported here so that `pwapv --help` stays light

    t0 = time.perf_counter()
    cert = art["certificate"]
    rc = None
    if cert.get("solved", True):
        dense = art["parameters"].get("dense_factor", 10)
        dense = dense if isinstance(dense, int) and 10 <= dense <= 100 else 10
        rc = synthesis.recheck(art, dense, sample_points=sample_points, seed=seed)
    if rc is not None and rc["certified"] and _stored_sampled_failed(art):
        # never "certified" where the file's own sampled check saw a violation
        rc = dict(rc, certified=False, checks={**rc["checks"], "sampled_as_recorded": {
            "ok": False, "value": "the file's sampled check (more samples) found violations"}})
    return CheckResult(integrity=integrity_status(art), claimed=bool(cert["certified"]),
                       recheck=rc, mismatches=compare(art, rc),
                       seconds=time.perf_counter() - t0)


def report_recheck(res: CheckResult) -> dict:
    """The re-check as `pwapv_jax.report_section(recheck=...)` takes it: the re-check's dict
    with `certified` from this check and the contradicted fields as `mismatches`."""
    rc = dict(res.recheck or {"margin": float("nan"), "checks": {}})
    rc["certified"] = res.certified
    rc["mismatches"] = [m.field for m in res.mismatches]
    return rc


def integrity_text(art: dict) -> str:
    status = integrity_status(art)
    if status == "intact":
        return f"integrity intact (written by pwapv {art['integrity']['pwapv_version']})"
    if status == "absent":
        return ("no integrity field (an older file): accidental changes cannot be detected; "
                "only the re-check counts")
    return (f"modified after synthesis: its content no longer matches the SHA-256 that "
            f"pwapv {art['integrity']['pwapv_version']} wrote")


def summary_text(res: CheckResult) -> str:
    """One line: certified / NOT certified with the margin and the sampled check."""
    rc = res.recheck
    if rc is None:
        return "NOT certified (the synthesis was not solved; no gains to check)"
    parts = [f"margin {rc['margin']:+.3e} on the dense grid"]
    s = rc.get("sampled")
    if isinstance(s, dict) and "inside" in s:
        parts.append(f"sampled V̇ ≤ −αV inside E: {s['inside']['violations']:,} of "
                     f"{s['inside']['samples']:,} violated")
    elif isinstance(s, dict):
        parts.append(f"sampled V̇ ≤ −αV: {s['violations']:,} of {s['checks']:,} checks "
                     f"violated")
    if res.certified:
        return "certified (re-checked: " + "; ".join(parts) + ")"
    failed = res.failed_checks()
    return ("NOT certified" + (f" (failed: {', '.join(failed)})" if failed else "")
            + "; " + "; ".join(parts))


def trusted_certificate(args: argparse.Namespace, command: str, artifact: dict,
                        source: str) -> bool:
    """The loaders' rule: whether `artifact` may be used as certified.

    A file that does not claim `certified` is used as not certified (the caller notes it).
    A claim is re-checked (`check_artifact` with `LOADER_SAMPLES` samples); a claim the
    re-check contradicts raises. A file modified after synthesis says so either way.

    **Raises:** `ArtifactError` (exit 2) naming each field whose claim does not hold.
    """
    status = integrity_status(artifact)
    if status == "modified after synthesis":
        warn(f"--controller '{source}': {integrity_text(artifact)}; it is re-checked, "
             f"not trusted")
    if not artifact["certificate"]["certified"]:
        return False
    try:
        res = check_artifact(artifact, sample_points=LOADER_SAMPLES)
    except ArtifactError as err:
        raise ArtifactError(f"--controller '{source}': {err}") from None
    if res.mismatches:
        raise ArtifactError(res.error_text(f"--controller '{source}'"))
    note(args, command, f"certificate re-checked in {res.seconds:.1f} s: {summary_text(res)}")
    return res.certified


def run_check(args: argparse.Namespace) -> int:
    """`pwapv check CONTROLLER [--samples N] [--pwq]`: re-derive and re-check a controller file.

    With `--pwq`, also the piecewise-quadratic analysis of the law up to theta = +-pi
    (`pwq_lines`); then 0 needs both certified.

    **Returns:** 0 if certified (the re-check passed and every claim holds), 3 if the file
    honestly says not certified. **Raises:** `ArtifactError` (exit 2) for a file that is not
    a controller or whose claims do not hold, naming each field.
    """
    samples = getattr(args, "samples", None)
    if samples is not None and not (isinstance(samples, int) and 1 <= samples <= 10**8):
        raise ArtifactError(f"--samples: expected an integer in [1, 1e8], found {samples!r}")
    path = Path(args.controller)
    art = load_artifact(path)
    try:
        res = check_artifact(art, sample_points=samples)
    except ArtifactError as err:
        raise ArtifactError(f"{path}: {err}") from None
    if res.mismatches:
        raise ArtifactError(res.error_text(str(path)))
    lines = [f"pwapv check: {path}: {summary_text(res)}",
             f"  {integrity_text(art)}; re-check took {res.seconds:.1f} s"]
    if res.recheck is not None and verbosity_of(args) > 0:
        for name, c in res.recheck["checks"].items():
            lines.append(f"  {'ok  ' if c['ok'] else 'FAIL'} {name}: {_short(c['value'])}")
    pwq_ok = True
    if getattr(args, "pwq", False):
        try:
            pwq_ok, more = pwq_lines(art, samples, verbose=verbosity_of(args) > 0)
        except ArtifactError as err:
            raise ArtifactError(f"{path}: --pwq: {err}") from None
        lines += more
    for line in lines[:1] if verbosity_of(args) < 0 else lines:
        print(line)
    return EXIT_OK if res.certified and pwq_ok else EXIT_NOT_CERTIFIED


# The points the piecewise-quadratic set must hold besides (+-pi, 0, 0): the targets.
PWQ_POINTS = ((2.9, 0.0, 0.0), (-2.9, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0),
              (0.0, 0.0, 1.9), (0.0, 0.0, -1.9))


def pwq_lines(art: dict, samples: int | None, verbose: bool = False,
              grid_points: int | None = None) -> tuple[bool, list[str]]:
    """`pwapv check --pwq`: the piecewise-quadratic analysis of the file's law up to theta = +-pi.

    Solves `synthesis._pwq.solve_pwq` (Clarabel) for the file's own law and re-checks it in
    numpy (`pwq_recheck`, `samples` or 10^6 samples) on the file's curvature grid (or
    `grid_points`). "certified" is printed only where the re-check passed, and always with
    what it covers (docs/theta-pi.md); the points it names are those the re-check found in D.

    **Returns:** (certified, the lines to print). **Raises:** `ArtifactError` for a file that is
    not a `soeanto` virtual-target controller.
    """
    from synthesis import _pwq

    if art.get("parameters", {}).get("formulation") != "virtual-target":
        raise ArtifactError(f"parameters.formulation = "
                            f"{art.get('parameters', {}).get('formulation')!r}: the "
                            "piecewise-quadratic analysis covers virtual-target controllers only")
    if "integral" in art:
        raise ArtifactError("integral = {...}: the piecewise-quadratic analysis covers the "
                            "3-state law [theta, s1, y1] only, not integral action")
    t0 = time.perf_counter()
    cert = _pwq.solve_pwq(art, contains=PWQ_POINTS, grid_points=grid_points)
    rc = _pwq.pwq_recheck(cert, art, sample_points=samples or 1_000_000)
    head = "  θ₀ = ±π (piecewise-quadratic V, analysis of this law): "
    if rc["certified"]:
        e, s = rc["extents"], rc["sampled"]
        held = ", ".join(name for name, v in rc["holds"].items() if v <= 1.0 + 1e-9)
        out = [head + "certified for the wrapped law's (Carathéodory) solutions on "
               "D = {|θ| ≤ π, V ≤ 1} (re-checked: margin "
               f"{rc['margin']:+.3e} on {rc['dense_points']} curvatures and between; sampled "
               f"V̇ ≤ −αV: {s['violations']:,} of {s['samples']:,} violated; D holds {held}; "
               f"extents θ {e[0]:.4f} rad, s1 {e[1]:.3f} m, y1 {e[2]:.3f} m)",
               "    not for every Filippov solution: (±π, 0, 0) is an equilibrium of the "
               "Filippov inclusion, and a measurement error can hold the robot there "
               "(docs/theta-pi.md)"]
    else:
        failed = [k for k, v in rc["checks"].items() if not v["ok"]]
        out = [head + f"NOT certified (failed: {', '.join(failed)}; solver {cert['solver']} "
               f"{cert['status']}, margin {cert['margin']})"]
    out.append(f"    solve {cert['solver']} {cert['status']} in {cert['wall_time_s']:.1f} s, "
               f"re-check {rc['time_s']:.1f} s, total {time.perf_counter() - t0:.1f} s")
    if verbose:
        for name, c in rc["checks"].items():
            out.append(f"    {'ok  ' if c['ok'] else 'FAIL'} {name}: {_short(c['value'])}")
    return bool(rc["certified"]), out
