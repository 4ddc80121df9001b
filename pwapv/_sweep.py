"""`pwapv sweep`: the command around `pwapv_jax.sweep`."""

from __future__ import annotations

import argparse
import sys

import jax
import xarray as xr

import pwapv_jax as pj
from pwapv_contract import artifact_hash, load_artifact


def run_sweep(args: argparse.Namespace) -> int:
    """`pwapv sweep CONFIG --controller C --out OUT [--resume]`; returns the exit code.

    Prints the converged fraction with its 95 % Wilson interval at the end. Bad configs,
    files or controllers raise `ValueError` (the dispatcher prints it and exits with 2).
    """
    cfg = pj.load_sweep_config(args.config)  # before anything slow, so a typo fails fast
    cpu = cfg.simulation["cpu_devices"]
    if cfg.simulation["sharding"] == "auto":  # before JAX starts: one CPU device per core
        pj.split_host_cpu(None if cpu == "auto" else cpu)
    pj.initialize_distributed()
    artifact = load_artifact(args.controller)
    sha = artifact_hash(args.controller)
    if not artifact["certificate"]["certified"]:
        print("pwapv sweep: note: the controller artifact is not certified "
              "(certificate.certified = false)", file=sys.stderr)
    out = pj.sweep(cfg, artifact, sha, args.out, resume=bool(args.resume),
                   progress=sys.stderr.isatty())
    if jax.process_index() != 0:
        return 0
    with xr.open_dataset(out, engine="h5netcdf") as ds:
        s = pj.summary(ds["converged"].values, ds["failed"].values)
    print(f"pwapv sweep: wrote {out}: {s['trials']:,} pairs, converged {s['converged']:,} "
          f"({s['interval'].describe(percent=True)}), failed {s['failed']}")
    print(f"  converged = {pj.sweep_definition_text(cfg)}")
    return 0
