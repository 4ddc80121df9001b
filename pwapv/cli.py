"""The `pwapv` command line.

Each subcommand's module is imported only when it runs, so that `pwapv --help` imports
neither cvxpy nor JAX. Commands that run JAX get float64 here, once (`enable_x64`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from ._startup import enable_x64


JAX_COMMANDS = ("simulate", "reproduce", "sweep", "tune")


def _add_synthesize(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synthesize",
        help="PWA fit, uncertainty bounds and PWAPV LMI synthesis; writes a controller artifact",
        description="Run problems 3.1, 3.2 and 5.1 and re-check the certificate in numpy.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("config", nargs="?", help="synthesis TOML file")
    src.add_argument("--preset", help="a built-in configuration, e.g. 'thesis'")
    p.add_argument("--formulation", help="override [lmi] formulation")
    p.add_argument("--out", required=True, help="path of the pwapv-controller/1 JSON to write")
    p.add_argument("--quiet", action="store_true", help="print only the one-line outcome")
    p.set_defaults(handler=_run_synthesize)


def _run_synthesize(args: argparse.Namespace) -> int:
    from ._synthesize import run_synthesize

    return run_synthesize(args)


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate the closed loop of a controller artifact")
    p.add_argument("--controller", required=True, help="pwapv-controller/1 JSON")
    p.add_argument("--profile", required=True,
                   help='curvature profile JSON {"t": [...], "c": [...]}')
    p.add_argument("--level", choices=("kinematic", "dynamic", "actuator"), default="kinematic")
    p.add_argument("--x0", required=True, help='initial state, "theta,s1,y1[,...]"')
    p.add_argument("--t-final", type=float, default=200.0, help="final time [s]")
    p.add_argument("--derivatives", choices=("thesis", "exact"), default="thesis")
    p.add_argument("--out", required=True, help="npz file to write")
    p.add_argument("--saturation", type=float, default=None, metavar="VOLTS",
                   help="clip the motor voltages to ±VOLTS (actuator level; off by default)")
    p.add_argument("--integrator", choices=("tsit5", "rk4"), default="tsit5",
                   help="adaptive diffrax Tsit5 (reference, default) or fixed-step RK4")
    p.add_argument("--dt", type=float, default=0.01, help="RK4 step [s] (default 0.01)")
    p.add_argument("--dt-save", type=float, default=0.1,
                   help="sampling interval of the output [s] (default 0.1)")
    p.add_argument("--k-vel", type=float, default=None, metavar="GAIN",
                   help="backstepping gain [1/s] on the velocity errors u-u_des, r-r_des "
                        "(default: the thesis's alpha/2)")
    p.add_argument("--k-torque", type=float, default=None, metavar="GAIN",
                   help="backstepping gain [1/s] on the torque errors (default: alpha/2)")
    p.set_defaults(handler=_run_simulate)


def _run_simulate(args: argparse.Namespace) -> int:
    from ._simulate import run_simulate

    return run_simulate(args)


def _add_reproduce(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="reproduce the thesis's chapter 6 on the built-in preset")
    p.add_argument("--out", default="reproduce-out", help="output folder")
    p.set_defaults(handler=_run_reproduce)


def _run_reproduce(args: argparse.Namespace) -> int:
    from ._reproduce import run_reproduce

    return run_reproduce(args)


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="batched closed-loop evaluation over initial conditions x "
                                     "profiles, written chunk by chunk to netCDF")
    p.add_argument("config", help="sweep TOML file (see experiments/sweep.toml)")
    p.add_argument("--controller", required=True, help="pwapv-controller/1 JSON")
    p.add_argument("--out", required=True, help="results netCDF file")
    p.add_argument("--resume", action="store_true", help="continue an interrupted sweep")
    p.set_defaults(handler=_run_sweep)


def _run_sweep(args: argparse.Namespace) -> int:
    from ._sweep import run_sweep

    return run_sweep(args)


def _add_tune(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tune", help="search alpha, mu, eps against the measured converged "
                                    "fraction (Optuna, resumable)")
    p.add_argument("config", help="tune TOML file (see experiments/tune.toml)")
    p.add_argument("--trials", type=int, default=100, help="number of finished trials wanted")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    p.add_argument("--out", required=True, help="study folder (journal, results, plots)")
    p.set_defaults(handler=_run_tune)


def _run_tune(args: argparse.Namespace) -> int:
    from ._tune import run_tune

    return run_tune(args)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `pwapv` with every subcommand."""
    parser = argparse.ArgumentParser(prog="pwapv", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_synthesize, _add_simulate, _add_reproduce, _add_sweep, _add_tune):
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `pwapv` console script; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in JAX_COMMANDS:
        enable_x64()
    try:
        return int(args.handler(args) or 0)
    except ValueError as err:
        # Configuration, profile and artifact errors are ValueErrors with a complete message;
        # the user needs that message, not a traceback.
        print(f"pwapv {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pwapv {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
