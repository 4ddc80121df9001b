"""The motor layers side by side under motor-parameter errors (docs/motor-layer.md).

The same pairs (Sobol initial conditions × seeded random profiles, actuator level, exact
derivatives, k_vel = 3, k_torque = 1 1/s as experiments/sweep-vt-actuator.toml) for the
certified virtual-target controller (tests/data/thesis_vt_controller.json) and the Soeanto
baseline, each with the thesis's voltage law (5.31) and with the PI current loop, on the
design robot and with R_a +10 %, R_a −10 %, K_m −10 %, L_a +10 %. Integrated by exp-motor,
which integrates the motor's electrical pole exactly under both layers.

    python experiments/motor_layer.py [--ics 16] [--profiles 4] [--t-final 200] [--dt 0.02]
        [--motor-laws thesis,current-loop] [--laws "virtual target,Soeanto"]
        [--cases "design,R_a +10 %"] [--control-rate 20 [--control-delay 1]]

With `--control-rate` the outer law is digital: computed at that rate from the state and
held (the voltages under (5.31), the torques over the current loop, which acts on them in
continuous time), `--control-delay 1` applying each output one sample late.
"""

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import numpy as np


jax.config.update("jax_enable_x64", True)

import pwapv  # noqa: E402
import pwapv_jax as pj  # noqa: E402


CASES = {"design": {}, "R_a +10 %": {"R_a": 0.1}, "R_a -10 %": {"R_a": -0.1},
         "K_m -10 %": {"K_m": -0.1}, "L_a +10 %": {"L_a": 0.1}}
ARTIFACT = Path(__file__).parent.parent / "tests" / "data" / "thesis_vt_controller.json"


def loops(art, motor_law: str, bandwidth: float):
    """{name: loop} of both laws at the actuator level with the motor layer `motor_law`."""
    plant = pj.Plant.from_artifact(art)
    gains = pj.current_loop_gains(plant, bandwidth)
    return {
        "virtual target": pj.ClosedLoop.from_artifact(
            art, "actuator", "exact", k_vel=3.0, k_torque=1.0, motor_law=motor_law,
            current_gains=gains),
        "Soeanto": pj.SoeantoLoop.build(plant, k_u=3.0, k_r=3.0, k_torque=1.0,
                                        level="actuator", motor_law=motor_law,
                                        current_gains=gains),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ics", type=int, default=16, help="Sobol initial conditions")
    ap.add_argument("--profiles", type=int, default=4, help="random profiles")
    ap.add_argument("--t-final", type=float, default=200.0, help="horizon [s]")
    ap.add_argument("--dt", type=float, default=0.02, help="exp-motor step [s]")
    ap.add_argument("--bandwidth", type=float, default=pj.DEFAULT_CURRENT_BANDWIDTH,
                    help="the current loop's bandwidth [1/s]")
    ap.add_argument("--seed", type=int, default=1000, help="profiles' and Sobol seed")
    ap.add_argument("--motor-laws", default=",".join(pj.MOTOR_LAWS),
                    help="comma-separated motor layers to run (default: both)")
    ap.add_argument("--laws", default="virtual target,Soeanto",
                    help="comma-separated outer laws to run (default: both)")
    ap.add_argument("--cases", default=",".join(CASES),
                    help="comma-separated plant cases to run (default: all)")
    ap.add_argument("--control-rate", type=float, default=None,
                    help="the outer law's rate [Hz] under a zero-order hold (default: "
                         "continuous)")
    ap.add_argument("--control-delay", type=int, default=0, choices=(0, 1),
                    help="samples of delay of the held output (with --control-rate)")
    args = ap.parse_args(argv)
    unknown = [c for c in args.cases.split(",") if c not in CASES]
    if unknown:
        ap.error(f"--cases: unknown {unknown}; expected some of {', '.join(CASES)}")
    cases = {c: CASES[c] for c in args.cases.split(",")}
    art = pwapv.load_artifact(ARTIFACT)
    path = art["path"]
    names, pts = pj.ic_sobol({"theta": (-3.14159, 3.14159), "s1": (-1.0, 1.0),
                              "y1": (-1.0, 1.0)}, args.ics, seed=args.seed)
    assert tuple(names) == ("theta", "s1", "y1")
    x0 = np.asarray(pts)
    profiles = pj.random_profiles(args.profiles, args.seed, args.t_final,
                                  float(path["curvature_min"]), float(path["curvature_max"]),
                                  float(path["curvature_rate_max"]), 6)
    n_pair = len(x0) * args.profiles
    x0s = np.tile(x0, (args.profiles * len(cases), 1))
    pidx = np.tile(np.repeat(np.arange(args.profiles), len(x0)), len(cases))
    perts = pj.draw_perturbations(n_pair * len(cases), 0, {}, "fixed",
                                  control_rate=args.control_rate,
                                  control_delay=args.control_delay)
    values = {k: np.zeros(n_pair * len(cases)) for k in ("R_a", "K_m", "L_a")}
    for j, errors in enumerate(cases.values()):
        for name, e in errors.items():
            values[name][j * n_pair:(j + 1) * n_pair] = e
    perts = dataclasses.replace(perts, **{k: jax.numpy.asarray(v) for k, v in values.items()})
    settings = pj.EvalSettings.make(args.t_final, args.dt, 0.5, 0.05, 0.02, 20.0, True,
                                    method="exp-motor")
    print(f"{len(x0)} initial conditions x {args.profiles} profiles per case, actuator level, "
          f"{args.t_final:g} s, exp-motor dt {args.dt:g} s, current-loop bandwidth "
          f"{args.bandwidth:g} 1/s; outer law "
          + ("continuous" if args.control_rate is None else
             f"at {args.control_rate:g} Hz, delay {args.control_delay} sample(s)")
          + "; converged fraction (s1 included):", flush=True)
    rows = {}
    motor_laws = args.motor_laws.split(",")
    by_law = {m: loops(art, m, args.bandwidth) for m in motor_laws}
    for name in args.laws.split(","):
        for motor_law in motor_laws:
            t0 = time.perf_counter()
            m = pj.evaluate(by_law[motor_law][name], profiles, x0s, pidx, settings,
                            chunk_size=len(x0s), perturbations=perts)
            conv = np.asarray(m["converged"]).reshape(len(cases), n_pair)
            failed = np.asarray(m["failed"]).reshape(len(cases), n_pair)
            rows[name, motor_law] = conv.mean(axis=1), failed.mean(axis=1)
            print(f"  {name}, {motor_law} ({time.perf_counter() - t0:.0f} s): converged "
                  + ", ".join(f"{c} {v:.3f}" for c, v in zip(cases, conv.mean(axis=1),
                                                             strict=True)), flush=True)
    print(f"\n{'law':16s} {'motor layer':13s} " + " ".join(f"{c:>10s}" for c in cases))
    for (name, motor_law), (conv, failed) in rows.items():
        print(f"{name:16s} {motor_law:13s} " + " ".join(f"{v:10.3f}" for v in conv))
    print("\nfailed (non-finite) fraction:")
    for (name, motor_law), (conv, failed) in rows.items():
        print(f"{name:16s} {motor_law:13s} " + " ".join(f"{v:10.3f}" for v in failed))


if __name__ == "__main__":
    main()
