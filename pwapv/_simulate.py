"""`pwapv simulate`: one closed-loop trajectory of a controller artifact, written as npz."""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import pwapv_jax as pj
from pwapv_contract import (
    artifact_hash,
    ArtifactError,
    check_memory,
    check_steps,
    DEFAULT_MAX_MEMORY_GB,
    DEFAULT_MAX_STEPS,
    divides,
    limit_value,
    load_artifact,
    state_bound,
    state_bound_text,
)

from ._check import trusted_certificate
from ._console import note, VERBOSE, verbosity_of, warn
from ._errors import InputError, NotCertified, SolverFailure
from ._outputs import check_output_file, claim_output_file
from ._sweep_config import MAX_GAIN, MAX_VOLTAGE


_PI_TERM = re.compile(r"^([+-]?)(\d+(?:\.\d*)?|\.\d+)?\*?pi(?:/(\d+(?:\.\d*)?))?$")

# Bounds on --x0 (`pwapv_contract.state_bound`): |theta| <= 10 pi rad, every other entry
# <= 1e3 in its unit; an angle error beyond ten turns or a distance beyond 1 km is a typo.
# Memory per output sample [bytes]: t, up to 7 states, 2 inputs, region, r_des, c and the
# saturation flag in float64, held about four times (device, host, npz buffer, file).
BYTES_PER_SAMPLE = 4 * 8 * 14


def _number(token: str) -> float:
    """`token` as a float; also `pi`, `-pi/2`, `0.5pi`, `2*pi/3`. **Raises:** `ValueError`
    with the reason."""
    token = token.strip().lower()
    if not token.isascii():  # float() reads other scripts' digits too (e.g. full-width)
        raise ValueError("is not a number in ASCII digits")
    try:
        return float(token)
    except ValueError:
        pass
    match = _PI_TERM.match(token.replace(" ", ""))
    if match is None:
        raise ValueError("is not a number")
    sign = -1.0 if match.group(1) == "-" else 1.0
    factor = float(match.group(2)) if match.group(2) else 1.0
    divisor = float(match.group(3)) if match.group(3) else 1.0
    if divisor == 0:
        raise ValueError("divides by zero")
    return sign * factor * math.pi / divisor


def parse_x0(text: str, state_names: tuple[str, ...]) -> np.ndarray:
    """Parse `--x0`: 3 kinematic values "theta,s1,y1" or the level's full state.

    **Arguments:** `text`: comma-separated numbers, which may be written as `pi`, `-pi/2`,
    `0.5pi`; `state_names`: the level's state layout (the last three are theta, s1, y1).

    **Returns:** the values. **Raises:** `InputError` (a `ValueError`) naming the entry, its
    value and the expected layout or bound (`state_bound`: |theta| <= 10 pi rad, every other
    entry <= 1e3 in its unit).
    """
    full = ",".join(state_names)
    layout = "\"theta,s1,y1\"" + (f" or \"{full}\"" if len(state_names) > 3 else "")
    values = []
    for k, tok in enumerate(text.split(",")):
        try:
            values.append(_number(tok))
        except ValueError as why:
            raise InputError(f"--x0: entry {k + 1} ({tok.strip()!r}) {why}; expected "
                             f"{layout}") from None
    if len(values) not in (3, len(state_names)):
        raise InputError(f"--x0: expected 3 values \"theta,s1,y1\" or {len(state_names)} "
                         f"values \"{full}\", found {len(values)}")
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"--x0: values must be finite, found {text!r}")
    names = state_names[-len(values):]
    for k, (name, v) in enumerate(zip(names, values, strict=True)):
        if abs(v) > state_bound(name):
            raise InputError(f"--x0: entry {k + 1} ({name} = {v:g}) is outside "
                             f"{state_bound_text(name)}")
    return np.asarray(values, dtype=float)


@dataclasses.dataclass(frozen=True)
class SimulateRequest:
    """The checked options of one `pwapv simulate` run (times in s, voltage in V, gains in
    1/s; None means the default: no saturation, the thesis's alpha/2 gains)."""

    level: str
    x0: np.ndarray
    t_final: float
    dt: float
    dt_save: float
    integrator: str
    derivatives: str
    saturation: float | None
    k_vel: float | None
    k_torque: float | None
    out: Path
    dead_zone: float | None = None
    motor_law: str = "thesis"
    control_rate: float | None = None
    control_delay: int = 0
    estimate_gains: float | None = None
    torque_budget: float | None = None


def _positive(option: str, value, what: str, allow_none: bool = False,
              high: float | None = None) -> float | None:
    if value is None and allow_none:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float("nan")
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{option}: expected a positive, finite {what}, found {value}")
    if high is not None and v > high:  # the sweep config's stated range of the same key
        raise InputError(f"{option}: expected a positive, finite {what} <= {high:g}, found "
                         f"{value}")
    return v


def _check_fixed_step(t_final: float, dt: float, dt_save: float, max_steps: int) -> None:
    """The time grid of a fixed-step integrator: --dt [s] divides --dt-save and --t-final
    [s], and gives at most `max_steps` steps. **Raises:** `InputError` naming the option."""
    if divides(dt, dt_save) is None:  # checked here too, so that it fails before loading
        raise InputError(f"--dt: expected a fixed step that divides --dt-save = "
                         f"{dt_save:g} s, found {dt:g} s")
    check_steps(t_final / dt, f"--t-final {t_final:g} s / --dt {dt:g} s", max_steps,
                hint="raise --dt or shorten --t-final")
    if divides(dt, t_final) is None:  # else the last step would overshoot t_final
        raise InputError(f"--t-final: expected a multiple of the fixed step --dt = {dt:g} s, "
                         f"found {t_final:g} s")


def _torque_layers(args: argparse.Namespace, level: str) -> dict:
    """--estimate-gains [1/s²] and --torque-budget [N m], checked (None where not given).

    **Raises:** `InputError` for a value that is not positive and finite, or either at the
    kinematic level (they act in the torque law)."""
    out = {"estimate_gains": _positive("--estimate-gains", getattr(args, "estimate_gains", None),
                                       "gain [1/s^2]", allow_none=True, high=MAX_GAIN),
           "torque_budget": _positive("--torque-budget", getattr(args, "torque_budget", None),
                                      "torque [N m]", allow_none=True, high=1e3)}
    for key, value in out.items():
        if value is not None and level == "kinematic":
            raise InputError(f"--{key.replace('_', '-')}: acts in the torque law: expected "
                             f"--level dynamic or actuator, found 'kinematic'")
    return out


def check_request(args: argparse.Namespace, state_names: tuple[str, ...]) -> SimulateRequest:
    """Every option of `args` checked, before anything slow, so that a typo fails at once.

    **Raises:** `InputError` naming the option, its value and what is allowed.
    """
    level = args.level
    x0 = parse_x0(args.x0, state_names)
    t_final = _positive("--t-final", args.t_final, "time [s]")
    dt = _positive("--dt", getattr(args, "dt", 0.01), "step [s]")
    dt_save = _positive("--dt-save", getattr(args, "dt_save", 0.1), "sampling interval [s]")
    if dt_save > t_final:
        raise InputError(f"--dt-save: expected a sampling interval <= --t-final = {t_final:g} s, "
                         f"found {dt_save:g} s")
    max_memory = limit_value(getattr(args, "max_memory", None), "--max-memory",
                             DEFAULT_MAX_MEMORY_GB)
    max_steps = limit_value(getattr(args, "max_steps", None), "--max-steps",
                            DEFAULT_MAX_STEPS, integer=True)
    samples = t_final / dt_save
    check_memory(samples * BYTES_PER_SAMPLE, f"--t-final {t_final:g} s / --dt-save "
                 f"{dt_save:g} s = {samples:.3g} output samples", max_memory,
                 hint="raise --dt-save or shorten --t-final")
    if (getattr(args, "integrator", None) or "tsit5") != "tsit5":
        _check_fixed_step(t_final, dt, dt_save, max_steps)
    saturation = _positive("--saturation", getattr(args, "saturation", None), "voltage [V]",
                           allow_none=True, high=MAX_VOLTAGE)
    if saturation is not None and level != "actuator":
        warn(f"--saturation only acts at the actuator level; level '{level}' ignores it")
        saturation = None
    dead_zone = getattr(args, "dead_zone", None)
    if dead_zone is not None:
        if not (math.isfinite(dead_zone) and 0 <= dead_zone <= MAX_VOLTAGE):
            raise InputError(f"--dead-zone: expected a width in [0, {MAX_VOLTAGE:g}] V, found "
                             f"{dead_zone}")
        if level != "actuator":
            raise InputError(f"--dead-zone: acts on the voltages: expected --level actuator, "
                             f"found {level!r}")
    integrator = getattr(args, "integrator", None) or "tsit5"
    if integrator == "exp-motor" and level != "actuator":
        raise InputError(f"--integrator exp-motor: integrates the motor currents: expected "
                         f"--level actuator, found {level!r}")
    motor_law = getattr(args, "motor_law", None) or "thesis"
    if motor_law != "thesis":
        if level != "actuator":
            raise InputError(f"--motor-law {motor_law}: acts on the voltages: expected "
                             f"--level actuator, found {level!r}")
    gains = {key: _positive(f"--{key.replace('_', '-')}", getattr(args, key, None),
                            "gain [1/s]", allow_none=True, high=MAX_GAIN)
             for key in ("k_vel", "k_torque")}
    gains.update(_torque_layers(args, level))
    control = _check_control(args, integrator, dt, dt_save)
    out = check_output_file(args.out, force=getattr(args, "force", False), suffix=".npz")
    return SimulateRequest(level=level, x0=x0, t_final=t_final, dt=dt, dt_save=dt_save,
                           integrator=integrator,
                           derivatives=args.derivatives, saturation=saturation, out=out,
                           dead_zone=dead_zone, motor_law=motor_law, **control, **gains)


def _check_control(args: argparse.Namespace, integrator: str, dt: float, dt_save: float
                   ) -> dict:
    """--control-rate [Hz] and --control-delay [samples]: the law under a zero-order hold
    needs a fixed step that divides its period, which divides --dt-save (each output sample
    is a control instant). **Raises:** `InputError` naming the option."""
    rate = getattr(args, "control_rate", None)
    delay = getattr(args, "control_delay", None) or 0
    if rate is None:
        if delay:
            raise InputError(f"--control-delay {delay}: expected --control-rate (the delay is "
                             f"one sample of the hold)")
        return {}
    if not (math.isfinite(rate) and 0 < rate <= 1e6):
        raise InputError(f"--control-rate: expected a rate in (0, 1e6] Hz, found {rate}")
    if integrator == "tsit5":
        raise InputError("--control-rate: holds the law over fixed steps: expected "
                         "--integrator rk4, exp-motor or dopri8, found tsit5")
    period = 1.0 / rate
    if divides(dt, period) is None or divides(period, dt_save) is None:
        raise InputError(f"--control-rate: expected a period 1/rate that is a multiple of "
                         f"--dt = {dt:g} s and divides --dt-save = {dt_save:g} s, found "
                         f"{rate:g} Hz (period {period:.6g} s)")
    return {"control_rate": float(rate), "control_delay": int(delay)}


def _load(args: argparse.Namespace, req: SimulateRequest):
    """The profile, the artifact and the closed loop; warnings for a profile the design does
    not cover. **Raises:** `InputError`, `ArtifactError`, `NotCertified`."""
    profile = pj.load_profile(args.profile)
    artifact = load_artifact(args.controller)
    if not trusted_certificate(args, "simulate", artifact, args.controller):
        text = "the controller artifact is not certified (certificate.certified = false)"
        if getattr(args, "require_certified", False):
            raise NotCertified(f"--controller '{args.controller}': {text}, and "
                               f"--require-certified was given")
        note(args, "simulate", text)
    path = artifact["path"]
    for problem in pj.check_limits(profile, path["curvature_min"], path["curvature_max"],
                                   path["curvature_rate_max"]):
        warn(f"the profile {problem}; the controller's design does not cover it")
    try:
        loop = pj.ClosedLoop.from_artifact(artifact, req.level, req.derivatives, req.k_vel,
                                           req.k_torque, req.saturation, req.dead_zone,
                                           motor_law=req.motor_law,
                                           estimate_gains=req.estimate_gains,
                                           torque_budget=req.torque_budget)
    except ArtifactError as err:  # the loader checks the format; this, the numbers
        raise ArtifactError(f"--controller '{args.controller}': {err}") from None
    except ValueError as err:  # a layer the controller's design does not allow
        raise InputError(f"--controller '{args.controller}': {err}") from None
    if req.control_rate is not None:
        loop = loop.perturbed(pj.Perturbation.make(control_rate=req.control_rate,
                                                   control_delay=req.control_delay))
    plant = loop.plant
    if loop.saturate and req.integrator in pj.EXPLICIT_METHODS:  # --saturation or --dead-zone
        # While a voltage is clipped, R_a·i is no longer cancelled: the electrical pole
        # −R_a/L_a returns, and an explicit method is stable only for dt·R_a/L_a within its
        # real stability interval (2.785 for RK4).
        pole = float(plant.R_a / plant.L_a)
        bound = pj.real_stability(req.integrator)
        if req.dt * pole > bound:
            warn(f"with --saturation the motor pole −R_a/L_a = {-pole:.3g} 1/s is not "
                 f"cancelled while clipping; {req.integrator.upper()} needs dt < "
                 f"{bound / pole:.2g} s "
                 f"(dt = {req.dt:g}); consider --integrator exp-motor")
    if (req.control_rate is not None and req.level == "actuator"
            and loop.motor_law == "thesis" and req.integrator in pj.EXPLICIT_METHODS):
        pole = float(plant.R_a / plant.L_a)  # a held voltage cancels nothing
        bound = pj.real_stability(req.integrator)
        if req.dt * pole > bound:
            warn(f"with --control-rate a held voltage leaves the motor pole -R_a/L_a = "
                 f"{-pole:.3g} 1/s uncancelled; {req.integrator.upper()} needs dt < "
                 f"{bound / pole:.2g} s (dt = {req.dt:g}); consider --integrator exp-motor")
    if loop.motor_law == "current-loop" and req.integrator in pj.EXPLICIT_METHODS:
        # the current loop keeps the motor's pole, raised by k_p
        pole = float((plant.R_a + loop.current_gains[0]) / plant.L_a)
        bound = pj.real_stability(req.integrator)
        if req.dt * pole > bound:
            warn(f"with --motor-law current-loop the motor keeps its pole "
                 f"-(R_a + k_p)/L_a = {-pole:.3g} 1/s; {req.integrator.upper()} needs dt < "
                 f"{bound / pole:.2g} s (dt = {req.dt:g}); consider --integrator exp-motor")
    return profile, artifact, loop


def _integrate(req: SimulateRequest, loop, profile):
    """The trajectory. **Raises:** `InputError` for a --dt that does not divide --dt-save,
    `SolverFailure` when the integrator does not reach t_final."""
    traj = pj.simulate(loop, profile, jnp.asarray(req.x0), req.t_final,
                       dt_save=req.dt_save, method=req.integrator, dt=req.dt)
    if not bool(traj.success):
        why = ("non-finite state" if req.integrator != "tsit5" else
               "step budget exhausted, typically because the state slides along a region "
               "facet, where the discontinuous field makes adaptive steps collapse, or a "
               "non-finite state")
        raise SolverFailure(f"the {req.integrator} integrator did not reach t = "
                            f"{req.t_final:g} s ({why}); try the other --integrator, a smaller "
                            f"--dt, a shorter --t-final or a better-conditioned controller")
    return traj


def _write(req: SimulateRequest, traj, state_names, input_names, controller: str) -> None:
    # Written under a temporary name and then renamed: an interrupted write never leaves a
    # truncated file, and with --force the old file survives until the new one is complete.
    tmp = req.out.with_name(f".{req.out.name}.partial")
    try:
        with open(tmp, "wb") as f:
            np.savez(
                f, t=np.asarray(traj.t), x=np.asarray(traj.x),
                state_names=np.asarray(state_names), inputs=np.asarray(traj.inputs),
                input_names=np.asarray(input_names),
                region=np.asarray(traj.region, dtype=np.int64), r_des=np.asarray(traj.r_des),
                c=np.asarray(traj.c), saturated=np.asarray(traj.saturated),
                level=np.asarray(req.level), derivatives=np.asarray(req.derivatives),
                integrator=np.asarray(req.integrator),
                controller_sha256=np.asarray(artifact_hash(controller)))
        tmp.replace(req.out)
    finally:
        tmp.unlink(missing_ok=True)


def report_lines(req: SimulateRequest, traj, state_names, input_names) -> list[str]:
    """The outcome line, then the final state, the peak inputs and the saturation."""
    x_end = np.asarray(traj.x)[-1]
    peaks = np.abs(np.asarray(traj.inputs)).max(axis=0)
    finals = ", ".join(f"{n} = {v:+.4g}" for n, v in zip(state_names, x_end, strict=True))
    peak_text = ", ".join(f"|{n}| = {v:.4g}" for n, v in zip(input_names, peaks, strict=True))
    lines = [f"pwapv simulate: wrote {req.out} ({traj.t.shape[0]} samples, level {req.level}, "
             f"derivatives {req.derivatives}, {req.integrator})",
             f"  final: {finals}", f"  peak inputs (over the samples): {peak_text}"]
    if req.saturation is not None:
        saturated = np.asarray(traj.saturated)
        state = "ACTIVE" if saturated.any() else "never active"
        lines.append(f"  voltage saturation ±{req.saturation:g} V: {state} "
                     f"({100 * float(saturated.mean()):.1f}% of samples)")
    return lines


def run_simulate(args: argparse.Namespace) -> int:
    """`pwapv simulate`: simulate one closed-loop trajectory and write it as npz.

    **Arguments** (from the parser): `controller` artifact path, `profile` JSON path, `level`,
    `x0`, `t_final` [s], `derivatives`, `out` npz path (must end in .npz), and optionally
    `force` (overwrite `out`), `require_certified`, `saturation` [V], `dead_zone` [V],
    `integrator` ("tsit5", "rk4", "exp-motor" or "dopri8"), `dt` [s] (fixed step), `dt_save` [s],
    `k_vel` and `k_torque` [1/s] (backstepping gains; None means the thesis's α/2),
    `verbosity` (-1, 0, 1).

    **Returns:** 0 on success. **Raises:** `InputError` (exit 2) on bad input, before anything
    slow; `NotCertified` (exit 3) under `require_certified`; `SolverFailure` (exit 1) if the
    integrator fails.
    """
    state_names, input_names = pj.LEVELS[args.level]
    req = check_request(args, state_names)
    # one run at a time on --out: a second gets a one-line "in use" error, and the check is
    # repeated under the lock, so a file another run finished meanwhile needs --force
    with claim_output_file(req.out, force=getattr(args, "force", False), suffix=".npz"):
        profile, artifact, loop = _load(args, req)
        traj = _integrate(req, loop, profile)
        # a designed target adds its arc length s to the state
        state_names, input_names = loop.state_names, loop.input_names
        _write(req, traj, state_names, input_names, args.controller)
    lines = report_lines(req, traj, state_names, input_names)
    if verbosity_of(args) >= VERBOSE:
        lines.append(f"  integrator steps: {int(traj.num_steps)}; controller sha256 "
                     f"{artifact_hash(args.controller)}")
    for line in lines[:1] if verbosity_of(args) < 0 else lines:
        print(line)
    return 0
