"""Exploration of thesis-vt variants on a set that is not the evaluation sets.

    python experiments/vt_explore.py NAME '{"Y_lim": "[3.0, 20.0, 20.0]", "slab_multiplier": 0.1,
        "tradeoff": "\\"margin\\"", "sample_points": 20000}' [--sim '{"k_vel": 3.0}'] [--baseline]
        [--controller vt.json] [--levels actuator] [--seed 6000 --n 32 --count 32]

Writes pwapv/examples/thesis-vt.toml with the given keys replaced (TOML text values) to
OUT/NAME/cfg.toml, runs `pwapv synthesize` on it (or takes --controller), then `pwapv sweep`
with pwapv/examples/sweep-vt*.toml re-seeded to 5000 (8 Sobol initial conditions x 16 random
profiles, seeds 5000-5015; --seed, --n and --count choose another set: set S is seed
6000, 32 x 32), and prints one JSON line: certified, converged fraction, median
settling and the peak |V| median / max / fraction <= 20 V per level and law. OUT is
$VT_EXPLORE_OUT or /tmp/vtx. The exploration tables of docs/findings/virtual-target.md come
from these runs, the first
made while the files said k_vel = 1 and before thesis-vt.toml held a steering cap: the
region-first design is '{"tradeoff": "\\"region-first\\"",
"slab_multiplier": 0.3, "Y_lim": "[20.0, 20.0, 20.0]", "iterations": 6}', and the k_vel = 1
rows need --sim '{"k_vel": 1.0}' now that sweep-vt-actuator.toml says 3.
"""
import argparse
import contextlib
import io
import json
import os
import re
import time
from pathlib import Path

import numpy as np

import pwapv
import pwapv.cli as cli


WT = Path(__file__).resolve().parents[1]
OUT = Path(os.environ.get("VT_EXPLORE_OUT", "/tmp/vtx"))
BASE = (WT / "pwapv/examples/thesis-vt.toml").read_text()

def variant_toml(over: dict) -> str:
    """pwapv/examples/thesis-vt.toml with each key's value replaced by the TOML text given."""
    text = BASE
    for key, val in over.items():
        pat = re.compile(rf"^{key}\s*=.*?(?=\s*#|$)", re.M)
        if not pat.search(text):
            raise SystemExit(f"key {key!r} is not in pwapv/examples/thesis-vt.toml")
        text = pat.sub(f"{key} = {val}", text, count=1)
    return text


def sweep_toml(level: str, seed: int, n: int, count: int, sim_over: dict) -> str:
    """The evaluation sets' sweep file of `level`, re-seeded and resized, with [simulation]
    changes."""
    name = "sweep-vt-actuator.toml" if level == "actuator" else "sweep-vt.toml"
    text = (WT / "pwapv" / "examples" / name).read_text()
    text = re.sub(r"^seed = \d+", f"seed = {seed}", text, flags=re.M)
    text = re.sub(r"^n = \d+", f"n = {n}", text, flags=re.M)
    text = re.sub(r"^count = \d+", f"count = {count}", text, flags=re.M)
    for k, v in sim_over.items():
        text = re.sub(rf"^{k} = .*$", f"{k} = {v}", text, flags=re.M)
    return text


def summary(path) -> dict:
    """Converged fraction, median settling [s] and peak |V| of a finished sweep file."""
    ds = pwapv.open_sweep(path, complete=True)
    conv = ds["converged"].values == 1
    st = ds["settling_time"].values[conv]
    out = {"conv": float(conv.mean()), "settle": float(np.median(st)) if st.size else None}
    v = ds["peak_V"].values.ravel()
    if np.isfinite(v).any():
        out.update(V_med=float(np.median(v)), V_max=float(v.max()), V20=float(np.mean(v <= 20)))
    return out


def run(name, over, levels=("kinematic", "actuator"), seed=5000, n=8, count=16, sim_over=None,
        baseline=False, controller=None) -> dict:
    """Synthesize the variant (unless `controller` is given) and sweep it; print one line."""
    d = OUT / name
    d.mkdir(parents=True, exist_ok=True)
    res = {"name": name, "over": over}
    if controller is None:
        (d / "cfg.toml").write_text(variant_toml(over))
        t0 = time.time()
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = cli.main(["synthesize", str(d / "cfg.toml"), "--out", str(d / "vt.json"),
                           "--force"])
        res["synth_s"], res["rc"] = round(time.time() - t0, 1), rc
        (d / "synth.txt").write_text(buf.getvalue())
        if rc != 0:
            print(json.dumps(res))
            return res
        art = json.loads((d / "vt.json").read_text())
        res["cert"] = art["certificate"].get("certified")
        controller = d / "vt.json"
    for lev in levels:
        (d / f"sw-{lev}.toml").write_text(sweep_toml(lev, seed, n, count, sim_over or {}))
        for law in (["pwapv", "soeanto"] if baseline else ["pwapv"]):
            out = d / f"{lev}-{law}.nc"
            if out.exists():
                out.unlink()
            args = ["sweep", str(d / f"sw-{lev}.toml"), "--controller", str(controller),
                    "--out", str(out), "-q"] + (["--baseline", "soeanto"] if law == "soeanto"
                                                else [])
            t0 = time.time()
            with contextlib.redirect_stdout(io.StringIO()):
                cli.main(args)
            res[f"{lev}-{law}"] = summary(out) | {"s": round(time.time() - t0, 1)}
    print(json.dumps(res), flush=True)
    return res

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("name")
    ap.add_argument("over", nargs="?", default="{}")
    ap.add_argument("--sim", default="{}")
    ap.add_argument("--baseline", action="store_true")
    ap.add_argument("--controller", default=None)
    ap.add_argument("--levels", default="kinematic,actuator")
    ap.add_argument("--seed", type=int, default=5000, help="Sobol and first profile seed")
    ap.add_argument("--n", type=int, default=8, help="initial conditions per profile")
    ap.add_argument("--count", type=int, default=16, help="random profiles")
    a = ap.parse_args()
    run(a.name, json.loads(a.over), levels=tuple(a.levels.split(",")), seed=a.seed, n=a.n,
        count=a.count, sim_over=json.loads(a.sim), baseline=a.baseline, controller=a.controller)
