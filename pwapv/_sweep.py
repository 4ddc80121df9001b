"""`pwapv sweep`: the command around `pwapv.sweep` (`pwapv._sweep_run`)."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import warnings
from pathlib import Path

import jax

import pwapv_jax as pj
from pwapv_contract import (
    artifact_hash,
    DEFAULT_MAX_MEMORY_GB,
    DEFAULT_MAX_STEPS,
    limit_value,
    load_artifact,
)
from pwapv_contract._lock import hold_output, temp_path

from . import _sweep_run
from ._check import trusted_certificate
from ._console import note, Progress, PwapvWarning, verbosity_of, warn
from ._errors import InputError, NotCertified
from ._outputs import check_output_file
from ._sweep_config import load_sweep_config, sweep_definition_text, SweepConfig
from ._sweep_file import open_sweep


def sweep_size(cfg: SweepConfig) -> int:
    """The number of (profile, initial condition) pairs a validated config asks for."""
    return cfg.n_pairs


def _check_out(args: argparse.Namespace) -> Path:
    """`--out` checked before anything slow; with --force an old file is named for removal.

    **Raises:** `InputError` naming the option, the path and the rule.
    """
    out = Path(args.out)
    force = getattr(args, "force", False)
    if args.resume:
        if force:
            raise InputError("--force and --resume: choose one (--resume continues the "
                             "--out file, --force replaces it)")
        if out.is_dir():
            raise InputError(f"--out '{out}' is a directory; expected the sweep file to "
                             f"resume")
        if not out.exists() and not temp_path(out).exists():  # a leftover temp restarts
            raise InputError(f"--resume: '{out}' does not exist; run without --resume first")
        if out.exists() and not os.access(out, os.W_OK):
            raise InputError(f"--resume: '{out}' is not writable")
        return out
    if out.exists() and not out.is_dir() and not force:
        raise InputError(f"--out '{out}' exists; pass --resume to continue it, --force to "
                         f"replace it, or choose another file")
    return check_output_file(out, force=force)


def _warn(text: str) -> None:
    # a warning, not a note: starting afresh replaces what --out held, so -q shows it too
    warnings.warn(text, PwapvWarning, stacklevel=2)


def run_sweep(args: argparse.Namespace) -> int:
    """`pwapv sweep CONFIG --controller C --out OUT [--resume | --force]`; the exit code.

    **Arguments** (from the parser): `config` TOML path, `controller` artifact path, `out`
    netCDF path, `resume`, `force` (replace an existing `out`), `require_certified`,
    `verbosity`. Prints the converged fraction with its interval at the end.

    **Raises:** `InputError` / `ValueError` subclasses (exit 2) for bad configs, files or
    controllers, before anything slow; `NotCertified` (exit 3) under `require_certified`.
    """
    cfg = _config(args)
    out = _check_out(args)
    artifact, sha = _controller(args, cfg)
    cpu = cfg.simulation["cpu_devices"]
    if cfg.simulation["sharding"] == "auto":  # before JAX starts: one CPU device per core
        pj.split_host_cpu(None if cpu == "auto" else cpu)
    pj.initialize_distributed()
    writer = jax.process_index() == 0
    # The writer holds --out's lock from here to the end (sweep takes it again, which is
    # re-entrant): a second run on the same file fails now, before the work, and --force
    # never removes a file that another run is writing.
    with hold_output(out) if writer else contextlib.nullcontext():
        if out.exists() and not args.resume and writer:
            out.unlink()  # --force, checked above; removed only now, as late as it can be
        total, chunk = sweep_size(cfg), cfg.simulation["chunk_size"]
        show = verbosity_of(args) if writer else -1
        with Progress("sweep", "sweep", total, verbosity=show, unit="pairs") as bar:
            # The bar shows where the sweep is: the end of the last chunk written. On
            # --resume the chunks already in the file are skipped, so it starts there.
            def chunk_done(j: int) -> None:
                bar.update(min((j + 1) * chunk, total))

            # the first chunk waits on XLA's compilation (seconds to minutes; a program in
            # the compilation cache loads in about a second): say so, not a frozen 0 %
            bar.status("compiling, then the first chunk")
            out = _sweep_run.sweep(cfg, artifact, sha, out, resume=bool(args.resume),
                                   progress=False, on_chunk=chunk_done, on_note=_warn,
                                   command=getattr(args, "command_line", None))
    if jax.process_index() != 0:
        return 0
    ds = open_sweep(out, complete=True)
    for line in outcome_lines(out, cfg, pj.summary(ds["converged"].values, ds["failed"].values)):
        print(line)
    return 0


def _config(args: argparse.Namespace) -> SweepConfig:
    """The sweep config of `args.config`, its size checked against the limits and
    `--baseline` applied. **Raises:** `InputError` subclasses naming the key or option."""
    cfg = load_sweep_config(args.config)  # before anything slow, so a typo fails fast
    cfg.check_size(limit_value(getattr(args, "max_memory", None), "--max-memory",
                               DEFAULT_MAX_MEMORY_GB),
                   limit_value(getattr(args, "max_steps", None), "--max-steps",
                               DEFAULT_MAX_STEPS, integer=True))
    if getattr(args, "baseline", None):
        # through the config, so the file records it and --resume checks it
        raw = json.loads(cfg.to_json())
        sim = {**raw["simulation"], "law": args.baseline}
        dropped = [k for k in ("estimate_gains", "torque_budget") if sim.pop(k, None) is not None]
        if dropped:
            note(args, "sweep", f"the baseline has neither a disturbance estimate nor a "
                 f"torque budget: simulation.{', simulation.'.join(dropped)} left out of this "
                 f"run")
        cfg = SweepConfig.from_dict({**raw, "simulation": sim})
    return cfg


def _controller(args: argparse.Namespace, cfg: SweepConfig):
    """The `--controller` artifact and its file's SHA-256, with a note (or `NotCertified`
    under `--require-certified`) when it is not certified and warnings where the profiles
    leave its design."""
    artifact = load_artifact(args.controller)
    sha = artifact_hash(args.controller)
    if cfg.simulation["law"] == "pwapv" and not trusted_certificate(args, "sweep", artifact,
                                                                     args.controller):
        text = "the controller artifact is not certified (certificate.certified = false)"
        if getattr(args, "require_certified", False):
            raise NotCertified(f"--controller '{args.controller}': {text}, and "
                               f"--require-certified was given")
        note(args, "sweep", text)
    for problem in cfg.design_problems(artifact["path"]):  # the words simulate uses
        warn(f"the profiles' {problem}; the controller's design does not cover it")
    return artifact, sha


def outcome_lines(out: Path, cfg: SweepConfig, s: dict) -> list[str]:
    """The closing lines of `pwapv sweep`: what was written, the converged count with its
    interval (`s` = `pj.summary`'s dict) and the definition of converged."""
    return [f"pwapv sweep: wrote {out}: {s['trials']:,} pairs, converged {s['converged']:,} "
            f"({s['interval'].describe(percent=True)}), failed {s['failed']}",
            f"  converged = {sweep_definition_text(cfg)}"]
