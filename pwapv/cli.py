"""The `pwapv` command line: synthesize, simulate, sweep and tune PWAPV path-following
controllers, and reproduce the thesis's chapter 6.

Each subcommand's module is imported only when it runs, so that `pwapv --help` imports
neither cvxpy nor JAX. Commands that run JAX get float64 and the persistent compilation
cache here, once (`enable_x64`, `enable_compilation_cache`).
"""

from __future__ import annotations

import argparse
import re
import shlex
import sys
import textwrap
from collections.abc import Callable, Sequence

from pwapv_contract._limits import DEFAULT_MAX_MEMORY_GB, DEFAULT_MAX_STEPS
from pwapv_contract._version import __version__

from ._cache import ENV_DIR as CACHE_ENV_DIR, JAX_ENV_DIR as CACHE_JAX_ENV_DIR
from ._compare import FORMATS
from ._console import NORMAL, QUIET, VERBOSE, warning_lines
from ._errors import EXIT_CODES_TEXT, EXIT_INTERRUPTED, report_error
from ._startup import enable_x64


JAX_COMMANDS = ("simulate", "reproduce", "sweep", "tune", "robustness")

EPILOG = "\n\n".join(textwrap.fill(t, 90, break_on_hyphens=False) for t in (
    EXIT_CODES_TEXT,
    "-q prints only each command's outcome line (and warnings and errors); -v prints more, and "
    "the traceback of any error. Outputs are never overwritten without --force. The synthesis "
    "presets are listed by `pwapv synthesize --help` (it imports cvxpy, so it takes a few "
    "seconds).",
    f"Compiled XLA programs are kept on disk, so that a repeated command does not compile "
    f"them again: in a subfolder per JAX version of ${CACHE_ENV_DIR}, else of the user's "
    f"cache folder; JAX's own ${CACHE_JAX_ENV_DIR}, when set and ${CACHE_ENV_DIR} is not, is "
    f"used as it is. --no-cache turns the cache off; deleting the folder costs the next run "
    f"only its compilation."))


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown where there is one to show (not for flags, None or required options);
    descriptions and epilogs keep their line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (action.nargs == 0 or action.default in (None, False, argparse.SUPPRESS)
                or action.required or "%(default)" in text):
            return text
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """An argument parser whose help can be completed when, and only when, it is printed.

    `help_hooks` run before the help is formatted: `synthesize --help` imports synthesis
    (cvxpy, seconds) to list its presets there, not at every start of `pwapv`.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.help_hooks: list[Callable[[], None]] = []

    def format_help(self) -> str:
        while self.help_hooks:
            self.help_hooks.pop(0)()
        return super().format_help()


def _verbosity_options(p: argparse.ArgumentParser, top: bool) -> None:
    # The options exist on the top parser and on every subcommand, so that both
    # `pwapv -v simulate ...` and `pwapv simulate -v ...` work. A subcommand's default must be
    # SUPPRESS: otherwise its default would overwrite a value given before the subcommand.
    default = NORMAL if top else argparse.SUPPRESS
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", dest="verbosity", action="store_const", const=QUIET,
                   default=default, help="print only the outcome line, warnings and errors")
    g.add_argument("-v", "--verbose", dest="verbosity", action="store_const", const=VERBOSE,
                   default=default, help="print more, and the traceback of any error")


def _cache_option(p: argparse.ArgumentParser, top: bool) -> None:
    # on the top parser and on each JAX command, as -q/-v, for the same reason
    p.add_argument("--no-cache", dest="no_cache", action="store_true",
                   default=False if top else argparse.SUPPRESS,
                   help=f"compile every program again and store none (the persistent "
                        f"compilation cache lives in ${CACHE_ENV_DIR}, else "
                        f"${CACHE_JAX_ENV_DIR} as it is, else the user's cache folder, "
                        f"e.g. ~/.cache/pwapv)")


def _sub(sub: argparse._SubParsersAction, name: str, **kwargs) -> argparse.ArgumentParser:
    p = sub.add_parser(name, formatter_class=_Formatter, epilog=textwrap.fill(EXIT_CODES_TEXT, 90),
                       **kwargs)
    _verbosity_options(p, top=False)
    if name in JAX_COMMANDS:
        _cache_option(p, top=False)
    return p


def number(text: str) -> float:
    """An argparse type: a number written in ASCII (Python's float() also reads other scripts'
    digits, e.g. full-width ones, which a command line should not)."""
    if not text.isascii():
        raise argparse.ArgumentTypeError(f"expected a number in ASCII digits, found {text!r}")
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, found {text!r}") from None


def integer(text: str) -> int:
    """An argparse type: an integer written in ASCII digits, of at most 18 of them."""
    if not (text.isascii() and re.fullmatch(r"[+-]?[0-9]{1,18}", text.strip())):
        raise argparse.ArgumentTypeError(f"expected an integer of at most 18 ASCII digits, "
                                         f"found {text!r}")
    return int(text)


def _force_option(p: argparse.ArgumentParser, text: str = "overwrite an existing --out file"
                  ) -> None:
    p.add_argument("--force", action="store_true", help=text)


def _certified_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--require-certified", action="store_true",
                   help="exit with code 3 if the controller artifact is not certified "
                        "(certificate.certified = false)")


def _limit_options(p: argparse.ArgumentParser, steps: bool = True) -> None:
    # Checked (positive, finite) by the command; the estimates are made before any work.
    p.add_argument("--max-memory", type=number, default=None, metavar="GB",
                   help=f"refuse a request whose estimated memory is above GB gigabytes "
                        f"(default {DEFAULT_MAX_MEMORY_GB:g})")
    if steps:
        p.add_argument("--max-steps", type=number, default=None, metavar="N",
                       help=f"refuse more than N fixed integration steps per trajectory "
                            f"(default {DEFAULT_MAX_STEPS:.0e})")


def _add_synthesize(sub: argparse._SubParsersAction) -> None:
    p = _sub(sub, "synthesize",
             help="PWA fit, uncertainty bounds and PWAPV LMI synthesis; writes a controller "
                  "artifact",
             description=textwrap.fill("Run problems 3.1, 3.2 and 5.1 and re-check the "
                                       "certificate in numpy. " + PRESET_ADVICE, 90))
    src = p.add_mutually_exclusive_group()
    src.add_argument("config", nargs="?", help="synthesis TOML file (see `pwapv example list`)")
    preset = src.add_argument("--preset", help="a built-in configuration (default: thesis)")
    formulation = p.add_argument("--formulation", help="override [lmi] formulation")
    p.add_argument("--out", required=True, help="path of the pwapv-controller/2 JSON to write")
    _force_option(p)
    p.add_argument("--require-certified", action="store_true",
                   help="exit with code 3 if the synthesized controller is not certified (the "
                        "artifact is still written)")
    _limit_options(p, steps=False)
    p.set_defaults(handler=_run_synthesize)

    def list_choices() -> None:
        import synthesis

        preset.help = (f"a built-in configuration; one of: {', '.join(preset_names())} "
                       f"(default: thesis). {PRESET_ADVICE}")
        formulation.help = f"override [lmi] formulation; one of: " \
                           f"{', '.join(synthesis.FORMULATIONS)}"

    p.help_hooks.append(list_choices)


PRESET_ADVICE = ("Use thesis-vt: the virtual-target design, whose certificate holds "
                 "(re-checked in numpy); thesis-vt-integral is the same design with integral "
                 "action on y1 (state [theta, s1, y1, z], z = integral of y1 dt; certified on "
                 "a smaller region with alpha = 0.005). thesis is the faithful reproduction of "
                 "chapter 6 (not certified; its gains, max |K| about 1.8e7, cannot be "
                 "simulated); thesis-robust is the fixed target's well-conditioned design (not "
                 "certified).")


def preset_names() -> tuple[str, ...]:
    """The names of `synthesis`'s built-in presets (imports synthesis, hence cvxpy)."""
    import synthesis

    # `synthesis` does not export PRESETS (yet); its config module is where they are defined
    presets = getattr(synthesis, "PRESETS", None)
    if presets is None:
        from synthesis._config import PRESETS as presets
    return tuple(presets)


def _run_synthesize(args: argparse.Namespace) -> int:
    from ._synthesize import run_synthesize

    return run_synthesize(args)


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = _sub(sub, "simulate", help="simulate the closed loop of a controller artifact",
             description="Simulate one closed-loop trajectory and write it as npz.")
    p.add_argument("--controller", required=True, help="pwapv-controller JSON (format 2, or 1)")
    p.add_argument("--profile", required=True,
                   help='curvature profile JSON {"t": [...], "c": [...]}')
    p.add_argument("--level", choices=("kinematic", "dynamic", "actuator"), default="kinematic",
                   help="model level of the closed loop")
    p.add_argument("--x0", required=True,
                   help='initial state, "theta,s1,y1" or the level\'s full state; numbers may '
                        'be written as pi, -pi/2, 0.5pi; |theta| <= 10 pi rad, every other '
                        'entry <= 1e3 in its unit')
    p.add_argument("--t-final", type=number, default=200.0, help="final time [s]")
    p.add_argument("--derivatives", choices=("thesis", "exact"), default="thesis",
                   help="derivatives of the backstepping references")
    p.add_argument("--out", required=True, help="npz file to write (its name must end in .npz)")
    _force_option(p)
    _certified_option(p)
    p.add_argument("--saturation", type=number, default=None, metavar="VOLTS",
                   help="clip the motor voltages to ±VOLTS (actuator level; off by default)")
    p.add_argument("--dead-zone", type=number, default=None, metavar="VOLTS",
                   help="symmetric dead-zone of width VOLTS on each motor voltage: no output "
                        "for |V| <= VOLTS, then V -/+ VOLTS (actuator level; off by default)")
    p.add_argument("--integrator", choices=("tsit5", "rk4", "exp-motor", "dopri8"),
                   default="tsit5",
                   help="adaptive diffrax Tsit5 (reference), fixed-step RK4, fixed-step "
                        "exp-motor (actuator level: exact motor pole while a voltage is "
                        "clipped, so dt = 0.01 s works with --saturation), or fixed-step "
                        "8th-order dopri8 (13 field evaluations a step, for large steps)")
    p.add_argument("--dt", type=number, default=0.01,
                   help="fixed step [s] (rk4, exp-motor, dopri8)")
    p.add_argument("--dt-save", type=number, default=0.1,
                   help="sampling interval of the output [s]")
    p.add_argument("--k-vel", type=number, default=None, metavar="GAIN",
                   help="backstepping gain [1/s] on the velocity errors u-u_des, r-r_des "
                        "(default: the thesis's alpha/2)")
    p.add_argument("--k-torque", type=number, default=None, metavar="GAIN",
                   help="backstepping gain [1/s] on the torque errors (default: alpha/2)")
    p.add_argument("--motor-law", choices=("thesis", "current-loop"), default="thesis",
                   help="the motor layer (actuator level): the thesis's voltage law (5.31), "
                        "or a PI current loop that keeps the motor's pole (docs/motor-layer.md; "
                        "its gains: bandwidth 100 1/s)")
    p.add_argument("--estimate-gains", type=number, default=None, metavar="GAIN",
                   help="the velocity layer's estimate of constant body accelerations (a "
                        "torque bias), taken off the torque law, with gain GAIN [1/s^2] on "
                        "both channels (dynamic and actuator levels; off by default)")
    p.add_argument("--torque-budget", type=number, default=None, metavar="NM",
                   help="the torque a wheel can give [N m]: where the torque law asks more, "
                        "its turning part is cut first (dynamic and actuator levels; off by "
                        "default)")
    p.add_argument("--control-rate", type=number, default=None, metavar="HZ",
                   help="digital control: the law computed at HZ from the state and held "
                        "(the voltages, or over --motor-law current-loop the torques); "
                        "1/HZ a multiple of --dt that divides --dt-save; fixed-step "
                        "integrators only (off by default: continuous)")
    p.add_argument("--control-delay", type=integer, default=0, choices=(0, 1),
                   help="samples of delay before a held output is applied (with "
                        "--control-rate)")
    _limit_options(p)
    p.set_defaults(handler=_run_simulate)


def _run_simulate(args: argparse.Namespace) -> int:
    from ._simulate import run_simulate

    return run_simulate(args)


def _add_reproduce(sub: argparse._SubParsersAction) -> None:
    p = _sub(sub, "reproduce", help="reproduce the thesis's chapter 6 on the built-in preset",
             description="Reproduce chapter 6: synthesis, simulation, figures and report.md.")
    p.add_argument("--out", default="reproduce-out", help="output folder")
    _force_option(p, "overwrite the files of a non-empty --out folder")
    p.set_defaults(handler=_run_reproduce)


def _run_reproduce(args: argparse.Namespace) -> int:
    from ._outputs import check_output_folder

    check_output_folder(args.out, force=args.force)  # before the minute of work
    from ._reproduce import run_reproduce

    return run_reproduce(args)


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    p = _sub(sub, "sweep", help="batched closed-loop evaluation over initial conditions x "
                                "profiles, written chunk by chunk to netCDF",
             description="Evaluate every (profile, initial condition) pair of a sweep config.")
    p.add_argument("config", help="sweep TOML file (see `pwapv example list`)")
    p.add_argument("--controller", required=True, help="pwapv-controller JSON (format 2, or 1)")
    p.add_argument("--out", required=True, help="results netCDF file")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted sweep (the file must exist and match)")
    p.add_argument("--baseline", choices=("soeanto",), default=None,
                   help="run the Soeanto et al. baseline instead of the controller's law, on "
                        "the controller's robot and path and the same pairs (sets "
                        "[simulation] law)")
    _force_option(p, "overwrite an existing --out file (not with --resume)")
    _certified_option(p)
    _limit_options(p)
    p.set_defaults(handler=_run_sweep)


def _run_sweep(args: argparse.Namespace) -> int:
    from ._sweep import run_sweep

    return run_sweep(args)


def _add_compare(sub: argparse._SubParsersAction) -> None:
    p = _sub(sub, "compare", help="sweep results files side by side: converged fraction with "
                                  "its interval, settling time, peak voltages",
             description=textwrap.fill(
                 "Print one row per sweep file (e.g. a design and its --baseline soeanto run "
                 "on the same pairs): law, level, pairs, the converged fraction of the "
                 "finished pairs with its 95 % interval over profiles, the median settling "
                 "time of the converged pairs and, at the actuator level, the peak |V| "
                 "(median, 99th percentile, max) and the share of pairs within 20 V. An "
                 "incomplete sweep's row counts its finished pairs, and a warning says how "
                 "many; so does a warning when the files do not hold the same pairs.", 90))
    p.add_argument("files", nargs="+", metavar="FILE", help="pwapv sweep results netCDF file")
    p.add_argument("--format", choices=FORMATS, default="markdown",
                   help="markdown: the table as printed in the docs; csv: every column of "
                        "pwapv.compare_sweeps at full precision")
    p.set_defaults(handler=_run_compare)


def _run_compare(args: argparse.Namespace) -> int:
    from ._compare import run_compare

    return run_compare(args)


def _add_robustness(sub: argparse._SubParsersAction) -> None:
    p = _sub(sub, "robustness", help="degradation curves: one sweep per perturbation level "
                                     "and controller on the same scenarios, figures and "
                                     "report.md",
             description="Run a robustness study (see `pwapv example list`): for "
                         "every axis, level and controller one sweep file in --out, then one "
                         "figure per axis and report.md with the summary table.")
    p.add_argument("config", help="robustness TOML file (see `pwapv example list`)")
    p.add_argument("--controller", required=True, action="append",
                   help="pwapv-controller JSON; repeat it for several controllers")
    p.add_argument("--baseline", choices=("soeanto",), default=None,
                   help="also run the Soeanto et al. baseline on the controllers' robot and "
                        "path, on the same scenarios")
    p.add_argument("--out", required=True, help="study folder (sweep files, figures, report)")
    p.add_argument("--resume", action="store_true",
                   help="continue the study in --out: finished sweeps are skipped, a partial "
                        "one continues")
    p.set_defaults(handler=_run_robustness)


def _run_robustness(args: argparse.Namespace) -> int:
    from ._robustness import run_robustness

    return run_robustness(args)


def _add_tune(sub: argparse._SubParsersAction) -> None:
    p = _sub(sub, "tune", help="search alpha, mu, eps against the measured converged "
                               "fraction (Optuna, resumable)",
             description="Tune the LMI hyperparameters; running it again on the same --out "
                         "resumes the study.")
    p.add_argument("config", help="tune TOML file (see `pwapv example list`)")
    # --trials and --workers are checked by the tune module, with its own messages
    p.add_argument("--trials", type=integer, default=100, help="number of finished trials wanted")
    p.add_argument("--workers", type=integer, default=1, help="parallel worker processes")
    p.add_argument("--out", required=True, help="study folder (journal, results, plots)")
    p.set_defaults(handler=_run_tune)


def _run_tune(args: argparse.Namespace) -> int:
    from ._tune import run_tune

    return run_tune(args)


def _add_check(sub: argparse._SubParsersAction) -> None:
    p = _sub(sub, "check", help="re-derive and re-check a controller artifact's certificate",
             description="Re-derive the PWA model, the system matrices and the bounds' "
                         "containment from the file's own settings, re-check the LMIs on the "
                         "dense grid, run the sampled Lyapunov check and compare each result "
                         "with what the file claims. Exit 0: certified; 3: not certified (as "
                         "the file says); 2: a claim does not hold or the file is no "
                         "controller.")
    p.add_argument("controller", help="pwapv-controller JSON (format 2, or 1)")
    p.add_argument("--samples", type=integer, default=None,
                   help="samples of the sampled Lyapunov check (default: the file's "
                        "parameters.sample_points, else 100000)")
    p.add_argument("--pwq", action="store_true",
                   help="also search and re-check a piecewise-quadratic V for the file's law "
                        "that reaches theta = +-pi on the path (virtual-target 'soeanto' "
                        "controllers; docs/theta-pi.md says what it covers and what not)")
    p.set_defaults(handler=_run_check)


def _run_check(args: argparse.Namespace) -> int:
    from ._check import run_check

    return run_check(args)


def _add_example(sub: argparse._SubParsersAction) -> None:
    p = _sub(sub, "example", help="list the shipped example configs, or write one into a folder",
             description="The example configs (synthesis, sweep, robustness and tune TOML "
                         "files, each documenting its keys): `list` names them, `write NAME "
                         "[DIR]` copies NAME.toml into DIR with the examples it names (a "
                         "robustness study's base sweep).")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    _sub(actions, "list", help="name and describe each example")
    w = _sub(actions, "write", help="write NAME.toml into DIR")
    w.add_argument("name", metavar="NAME", help="an example name (see `pwapv example list`)")
    w.add_argument("dir", metavar="DIR", nargs="?", default=".", help="an existing folder")
    _force_option(w, "overwrite an existing NAME.toml in DIR")
    p.set_defaults(handler=_run_example)


def _run_example(args: argparse.Namespace) -> int:
    from ._examples import run_example

    return run_example(args)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `pwapv` with every subcommand."""
    parser = _Parser(prog="pwapv", description=" ".join(__doc__.split("\n\n")[0].split()),
                     epilog=EPILOG,
                     formatter_class=_Formatter)
    parser.add_argument("--version", action="version", version=f"pwapv {__version__}")
    _verbosity_options(parser, top=True)
    _cache_option(parser, top=True)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_synthesize, _add_simulate, _add_reproduce, _add_sweep, _add_compare,
                _add_robustness, _add_tune, _add_check, _add_example):
        add(sub)
    return parser


def _parsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    found = [parser]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for p in action.choices.values():
                found += _parsers(p)
    return found


def join_dash_values(parser: argparse.ArgumentParser, argv: Sequence[str]) -> list[str]:
    """Write `--opt VALUE` as `--opt=VALUE` where VALUE starts with '-' but is no option.

    argparse reads any word that starts with '-' and is not a plain negative number as an
    option, so `--x0 -2,0.1,0.5` or `--dt -1e-3` would fail with "expected one argument";
    joined, they reach the option's own check. Words after `--` are left alone.
    """
    options, takes_value = set(), set()
    for p in _parsers(parser):
        for action in p._actions:
            options.update(action.option_strings)
            if action.option_strings and action.nargs is None:
                takes_value.update(action.option_strings)
    out: list[str] = []
    args = list(argv)
    k = 0
    while k < len(args):
        word = args[k]
        if word == "--":
            out += args[k:]
            break
        nxt = args[k + 1] if k + 1 < len(args) else None
        if (word in takes_value and nxt is not None and nxt.startswith("-") and nxt != "--"
                and nxt.split("=", 1)[0] not in options):
            out.append(f"{word}={nxt}")
            k += 2
            continue
        out.append(word)
        k += 1
    return out


def _compilation_cache(args: argparse.Namespace) -> None:
    """The persistent compilation cache on (a folder that cannot be written: one warning
    line, and the command runs without it), or off under `--no-cache`."""
    from ._cache import disable_compilation_cache, enable_compilation_cache

    if getattr(args, "no_cache", False):
        disable_compilation_cache()
    else:
        enable_compilation_cache()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `pwapv` console script; returns the process exit code.

    **Arguments:** `argv`: the arguments after `pwapv` (default `sys.argv[1:]`).

    Exit codes: 0 ok, 1 solver failure or infeasible (or an internal error, which says so),
    2 bad input, 3 not certified under `--require-certified`, 130 interrupted. `--help`,
    `--version` and argparse's own errors return their code instead of exiting.
    """
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = parser.parse_args(join_dash_values(parser, argv))
    except SystemExit as exit_:  # --help, --version, usage errors (code 2)
        return exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 2)
    args.command_line = shlex.join(["pwapv", *argv])  # what a results file's history records
    if args.command in JAX_COMMANDS:
        enable_x64()
    with warning_lines(args.command):
        try:
            if args.command in JAX_COMMANDS:
                _compilation_cache(args)
            return int(args.handler(args) or 0)
        except KeyboardInterrupt:
            print(f"pwapv {args.command}: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        except Exception as err:
            return report_error(err, args.command, args.verbosity)


if __name__ == "__main__":
    sys.exit(main())
