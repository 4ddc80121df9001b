"""`pwapv simulate`: one closed-loop trajectory of a controller artifact, written as npz."""

import argparse
import math
import re
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import pwapv_jax as pj
from pwapv_contract import artifact_hash, load_artifact


_PI_TERM = re.compile(r"^([+-]?)(\d+(?:\.\d*)?|\.\d+)?\*?pi(?:/(\d+(?:\.\d*)?))?$")


def _number(token: str) -> float:
    token = token.strip().lower()
    try:
        return float(token)
    except ValueError:
        pass
    match = _PI_TERM.match(token.replace(" ", ""))
    if match is None:
        raise ValueError(token)
    sign = -1.0 if match.group(1) == "-" else 1.0
    factor = float(match.group(2)) if match.group(2) else 1.0
    divisor = float(match.group(3)) if match.group(3) else 1.0
    return sign * factor * math.pi / divisor


def parse_x0(text: str, state_names: tuple[str, ...]) -> np.ndarray:
    """Parse `--x0`: 3 kinematic values "theta,s1,y1" or the level's full state.

    Numbers may be written as `pi`, `-pi/2`, `0.5pi`. **Raises:** `ValueError` with the
    expected layout.
    """
    full = ",".join(state_names)
    tokens = [t for t in text.split(",")]
    values = []
    for k, tok in enumerate(tokens):
        try:
            values.append(_number(tok))
        except ValueError:
            raise ValueError(f"--x0: entry {k + 1} ({tok.strip()!r}) is not a number; expected "
                             f"\"theta,s1,y1\" or \"{full}\"") from None
    if len(values) not in (3, len(state_names)):
        raise ValueError(f"--x0: expected 3 values \"theta,s1,y1\" or {len(state_names)} "
                         f"values \"{full}\", found {len(values)}")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"--x0: values must be finite, found {text!r}")
    return np.asarray(values, dtype=float)


def run_simulate(args: argparse.Namespace) -> int:
    """`pwapv simulate`: simulate one closed-loop trajectory and write it as npz.

    **Arguments** (from the parser): `controller` artifact path, `profile` JSON path, `level`,
    `x0`, `t_final` [s], `derivatives`, `out` npz path, and optionally `saturation` [V],
    `integrator` ("tsit5" or "rk4"), `dt` [s] (RK4 step), `dt_save` [s], `k_vel` and
    `k_torque` [1/s] (backstepping gains; None means the thesis's α/2).

    **Returns:** 0 on success. **Raises:** `ValueError` (the CLI prints it) on bad input or if
    the integrator fails.
    """
    level = args.level
    state_names, input_names = pj.LEVELS[level]
    x0 = parse_x0(args.x0, state_names)  # before the slow parts, so a typo fails fast
    t_final = float(args.t_final)
    if not (math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"--t-final: expected a positive number of seconds, found {t_final}")
    saturation = getattr(args, "saturation", None)
    if saturation is not None and not saturation > 0:
        raise ValueError(f"--saturation: expected a positive voltage, found {saturation}")
    if saturation is not None and level != "actuator":
        print(f"pwapv simulate: note: --saturation only acts at the actuator level; level "
              f"'{level}' ignores it", file=sys.stderr)
        saturation = None
    profile = pj.load_profile(args.profile)
    artifact = load_artifact(args.controller)
    path = artifact["path"]
    for problem in pj.check_limits(profile, path["curvature_min"], path["curvature_max"],
                                path["curvature_rate_max"]):
        print(f"pwapv simulate: warning: the profile {problem}; the controller's design does "
              f"not cover it", file=sys.stderr)
    if not artifact["certificate"]["certified"]:
        print("pwapv simulate: note: the controller artifact is not certified "
              "(certificate.certified = false)", file=sys.stderr)

    controller = pj.PWAPVController.from_artifact(artifact)
    plant = pj.Plant.from_artifact(artifact)
    gains = {}
    for key in ("k_vel", "k_torque"):
        value = getattr(args, key, None)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError(f"--{key.replace('_', '-')}: expected a positive gain [1/s], "
                             f"found {value}")
        gains[key] = value
    loop = pj.ClosedLoop.build(controller, plant, level=level, derivatives=args.derivatives,
                            v_max=saturation, **gains)
    integrator = getattr(args, "integrator", None) or "tsit5"
    dt = getattr(args, "dt", None) or 0.01
    dt_save = getattr(args, "dt_save", None) or 0.1
    if loop.saturate and integrator == "rk4":
        # While a voltage is clipped, R_a·i is no longer cancelled: the electrical pole
        # −R_a/L_a returns, and explicit RK4 is stable only for dt·R_a/L_a ≲ 2.78.
        pole = float(plant.R_a / plant.L_a)
        if dt * pole > 2.5:
            print(f"pwapv simulate: warning: with --saturation the motor pole −R_a/L_a = "
                  f"{-pole:.3g} 1/s is not cancelled while clipping; RK4 needs dt < "
                  f"{2.5 / pole:.2g} s (dt = {dt:g}); consider --integrator tsit5",
                  file=sys.stderr)
    traj = pj.simulate(loop, profile, jnp.asarray(x0), t_final, dt_save=dt_save,
                    method=integrator, dt=dt)
    if not bool(traj.success):
        why = ("non-finite state" if integrator == "rk4" else
               "step budget exhausted, typically because the state slides along a region "
               "facet, where the discontinuous field makes adaptive steps collapse, or a "
               "non-finite state")
        raise ValueError(f"the {integrator} integrator did not reach t = {t_final} s ({why}); "
                         f"try the other --integrator, a smaller --dt, a shorter --t-final "
                         f"or a better-conditioned controller")

    out = Path(args.out)
    if out.parent and not out.parent.exists():
        raise ValueError(f"--out: folder '{out.parent}' does not exist")
    saturated = np.asarray(traj.saturated)
    np.savez(
        out,
        t=np.asarray(traj.t), x=np.asarray(traj.x), state_names=np.asarray(state_names),
        inputs=np.asarray(traj.inputs), input_names=np.asarray(input_names),
        region=np.asarray(traj.region, dtype=np.int64), r_des=np.asarray(traj.r_des),
        c=np.asarray(traj.c), saturated=saturated, level=np.asarray(level),
        derivatives=np.asarray(args.derivatives), integrator=np.asarray(integrator),
        controller_sha256=np.asarray(artifact_hash(args.controller)),
    )
    x_end = np.asarray(traj.x)[-1]
    peaks = np.abs(np.asarray(traj.inputs)).max(axis=0)
    finals = ", ".join(f"{n} = {v:+.4g}" for n, v in zip(state_names, x_end, strict=True))
    peak_text = ", ".join(f"|{n}| = {v:.4g}" for n, v in zip(input_names, peaks, strict=True))
    print(f"pwapv simulate: wrote {out} ({traj.t.shape[0]} samples, level {level}, "
          f"derivatives {args.derivatives}, {integrator})")
    print(f"  final: {finals}")
    print(f"  peak inputs: {peak_text}")
    if loop.saturate:
        frac = float(saturated.mean())
        state = "ACTIVE" if saturated.any() else "never active"
        print(f"  voltage saturation ±{saturation:g} V: {state} ({100 * frac:.1f}% of samples)")
    return 0
