"""Malformed input to every command (issue 12): no traceback, no silent acceptance, no hang.

Each case runs `pwapv.cli.main(argv)` in-process on a fresh folder and asserts:

- the exit code (2 bad input, 3 not certified under --require-certified);
- exactly one error line on stderr, which names the cause (the key, option or file);
- no traceback anywhere in the output;
- nothing written: the folder holds exactly the files the case made, byte for byte.

The expensive stages (the SDP solve, the integrators, the sweep, the tuning workers, the
reproduction) are replaced by stand-ins that fail loudly, so a case that is not refused
before any solve or simulation fails its exit-code assertion.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import pwapv
from pwapv._sweep_config import SweepInputError
from pwapv.cli import main
from pwapv_contract import InputError


DATA = Path(__file__).parent / "data"
CONTROLLER = DATA / "jax_demo_controller.json"  # hand-written gains, not certified
PROFILE = {"t": [0.0, 5.0, 5.5, 20.0], "c": [0.0, 0.0, 0.5, 0.5]}

SWEEP = {
    "simulation": {"t_final": "20.0", "dt": "0.05", "dt_save": "0.5", "chunk_size": "5"},
    "initial_conditions": {"theta": "[-2.0, 2.0]", "s1": "[-0.3, 0.3]", "y1": "[-0.5, 0.5]",
                           "counts": "{ theta = 3, s1 = 2, y1 = 3 }"},
    "profiles": {"kind": '"random"', "count": "2", "n_pieces": "2"},
}
TUNE = {"objective": {"t_final": "20.0", "dt": "0.05", "dt_save": "1.0", "window": "5.0",
                      "n_ic": "4", "n_profiles": "2"},
        "heldout": {"n_ic": "4", "n_profiles": "2"}}


def toml(base: dict, over: dict | None = None, drop: tuple = ()) -> str:
    """A TOML document: `base`'s sections with `over`'s keys replaced or added (a value of
    None removes the key), and the sections in `drop` left out."""
    doc = {s: dict(keys) for s, keys in base.items() if s not in drop}
    for section, keys in (over or {}).items():
        doc.setdefault(section, {})
        for k, v in keys.items():
            if v is None:
                doc[section].pop(k, None)
            else:
                doc[section][k] = v
    return "".join(f"[{s}]\n" + "".join(f"{k} = {v}\n" for k, v in keys.items())
                   for s, keys in doc.items())


class Case:
    """One malformed input: the command line and files it needs, the exit code and the
    error line expected.

    `args` are the case's own words; an option among them replaces the command's default
    one (with its value), a leading `*.toml` replaces the default config, and `@tmp` stands
    for the case's folder. `drop_options` removes default options; `over` and `drop` edit
    the default sweep or tune config (see `toml`).
    """

    def __init__(self, cid: str, command: str, code: int, match: str, *, args=(),
                 files: dict | None = None, over: dict | None = None, drop: tuple = (),
                 drop_options: tuple = ()):
        self.id, self.command, self.code, self.match = cid, command, code, match
        self.args, self.files, self.over, self.drop = list(args), files or {}, over, drop
        self.drop_options = drop_options

    def _defaults(self, tmp: Path) -> tuple[list[str], dict[str, str | None]]:
        """The command's positional words and its options (None: a flag)."""
        return {
            "synthesize": ([], {"--out": f"{tmp}/c.json"}),
            "simulate": ([], {"--controller": str(CONTROLLER),
                              "--profile": f"{tmp}/profile.json", "--x0": "0.5,0.1,-0.2",
                              "--t-final": "1", "--integrator": "rk4", "--dt": "0.05",
                              "--out": f"{tmp}/t.npz"}),
            "sweep": ([f"{tmp}/sweep.toml"], {"--controller": str(CONTROLLER),
                                              "--out": f"{tmp}/s.nc"}),
            "tune": ([f"{tmp}/tune.toml"], {"--trials": "2", "--out": f"{tmp}/study"}),
            "reproduce": ([], {"--out": f"{tmp}/repro"}),
        }.get(self.command, ([], {}))

    def build(self, tmp: Path) -> list[str]:
        """Write the case's files into `tmp` and return its argv."""
        (tmp / "profile.json").write_text(json.dumps(PROFILE))
        if self.command == "sweep":
            (tmp / "sweep.toml").write_text(toml(SWEEP, self.over, self.drop))
        if self.command == "tune":
            text = toml(TUNE, self.over, self.drop).replace("@tmp", str(tmp))
            (tmp / "tune.toml").write_text(text)
        for name, content in self.files.items():
            path = tmp / name
            if content is None:
                path.mkdir()
            elif isinstance(content, bytes):
                path.write_bytes(content)
            else:
                path.write_text(content)
        args = [a.replace("@tmp", str(tmp)) for a in self.args]
        positional, options = self._defaults(tmp)
        if args and args[0].endswith(".toml"):
            positional = []
        for word in [a.split("=")[0] for a in args if a.startswith("--")] + \
                list(self.drop_options):
            options.pop(word, None)
        tail = [w for k, v in options.items() for w in ((k,) if v is None else (k, v))]
        return [self.command, *positional, *args, *tail] if not (args and args[0].endswith(
            ".toml")) else [self.command, *args, *tail]


def S(cid, code, match, *args, files=None):  # noqa: N802 - short case constructors
    return Case(f"synthesize-{cid}", "synthesize", code, match, args=args, files=files)


def C(cid, key_text, match):  # noqa: N802 - a synthesis config holding `key_text`
    return Case(f"synthesize-config-{cid}", "synthesize", 2, match, args=["@tmp/cfg.toml"],
                files={"cfg.toml": key_text})


def M(cid, code, match, *args, files=None):  # noqa: N802
    return Case(f"simulate-{cid}", "simulate", code, match, args=args, files=files)


def W(cid, match, over=None, *args, drop=(), files=None, code=2):  # noqa: N802
    return Case(f"sweep-{cid}", "sweep", code, match, args=args, over=over, drop=drop,
                files=files)


def T(cid, match, over=None, *args, drop=(), files=None):  # noqa: N802
    return Case(f"tune-{cid}", "tune", 2, match, args=args, over=over, drop=drop, files=files)


BINARY = b"\xff\xfe\x00\x81\x93binary\x00"
BAD_ARTIFACTS = {  # content -> what the message must name
    "missing": (None, r"cannot read controller artifact '.*nope\.json'"),
    "binary": (BINARY, r"controller artifact '.*art\.json' is not UTF-8 text"),
    "not-json": ("{format: 2", r"controller artifact '.*art\.json' is not valid JSON"),
    "empty-file": ("", r"controller artifact '.*art\.json' is not valid JSON"),
    "list": ("[1, 2, 3]", r"art\.json"),
    "empty-object": ("{}", r"art\.json.*format"),
    "wrong-format": (json.dumps({"format": "pwapv-controller/99"}), r"art\.json.*format"),
}
BAD_PROFILES = {  # content -> match
    "binary": (BINARY, r"profile '.*p\.json' is not UTF-8 text"),
    "not-json": ("{t: [0, 1]", r"profile '.*p\.json' is not valid JSON"),
    "empty-file": ("", r"profile '.*p\.json' is not valid JSON"),
    "list": ("[0, 1]", r"profile '.*p\.json': expected a JSON object"),
    "no-t": (json.dumps({"c": [0, 1]}), r"missing key 't'"),
    "no-c": (json.dumps({"t": [0, 1]}), r"missing key 'c'"),
    "lengths": (json.dumps({"t": [0, 1, 2], "c": [0, 1]}), r"same length, found 3 and 2"),
    "one-point": (json.dumps({"t": [0], "c": [0]}), r"at least 2 points, found 1"),
    "nan": ('{"t": [0, NaN], "c": [0, 0]}', r"'t' must be finite, found nan at index 1"),
    "infinity": ('{"t": [0, 1], "c": [0, Infinity]}', r"'c' must be finite, found inf"),
    "decreasing": (json.dumps({"t": [0, 2, 1], "c": [0, 0, 0]}),
                   r"strictly increasing, found t\[2\] = 1\.0 after t\[1\] = 2\.0"),
    "repeated-time": (json.dumps({"t": [0, 1, 1], "c": [0, 0, 0]}), r"strictly increasing"),
    "strings": (json.dumps({"t": ["a", "b"], "c": [0, 0]}), r"lists of numbers"),
    "nested": (json.dumps({"t": [[0, 1]], "c": [[0, 0]]}), r"flat lists"),
    "scalar": (json.dumps({"t": 1, "c": 0}), r"flat lists"),
    "c-1e300": (json.dumps({"t": [0, 1], "c": [0, 1e300]}),
                r"'c' must lie within \|c\| <= 1000 1/m .*found 1e\+300 at index 1"),
    "bool": (json.dumps({"t": [0, 1], "c": True}), r"flat lists"),
    "null": (json.dumps({"t": None, "c": [0, 1]}), r"profile '.*p\.json'"),
}

CASES: list[Case] = [
    # ---- synthesize: the command line and the config file ------------------------------
    S("preset-unknown", 2, r"preset 'nope' is unknown", "--preset", "nope"),
    S("formulation-unknown", 2, r"lmi\.formulation' = 'magic'", "--formulation", "magic"),
    S("config-and-preset", 2, r"argument --preset: not allowed with argument config",
      "@tmp/cfg.toml", "--preset", "thesis", files={"cfg.toml": ""}),
    Case("synthesize-no-out", "synthesize", 2, r"the following arguments are required: --out",
         drop_options=("--out",)),
    S("config-missing", 2, r"cannot read config '.*none\.toml'", "@tmp/none.toml"),
    S("config-directory", 2, r"cannot read config '.*adir'.*[Ii]s a directory", "@tmp/adir",
      files={"adir": None}),
    S("config-binary", 2, r"config '.*bin\.toml' is not UTF-8 text", "@tmp/bin.toml",
      files={"bin.toml": BINARY}),
    S("config-not-toml", 2, r"config '.*cfg\.toml' is not valid TOML", "@tmp/cfg.toml",
      files={"cfg.toml": "[lmi\nalpha = 1"}),
    S("out-directory", 2, r"--out '.*adir' is a directory", "--out", "@tmp/adir",
      files={"adir": None}),
    S("out-exists", 2, r"--out '.*c\.json' exists; pass --force", "--out", "@tmp/c.json",
      files={"c.json": "{\"old\": true}"}),
    S("out-folder-missing", 2, r"folder '.*nowhere' does not exist", "--out",
      "@tmp/nowhere/c.json"),
    S("max-memory-zero", 2, r"--max-memory: expected a positive, finite number, found 0\.0",
      "--max-memory", "0"),
    S("max-memory-nan", 2, r"--max-memory: expected a positive, finite number, found nan",
      "--max-memory", "nan"),
    S("max-memory-text", 2, r"argument --max-memory: expected a number, found 'lots'",
      "--max-memory", "lots"),
    S("max-memory-exceeded", 2, r"approximation\.samples' = 200 needs about 0\.05\d* GB of "
      r"memory, above the limit of 0\.001 GB \(--max-memory\)", "--max-memory", "0.001"),
    C("samples-1e12", "[approximation]\nsamples = 1000000000000\n",
      r"approximation\.samples' = 1000000000000: must be an integer in \[10, 1,000,000\]"),
    C("samples-memory", "[approximation]\nsamples = 100000\n",
      r"approximation\.samples' = 100000 needs about 20\.\d GB of memory, above the limit "
      r"of 8 GB"),
    C("samples-float", "[approximation]\nsamples = 1e12\n", r"approximation\.samples'"),
    C("grid-points-1e9", "[lmi]\ngrid_points = 1000000000\n",
      r"lmi\.grid_points' = 1000000000: must be an integer in \[2, 10,000\]"),
    C("poly-order-1e6", "[approximation]\npoly_order = 1000000\n",
      r"approximation\.poly_order' = 1000000: must be an integer in \[0, 16\]"),
    C("check-factor", "[approximation]\ncheck_factor = 1000000000\n",
      r"approximation\.check_factor'"),
    C("dense-factor", "[lmi]\ndense_factor = 100000000\n", r"lmi\.dense_factor'"),
    C("sample-points", "[region]\nsample_points = 1000000000000\n", r"region\.sample_points'"),
    C("mass-1e308", "[vehicle]\nmass = 1e308\n",
      r"vehicle\.mass' = 1e\+308: must be in \[0\.01, 10000\] kg \(a physical range"),
    C("mass-negative", "[vehicle]\nmass = -6.0\n", r"vehicle\.mass' = -6\.0"),
    C("mass-string", "[vehicle]\nmass = \"heavy\"\n", r"vehicle\.mass' = 'heavy'"),
    C("mass-nan", "[vehicle]\nmass = nan\n", r"vehicle\.mass' = nan: must be a finite"),
    C("inertia-inf", "[vehicle]\ninertia = inf\n", r"vehicle\.inertia' = inf"),
    C("half-track-huge", "[vehicle]\nhalf_track = 1e6\n", r"vehicle\.half_track'"),
    C("wheel-radius-subnormal", "[vehicle]\nwheel_radius = 1e-320\n",
      r"vehicle\.wheel_radius'"),
    C("K_m-zero", "[motor]\nK_m = 0.0\n", r"motor\.K_m' = 0\.0"),
    C("L_a-huge", "[motor]\nL_a = 1e300\n", r"motor\.L_a' = 1e\+300"),
    C("speed-1e300", "[path]\nspeed = 1e300\n",
      r"path\.speed' = 1e\+300: must be in \[0\.0001, 100\] m/s"),
    C("speed-zero", "[path]\nspeed = 0.0\n", r"path\.speed' = 0\.0"),
    C("curvature-order", "[path]\ncurvature_min = 1.0\ncurvature_max = -1.0\n",
      r"path\.curvature_min' = 1\.0: must be < path\.curvature_max"),
    C("curvature-huge", "[path]\ncurvature_max = 1e9\n", r"path\.curvature_max'"),
    C("rate-inf", "[path]\ncurvature_rate_max = inf\n", r"path\.curvature_rate_max' = inf"),
    C("edges-order", "[partition]\nedges = [-3.141592653589793, 1.0, -1.0, 3.141592653589793]\n",
      r"partition\.edges.*strictly increasing"),
    C("edges-cover", "[partition]\nedges = [-10.0, -1.0, 1.0, 10.0]\n",
      r"partition\.edges.*cover \[-pi, pi\]"),
    C("edges-text", "[partition]\nedges = \"all\"\n", r"partition\.edges' = 'all'"),
    C("alpha-negative", "[lmi]\nalpha = -0.1\n", r"lmi\.alpha' = -0\.1"),
    C("mu-positive", "[lmi]\nmu = 5.0\n", r"lmi\.mu\[0\]' = 5\.0: must be a number in \[-1e6, 0\)"),
    C("mu-length", "[lmi]\nmu = [-1.0, -1.0]\n", r"lmi\.mu.*list of 5"),
    C("eps-length", "[lmi]\neps = [1.0, 2.0]\n", r"lmi\.eps.*6 numbers"),
    C("eps-zero", "[lmi]\neps = [1.0, 1.0, 0.0, 1.0, 1.0, 1.0]\n", r"lmi\.eps\[2\]' = 0\.0"),
    C("solver", "[lmi]\nsolver = \"MOSEK\"\n", r"lmi\.solver' = 'MOSEK'"),
    C("unknown-key", "[lmi]\ncolour = 1\n", r"config key 'lmi\.colour' is unknown"),
    C("unknown-section", "[lmx]\nalpha = 1\n", r"config section '\[lmx\]' is unknown"),
    C("section-not-table", "lmi = 3\n", r"config section '\[lmi\]' must be a table"),
    C("method", "[approximation]\nmethod = \"spline\"\n", r"approximation\.method' = 'spline'"),
    C("target-mode", "[target]\nmode = \"moving\"\n", r"target\.mode' = 'moving'"),
    C("box-theta", "[region]\nbox_theta = 4.0\n", r"region\.box_theta' = 4\.0: must be < pi"),
    C("contains", "[region]\ncontains = [[1.0, 2.0]]\n", r"region\.contains"),
    C("inflate", "[approximation]\ninflate = \"yes\"\n", r"approximation\.inflate' = 'yes'"),

    # ---- simulate: options -------------------------------------------------------------
    M("x0-1e300", 2, r"--x0: entry 1 \(theta = 1e\+300\) is outside \|theta\| <= 10 pi",
      "--x0", "1e300,0,0"),
    M("x0-y1-huge", 2, r"--x0: entry 3 \(y1 = 1e\+06\) is outside \|y1\| <= 1000 m",
      "--x0", "0,0,1e6"),
    M("x0-pi-over-0", 2, r"--x0: entry 1 \('pi/0'\) divides by zero", "--x0", "pi/0,0,0"),
    M("x0-nan", 2, r"--x0: values must be finite", "--x0", "nan,0,0"),
    M("x0-inf", 2, r"--x0: values must be finite", "--x0", "0,inf,0"),
    M("x0-text", 2, r"--x0: entry 2 \('a'\) is not a number", "--x0", "0,a,0"),
    M("x0-empty", 2, r"--x0: entry 1 \(''\) is not a number", "--x0", ""),
    M("x0-two", 2, r"--x0: expected 3 values", "--x0", "0,0"),
    M("x0-four", 2, r"--x0: expected 3 values", "--x0", "0,0,0,0"),
    M("x0-trailing-comma", 2, r"--x0: entry 4 \(''\) is not a number", "--x0", "0,0,0,"),
    M("x0-semicolons", 2, r"--x0: entry 1 \('0;0;0'\) is not a number", "--x0", "0;0;0"),
    M("x0-pi-typo", 2, r"--x0: entry 1 \('pie'\) is not a number", "--x0", "pie,0,0"),
    M("x0-dynamic-huge-u", 2, r"--x0: entry 1 \(u = 1e\+09\) is outside \|u\| <= 1000 m/s",
      "--level", "dynamic", "--x0", "1e9,0,0,0,0"),
    M("t-final-zero", 2, r"--t-final: expected a positive, finite time", "--t-final", "0"),
    M("t-final-negative", 2, r"--t-final: expected a positive, finite time", "--t-final", "-5"),
    M("t-final-nan", 2, r"--t-final: expected a positive, finite time \[s\], found nan",
      "--t-final", "nan"),
    M("t-final-inf", 2, r"--t-final: expected a positive, finite time", "--t-final", "inf"),
    M("t-final-text", 2, r"argument --t-final: expected a number, found 'long'", "--t-final",
      "long"),
    M("t-final-1e12", 2, r"--t-final 1e\+12 s / --dt-save 0\.1 s = 1e\+13 output samples "
      r"needs about .* GB of memory, above the limit of 8 GB", "--t-final", "1e12"),
    M("t-final-1e12-steps", 2, r"--t-final 1e\+12 s / --dt 0\.05 s gives 2e\+13 integration "
      r"steps per trajectory, above the limit of 1e\+08 \(--max-steps\)", "--t-final", "1e12",
      "--dt-save", "1e6"),
    M("dt-zero", 2, r"--dt: expected a positive, finite step \[s\], found 0\.0", "--dt", "0"),
    M("dt-save-zero", 2, r"--dt-save: expected a positive, finite sampling interval",
      "--dt-save", "0"),
    M("dt-nan", 2, r"--dt: expected a positive, finite step \[s\], found nan", "--dt", "nan"),
    M("dt-inf", 2, r"--dt: expected a positive, finite step", "--dt", "inf"),
    M("dt-negative", 2, r"--dt: expected a positive, finite step", "--dt", "-1e-3"),
    M("dt-not-dividing", 2, r"--dt: expected a fixed step that divides --dt-save = 0\.1 s, "
      r"found 0\.03 s", "--dt", "0.03"),
    M("dt-1e-12", 2, r"--dt 1e-12 s gives 1e\+12 integration steps", "--dt", "1e-12",
      "--dt-save", "0.1"),
    M("dt-save-nan", 2, r"--dt-save: expected a positive, finite sampling interval \[s\], "
      r"found nan", "--dt-save", "nan"),
    M("saturation-zero", 2, r"--saturation: expected a positive, finite voltage",
      "--level", "actuator", "--x0", "0,0,0", "--saturation", "0"),
    M("saturation-nan", 2, r"--saturation: expected a positive, finite voltage",
      "--saturation", "nan"),
    M("k-vel-inf", 2, r"--k-vel: expected a positive, finite gain", "--k-vel", "inf"),
    M("k-torque-negative", 2, r"--k-torque: expected a positive, finite gain",
      "--k-torque", "-1"),
    M("level-unknown", 2, r"argument --level: invalid choice: 'wheel'", "--level", "wheel"),
    M("integrator-unknown", 2, r"argument --integrator: invalid choice: 'euler'",
      "--integrator", "euler"),
    M("derivatives-unknown", 2, r"argument --derivatives: invalid choice: 'numeric'",
      "--derivatives", "numeric"),
    M("max-memory-negative", 2, r"--max-memory: expected a positive, finite number",
      "--max-memory", "-1"),
    M("max-memory-exceeded", 2, r"output samples needs about .* above the limit of 1e-09 GB",
      "--max-memory", "1e-9"),
    M("max-steps-zero", 2, r"--max-steps: expected a positive, finite integer", "--max-steps",
      "0"),
    M("max-steps-fraction", 2, r"--max-steps: expected a positive, finite integer, found 1\.5",
      "--max-steps", "1.5"),
    M("max-steps-exceeded", 2, r"--t-final 1 s / --dt 0\.05 s gives 20 integration steps "
      r"per trajectory, above the limit of 10", "--max-steps", "10"),
    M("unknown-option", 2, r"unrecognized arguments: --colour", "--colour", "red"),
    # ---- simulate: outputs -------------------------------------------------------------
    M("out-directory", 2, r"--out '.*adir' is a directory; expected a file name, e\.g\. "
      r"'.*adir/out\.npz'",
      "--out", "@tmp/adir", files={"adir": None}),
    M("out-directory-npz", 2, r"--out '.*a\.npz' is a directory", "--out", "@tmp/a.npz",
      files={"a.npz": None}),
    M("out-suffix", 2, r"--out '.*t\.csv': expected a file name ending in '\.npz'",
      "--out", "@tmp/t.csv"),
    M("out-no-suffix", 2, r"--out '.*adir': expected a file name ending in '\.npz', e\.g\. "
      r"'.*adir\.npz'", "--out", "@tmp/adir"),
    M("out-exists", 2, r"--out '.*t\.npz' exists; pass --force", files={"t.npz": "old"}),
    M("out-folder-missing", 2, r"folder '.*nowhere' does not exist", "--out",
      "@tmp/nowhere/t.npz"),
    M("out-folder-is-file", 2, r"'.*afile' is not a folder", "--out", "@tmp/afile/t.npz",
      files={"afile": "x"}),
    M("require-certified", 3, r"--controller '.*': the controller artifact is not certified "
      r"\(certificate\.certified = false\), and --require-certified was given",
      "--require-certified"),
    M("profile-missing", 2, r"cannot read profile '.*none\.json'", "--profile",
      "@tmp/none.json"),
    M("profile-directory", 2, r"cannot read profile '.*adir'", "--profile", "@tmp/adir",
      files={"adir": None}),
    M("controller-directory", 2, r"cannot read controller artifact '.*adir'", "--controller",
      "@tmp/adir", files={"adir": None}),

    # ---- sweep: the config -------------------------------------------------------------
    W("y1-1e300", r"initial_conditions\.y1' = \[-1e\+300, 1e\+300\]: must be \[low, high\] "
      r"within \|y1\| <= 1000 m", {"initial_conditions": {"y1": "[-1e300, 1e300]"}}),
    W("theta-huge", r"initial_conditions\.theta' = .*within \|theta\| <= 10 pi",
      {"initial_conditions": {"theta": "[-100.0, 100.0]"}}),
    W("s1-nan", r"initial_conditions\.s1' = \[nan, 0\.3\]",
      {"initial_conditions": {"s1": "[nan, 0.3]"}}),
    W("theta-reversed", r"initial_conditions\.theta' = \[2\.0, -2\.0\]: must be \[low, "
      r"high\] with low <= high", {"initial_conditions": {"theta": "[2.0, -2.0]"}}),
    W("theta-three", r"initial_conditions\.theta' = \[1, 2, 3\]",
      {"initial_conditions": {"theta": "[1, 2, 3]"}}),
    W("theta-missing", r"key 'initial_conditions\.theta' is required",
      {"initial_conditions": {"theta": None}}),
    W("u-kinematic", r"initial_conditions\.u' = .*must not be given at level \"kinematic\"",
      {"initial_conditions": {"u": "[0.0, 0.1]", "r": "[0.0, 0.1]"}}),
    W("counts-1e5", r"initial_conditions\.counts = .*100000.* = 2e\+15 pairs needs about "
      r".* GB of memory, above the limit of 8 GB", {"initial_conditions": {
          "counts": "{ theta = 100000, s1 = 100000, y1 = 100000 }"}}),
    W("counts-zero", r"initial_conditions\.counts\.theta' = 0: must be a positive integer",
      {"initial_conditions": {"counts": "{ theta = 0, s1 = 2, y1 = 3 }"}}),
    W("counts-axis-missing", r"counts\.y1' = None: must be a positive integer",
      {"initial_conditions": {"counts": "{ theta = 3, s1 = 2 }"}}),
    W("counts-extra-axis", r"counts\.u' = 2: allowed only for the axes given",
      {"initial_conditions": {"counts": "{ theta = 3, s1 = 2, y1 = 3, u = 2 }"}}),
    W("counts-float", r"counts\.theta' = 3\.5", {"initial_conditions": {
        "counts": "{ theta = 3.5, s1 = 2, y1 = 3 }"}}),
    W("sampling-unknown", r"initial_conditions\.sampling' = 'lhs'",
      {"initial_conditions": {"sampling": '"lhs"'}}),
    W("sobol-not-power", r"initial_conditions\.n' = 100: must be a power of two",
      {"initial_conditions": {"sampling": '"sobol"', "counts": None, "n": "100"}}),
    W("t-final-1e9", r"simulation\.t_final = 1e\+09 s / simulation\.dt = 0\.05 s gives 2e\+10 "
      r"integration steps per trajectory, above the limit of 1e\+08 \(--max-steps\)",
      {"simulation": {"t_final": "1e9", "dt_save": "0.5"}}),
    W("dt-1e-12", r"simulation\.t_final = 20 s / simulation\.dt = 1e-12 s gives 2e\+13 integration "
      r"steps", {"simulation": {"dt": "1e-12"}}),
    W("t-final-zero", r"simulation\.t_final' = 0\.0: must be a positive number of seconds",
      {"simulation": {"t_final": "0.0"}}),
    W("t-final-inf", r"simulation\.t_final' = inf", {"simulation": {"t_final": "inf"}}),
    W("dt-nan", r"simulation\.dt' = nan", {"simulation": {"dt": "nan"}}),
    W("dt-not-dividing", r"simulation\.dt' = 0\.03: must be a step that divides dt_save",
      {"simulation": {"dt": "0.03"}}),
    W("dt-save-not-dividing", r"simulation\.dt_save' = 0\.3: must be an interval that "
      r"divides t_final", {"simulation": {"dt_save": "0.3", "dt": "0.05"}}),
    W("t-final-string", r"simulation\.t_final' = 'long': must be a finite number",
      {"simulation": {"t_final": '"long"'}}),
    W("chunk-size-1e9", r"simulation\.chunk_size' = 1000000000 needs about 4\.1e\+03 GB of "
      r"memory", {"simulation": {"chunk_size": "1000000000"}}),
    W("chunk-size-zero", r"simulation\.chunk_size' = 0: must be a positive integer",
      {"simulation": {"chunk_size": "0"}}),
    W("chunk-size-float", r"simulation\.chunk_size' = 5\.0: must be an integer",
      {"simulation": {"chunk_size": "5.0"}}),
    W("level-unknown", r"simulation\.level' = 'wheel': allowed: kinematic",
      {"simulation": {"level": '"wheel"'}}),
    W("derivatives-unknown", r"simulation\.derivatives' = 'numeric'",
      {"simulation": {"derivatives": '"numeric"'}}),
    W("dtype-unknown", r"simulation\.dtype' = 'float16'", {"simulation": {"dtype": '"float16"'}}),
    W("law-unknown", r"simulation\.law' = 'pid'", {"simulation": {"law": '"pid"'}}),
    W("sharding-unknown", r"simulation\.sharding' = 'all'",
      {"simulation": {"sharding": '"all"'}}),
    W("cpu-devices-zero", r"simulation\.cpu_devices' = 0", {"simulation": {"cpu_devices": "0"}}),
    W("seed-negative", r"simulation\.seed' = -1: must be a seed, an integer in \[0, 4294967295\]",
      {"simulation": {"seed": "-1"}}),
    W("saturation-kinematic", r"simulation\.saturation' = 12\.0: must not be given "
      r"unless level = \"actuator\"", {"simulation": {"saturation": "12.0"}}),
    W("saturation-inf", r"simulation\.saturation' = inf: must be a voltage in \(0, 10000\] V",
      {"simulation": {"saturation": "inf", "level": '"actuator"'}}),
    W("k-vel-inf", r"simulation\.k_vel' = inf: must be a gain in \(0, 1e6\] 1/s",
      {"simulation": {"k_vel": "inf"}}),
    W("k-torque-zero", r"simulation\.k_torque' = 0\.0", {"simulation": {"k_torque": "0.0"}}),
    W("soeanto-k1-nan", r"simulation\.soeanto_k1' = nan", {"simulation": {"soeanto_k1": "nan"}}),
    W("theta-tol-inf", r"convergence\.theta_tol' = inf: must be a tolerance in "
      r"\(0, 31\.4159\] rad", {"convergence": {"theta_tol": "inf"}}),
    W("pos-tol-zero", r"convergence\.pos_tol' = 0\.0", {"convergence": {"pos_tol": "0.0"}}),
    W("window-long", r"convergence\.window' = 50\.0: must be a number of seconds in \[0, "
      r"t_final", {"convergence": {"window": "50.0"}}),
    W("include-s1-string", r"convergence\.include_s1' = 'yes': must be true or false",
      {"convergence": {"include_s1": '"yes"'}}),
    W("profiles-kind", r"profiles\.kind' = 'spiral'", {"profiles": {"kind": '"spiral"'}}),
    W("profiles-count-zero", r"profiles\.count' = 0: must be a positive integer",
      {"profiles": {"count": "0"}}),
    W("profiles-thesis-count", r"profiles\.count' = 2: must be 1 with kind = \"thesis\"",
      {"profiles": {"kind": '"thesis"'}}),
    W("profiles-constant-empty", r"profiles\.curvatures' = None: must be a non-empty list",
      {"profiles": {"kind": '"constant"'}}),
    W("profiles-constant-inf", r"profiles\.curvatures' = \[0\.0, inf\]",
      {"profiles": {"kind": '"constant"', "curvatures": "[0.0, inf]"}}),
    W("profiles-constant-huge", r"profiles\.curvatures' = \[0\.0, 1000000000\.0\]: must hold "
      r"curvatures within \|c\| <= 1000",
      {"profiles": {"kind": '"constant"', "curvatures": "[0.0, 1e9]"}}),
    W("rate-max-inf", r"profiles\.rate_max' = inf: must be a rate bound in \(0, 10000\]",
      {"profiles": {"rate_max": "inf"}}),
    W("rate-max-zero", r"profiles\.rate_max' = 0\.0", {"profiles": {"rate_max": "0.0"}}),
    W("c-min-nan", r"profiles\.c_min' = nan", {"profiles": {"c_min": "nan"}}),
    W("c-order", r"profiles\.c_min' = 1\.0: must be < c_max = -1\.0",
      {"profiles": {"c_min": "1.0", "c_max": "-1.0"}}),
    W("c-min-above-design", r"profiles\.c_min' = 3\.0: must leave c_min < c_max \(the "
      r"controller's design range", {"profiles": {"c_min": "3.0"}}),
    W("ramps-too-long", r"profiles\.n_pieces' = 100: must be fewer: 100 ramps",
      {"profiles": {"n_pieces": "100"}}),
    W("n-pieces-huge", r"profiles\.n_pieces' = 1000000: must be an integer in \[1, 1000\]",
      {"profiles": {"n_pieces": "1000000"}}),
    W("float32-subset-zero", r"validation\.float32_subset' = 0",
      {"validation": {"float32_subset": "0"}}),
    W("unknown-section", r"sweep config section '\[simulations\]' is unknown; did you mean "
      r"'\[simulation\]'", {"simulations": {"dt": "1"}}),
    W("unknown-key", r"sweep config key 'simulation\.tfinal' is unknown; did you mean 't_final'",
      {"simulation": {"tfinal": "1"}}),
    W("section-not-table", r"sweep config section '\[simulation\]' must be a table, found 3", None,
      "@tmp/flat.toml", files={"flat.toml": "simulation = 3\n"}),
    W("no-initial-conditions", r"key 'initial_conditions\.theta' is required",
      drop=("initial_conditions",)),
    W("config-binary", r"sweep config '.*bin\.toml' is not UTF-8 text", None, "@tmp/bin.toml",
      files={"bin.toml": BINARY}),
    W("config-not-toml", r"sweep config '.*bad\.toml' is not valid TOML", None,
      "@tmp/bad.toml", files={"bad.toml": "[simulation\n"}),
    W("config-missing", r"cannot read sweep config '.*none\.toml'", None, "@tmp/none.toml"),
    W("config-empty", r"key 'initial_conditions\.theta' is required", None, "@tmp/empty.toml",
      files={"empty.toml": ""}),
    # ---- sweep: the command line and outputs -------------------------------------------
    W("max-memory-exceeded", r"chunk_size' = 5 needs about 3\.\d+e-05 GB of memory, above "
      r"the limit of 1e-09 GB", None, "--max-memory", "1e-9"),
    W("max-steps-exceeded", r"gives 400 integration steps per trajectory, above the limit "
      r"of 100", None, "--max-steps", "100"),
    W("max-steps-nan", r"--max-steps: expected a positive, finite integer, found nan", None,
      "--max-steps", "nan"),
    W("out-directory", r"--out '.*adir' is a directory", None, "--out", "@tmp/adir",
      files={"adir": None}),
    W("out-exists", r"--out '.*s\.nc' exists; pass --resume to continue it, --force",
      files={"s.nc": "old results"}),
    W("out-folder-missing", r"folder '.*nowhere' does not exist", None, "--out",
      "@tmp/nowhere/s.nc"),
    W("resume-missing", r"--resume: '.*s\.nc' does not exist", None, "--resume"),
    W("resume-and-force", r"--force and --resume: choose one", None, "--resume", "--force"),
    W("resume-directory", r"--out '.*adir' is a directory; expected the sweep file",
      None, "--resume", "--out", "@tmp/adir", files={"adir": None}),
    W("baseline-unknown", r"argument --baseline: invalid choice: 'pid'", None,
      "--baseline", "pid"),
    W("require-certified", r"--controller '.*': the controller artifact is not certified "
      r"\(certificate\.certified = false\), and --require-certified was given", None,
      "--require-certified", code=3),

    # ---- tune ----------------------------------------------------------------------------
    T("preset-unknown", r"tune config key 'base\.preset' = 'foo': allowed: thesis",
      {"base": {"preset": '"foo"'}}),
    T("formulation-unknown", r"tune config key 'base\.formulation' = 'magic'",
      {"base": {"formulation": '"magic"'}}),
    T("base-config-missing", r"tune config key 'base\.config': cannot read config "
      r"'.*none\.toml'", {"base": {"config": '"@tmp/none.toml"'}}),
    T("base-config-bad", r"tune config key 'base\.config': .*vehicle\.mass' = 1e\+308",
      {"base": {"config": '"@tmp/base.toml"'}}, files={"base.toml": "[vehicle]\nmass = 1e308\n"}),
    T("preset-and-config", r"give exactly one of base\.preset and base\.config",
      {"base": {"preset": '"thesis"', "config": '"@tmp/base.toml"'}},
      files={"base.toml": ""}),
    T("alpha-reversed", r"search\.alpha' = \[0\.05, 0\.0\]: needs low < high",
      {"search": {"alpha": "[0.05, 0.0]"}}),
    T("alpha-negative", r"search\.alpha' = \[-0\.1, 0\.05\]: needs low >= 0",
      {"search": {"alpha": "[-0.1, 0.05]"}}),
    T("mu-abs-zero", r"search\.mu_abs' = \[0\.0, 1\.0\]: needs low > 0",
      {"search": {"mu_abs": "[0.0, 1.0]"}}),
    T("mu-mode", r"search\.mu_mode' = 'each'", {"search": {"mu_mode": '"each"'}}),
    T("eps-length", r"search\.eps' .*must be a list of 6 intervals",
      {"search": {"eps": "[[1.0, 2.0]]"}}),
    T("level-unknown", r"objective\.level' = 'wheel'", {"objective": {"level": '"wheel"'}}),
    T("t-final-zero", r"objective\.t_final' = 0\.0: must be a number in \(0, 1e9\] s",
      {"objective": {"t_final": "0.0"}}),
    T("dt-not-dividing", r"objective\.dt' = 0\.03: must give a valid time grid",
      {"objective": {"dt": "0.03"}}),
    T("t-final-1e9", r"objective\.t_final = 1e\+09 s / objective\.dt = 0\.05 s gives 2e\+10 "
      r"integration steps", {"objective": {"t_final": "1e9", "window": "5.0"}}),
    T("n-ic-zero", r"objective\.n_ic' = 0: must be an integer >= 1",
      {"objective": {"n_ic": "0"}}),
    T("n-ic-memory", r"objective\.n_ic = 1000000000 x objective\.n_profiles = 2 = 2e\+09 pairs "
      r"needs about .* GB of memory", {"objective": {"n_ic": "1000000000"}}),
    T("chunk-size-1e9", r"objective\.chunk_size' = 1000000000 needs about",
      {"objective": {"chunk_size": "1000000000"}}),
    T("theta-range-huge", r"objective\.theta_range' = \[-1e\+300, 1e\+300\]: must lie within "
      r"\|theta\| <= 10 pi", {"objective": {"theta_range": "[-1e300, 1e300]"}}),
    T("heldout-sets-few", r"heldout\.sets' = 3: must be an integer >= 8",
      {"heldout": {"sets": "3"}}),
    T("heldout-sets-many", r"heldout\.sets' = 1000000: must be <= 1,000",
      {"heldout": {"sets": "1000000"}}),
    T("lyapunov-samples", r"refine\.lyapunov_samples' = 1000000000000",
      {"refine": {"lyapunov_samples": "1000000000000"}}),
    T("unknown-section", r"tune config section '\[searches\]' is unknown",
      {"searches": {"alpha": "[0, 1]"}}),
    T("unknown-key", r"tune config key 'objective\.tfinal' is unknown",
      {"objective": {"tfinal": "1"}}),
    T("config-binary", r"tune config '.*bin\.toml' is not UTF-8 text", None, "@tmp/bin.toml",
      files={"bin.toml": BINARY}),
    T("config-missing", r"cannot read tune config '.*none\.toml'", None, "@tmp/none.toml"),
    T("trials-zero", r"--trials = 0: must be an integer >= 1", None, "--trials", "0"),
    T("workers-zero", r"--workers = 0: must be an integer >= 1", None, "--workers", "0"),
    T("trials-text", r"argument --trials: expected an integer of at most 18 ASCII digits, "
      r"found 'many'", None, "--trials", "many"),

    # ---- reproduce ---------------------------------------------------------------------
    Case("reproduce-out-file", "reproduce", 2, r"--out '.*afile' is a file; expected a folder",
         args=["--out", "@tmp/afile"], files={"afile": "x"}),
    Case("reproduce-out-not-empty", "reproduce", 2, r"--out '.*full' exists and is not empty; "
         r"pass --force", args=["--out", "@tmp/full"], files={"full": None, "full/x": "x"}),
    Case("reproduce-out-under-file", "reproduce", 2, r"'.*afile' is not a folder",
         args=["--out", "@tmp/afile/sub"], files={"afile": "x"}),
    Case("reproduce-unknown-option", "reproduce", 2, r"unrecognized arguments: --preset",
         args=["--preset", "thesis"]),
    Case("command-misspelt", "reproduc", 2, r"invalid choice: 'reproduc'"),
]

# Input that is only bad for its size or script: numbers in other scripts' digits, integers
# beyond 64 bits or beyond Python's int-string limit, nesting beyond any real file, and a
# sampling interval longer than the run. Each is bad input (exit 2), never an internal error.
DEEP = "[" * 100_000 + "]" * 100_000
CASES += [
    M("x0-full-width-digits", 2, r"--x0: entry 1 \('０\.5'\) is not a number in ASCII",
      "--x0", "０.5,0,0"),
    M("t-final-full-width-digits", 2, r"argument --t-final: expected a number in ASCII digits, "
      r"found '１０'", "--t-final", "１０"),
    M("dt-save-longer-than-the-run", 2, r"--dt-save: expected a sampling interval <= --t-final "
      r"= 1 s, found 5 s", "--dt-save", "5"),
    Case("tune-trials-30-digits", "tune", 2, r"argument --trials: expected an integer of at "
         r"most 18 ASCII digits", args=["--trials", "1" * 30]),
    Case("tune-trials-full-width", "tune", 2, r"argument --trials: .*found '２'",
         args=["--trials", "２"]),
    W("seed-2-to-the-64", r"sweep config key 'simulation\.seed' = 18446744073709551616: must "
      r"be a seed, an integer in \[0, 4294967295\] \(32 bits\)",
      {"simulation": {"seed": str(2**64)}}),
    W("integer-of-5000-digits", r"sweep config '.*sweep\.toml' holds a number too long to read",
      {"simulation": {"chunk_size": "1" * 5000}}),
    W("nested-1e5-deep", r"sweep config '.*sweep\.toml' nests its tables or lists too deeply",
      {"simulation": {"dt": DEEP}}),
    W("nested-40-deep", r"sweep config '.*sweep\.toml' nests its tables or lists more than 32 "
      r"levels deep", {"simulation": {"dt": "[" * 40 + "]" * 40}}),
]

# Every number has a stated range, checked before any work: sizes (the CPU devices a sweep
# splits the host into, the tuning's trials and workers), design settings (the decay rate
# alpha, the multipliers and caps), gains, voltages, rates, times and seeds (32 bits); a
# searched tune interval lies inside the synthesis key's own range. Numbers are numbers: a
# string or a boolean is refused wherever a number stands, knots of a profile included. Time
# grids are consistent: dt_save <= t_final, both multiples of dt.
TUNE_VT = {"base": {"preset": '"thesis-vt"'}}
CASES += [
    W("cpu-devices-1e6", r"sweep config key 'simulation\.cpu_devices' = 1000000: must be "
      r"\"auto\" or an integer in \[1, 256\] \(CPU devices\)",
      {"simulation": {"cpu_devices": "1000000"}}),
    Case("tune-trials-1e9", "tune", 2, r"--trials = 1000000000: must be an integer in "
         r"\[1, 100,000\]", args=["--trials", "1000000000"]),
    Case("tune-workers-1e6", "tune", 2, r"--workers = 1000000: must be an integer in "
         r"\[1, 256\]", args=["--workers", "1000000"]),
    T("search-alpha-beyond-1", r"tune config key 'search\.alpha' = \[0\.0, 2\.0\]: must lie "
      r"within \[0, 1\) 1/s \(the allowed range of the synthesis config key lmi\.alpha\)",
      {"search": {"alpha": "[0.0, 2.0]"}}),
    T("search-mu-abs-huge", r"search\.mu_abs' = \[1\.0, 10000000\.0\]: must lie within "
      r"\(0, 1e6\] \(the allowed range of the synthesis config key \|lmi\.mu\|\)",
      {"search": {"mu_abs": "[1.0, 1e7]"}}),
    T("search-eps-huge", r"search\.eps\[5\]' = \[1\.0, 1000000000000000\.0\]: must lie within "
      r"\[1e-12, 1e12\]", {"search": {"eps": "[" + "[1.0, 2.0], " * 5 + "[1.0, 1e15]]"}}),
    T("search-k1-huge", r"search\.k1' = \[0\.1, 1000\.0\]: must lie within \[0, 100\] 1/s "
      r"\(the allowed range of the synthesis config key target\.k1\)",
      {**TUNE_VT, "search": {"k1": "[0.1, 1000.0]"}}),
    T("search-slab-multiplier-huge", r"search\.slab_multiplier' = \[0\.1, 1000000000\.0\]: "
      r"must lie within \(0, 1000\]", {**TUNE_VT, "search": {"slab_multiplier": "[0.1, 1e9]"}}),
    T("objective-seed-2-to-the-32", r"objective\.seed' = 4294967296: must be a seed, an "
      r"integer in \[0, 4294967295\]", {"objective": {"seed": str(2**32)}}),
    T("heldout-seed-2-to-the-64", r"heldout\.seed' = 18446744073709551616: must be a seed",
      {"heldout": {"seed": str(2**64)}}),
    T("heldout-seeds-beyond-32-bits", r"heldout\.seed' = 4294967290: must leave the held-out "
      r"sets' seeds heldout\.seed \+ k \(k < heldout\.sets = 8\) <= 4294967295",
      {"heldout": {"seed": "4294967290"}}),
    T("sampler-seed-negative", r"search\.sampler_seed' = -1: must be a seed",
      {"search": {"sampler_seed": "-1"}}),
    T("v-limit-1e9", r"objective\.v_limit' = 1000000000\.0: must be a number in \(0, 10000\] V",
      {"objective": {"v_limit": "1e9"}}),
    T("w-gain-inf", r"objective\.w_gain' = inf: must be a number in \[0, 1e6\]",
      {"objective": {"w_gain": "inf"}}),
    T("backstepping-gain-huge", r"objective\.backstepping_gain' = 1e\+300: must be a number "
      r"in \(0, 1e6\] 1/s or \"alpha/2\"", {"objective": {"backstepping_gain": "1e300"}}),
    T("learning-rate-1e9", r"refine\.learning_rate' = 1000000000\.0: must be a number in "
      r"\(0, 1000\]", {"refine": {"learning_rate": "1e9"}}),
    T("refine-n-ic-1e10", r"refine\.n_ic' = 10000000000: must be <= 1,000,000,000",
      {"refine": {"n_ic": "10000000000"}}),
    T("t-final-bool", r"objective\.t_final' = True: must be a finite number",
      {"objective": {"t_final": "true"}}),
    T("dt-save-beyond-t-final", r"objective\.dt' = 0\.05: must give a valid time grid with "
      r"objective\.dt_save = 50\.0 and objective\.t_final = 20\.0",
      {"objective": {"dt_save": "50.0"}}),
    C("alpha-2", "[lmi]\nalpha = 2\n", r"config key 'lmi\.alpha' = 2: must be a number in "
      r"\[0, 1\) 1/s"),
    C("alpha-1e308", "[lmi]\nalpha = 1e308\n", r"lmi\.alpha' = 1e\+308: must be a number in "
      r"\[0, 1\) 1/s"),
    C("alpha-string", "[lmi]\nalpha = \"0.01\"\n", r"lmi\.alpha' = '0\.01': must be a finite "
      r"number"),
    C("alpha-bool", "[lmi]\nalpha = true\n", r"lmi\.alpha' = True: must be a finite number"),
    C("q-min-1e300", "[lmi]\nq_min = 1e300\n", r"lmi\.q_min' = 1e\+300: must be a number in "
      r"\[1e-6, 1e6\]"),
    C("cond-max-1e12", "[lmi]\ncond_max = 1e12\n", r"lmi\.cond_max' = 1000000000000\.0: must "
      r"be a number in \[1, 1e8\]"),
    C("k-lim-inf", "[lmi]\nk_lim = inf\n", r"lmi\.k_lim' = inf: must be a number in \(0, 1e6\]"),
    C("y-lim-huge", "[lmi]\nY_lim = [1e300, 1.0, 1.0]\n", r"lmi\.Y_lim\[0\]' = 1e\+300: must "
      r"be a number in \(0, 1e6\]"),
    C("mu-huge", "[lmi]\nmu = -1e300\n", r"lmi\.mu\[0\]' = -1e\+300: must be a number in "
      r"\[-1e6, 0\)"),
    C("eps-bool", "[lmi]\neps = [1.0, 1.0, true, 1.0, 1.0, 1.0]\n", r"lmi\.eps\[2\]' = True: "
      r"must be a number in"),
    C("k1-huge", "[target]\nk1 = 1e9\n", r"target\.k1' = 1000000000\.0: must be a number in "
      r"\[0, 100\] 1/s"),
    C("v-max-inf", "[target]\nv_max = inf\n", r"target\.v_max' = inf"),
    C("fixed-margin-2", "[region]\nfixed_margin = 2.0\n", r"region\.fixed_margin' = 2\.0: "
      r"must be a number in \(0, 1\]"),
    C("slab-multiplier-1e9", "[region]\nslab_multiplier = 1e9\n", r"region\.slab_multiplier'"),
    C("box-y1-1e9", "[region]\nbox_y1 = 1e9\n", r"region\.box_y1' = 1000000000\.0: must be a "
      r"number in \(0, 1000\] m"),
    W("dead-zone-inf", r"simulation\.dead_zone' = inf: must be a width in \[0, 10000\] V",
      {"simulation": {"dead_zone": "inf", "level": '"actuator"'}}),
    W("current-ki-inf", r"simulation\.current_ki' = inf: must be a gain in \(0, 1e6\] ohm/s",
      {"simulation": {"current_ki": "inf"}}),
    W("noise-theta-1e9", r"perturbation\.noise_theta' = 1000000000\.0: must be a standard "
      r"deviation in \[0, 1000\] rad", {"perturbation": {"noise_theta": "1e9"}}),
    W("noise-rate-1e12", r"perturbation\.noise_rate' = 1000000000000\.0: must be a rate in "
      r"\(0, 1e6\] Hz", {"perturbation": {"noise_rate": "1e12"}}),
    W("torque-limit-inf", r"perturbation\.torque_limit' = inf: must be a torque in "
      r"\(0, 1000\] N m", {"perturbation": {"torque_limit": "inf"}}),
    W("perturbation-seed-2-to-the-32", r"perturbation\.seed' = 4294967296: must be a seed, "
      r"an integer in \[0, 4294967295\] \(32 bits\)", {"perturbation": {"seed": str(2**32)}}),
    W("estimate-kinematic", r"simulation\.estimate_gains' = 1\.0: must not be given at the "
      r"kinematic level", {"simulation": {"estimate_gains": "1.0"}}),
    W("estimate-zero", r"simulation\.estimate_gains' = 0\.0: must be a gain in \(0, ",
      {"simulation": {"estimate_gains": "0.0", "level": '"dynamic"'}}),
    W("estimate-three", r"simulation\.estimate_gains' = \[1\.0, 1\.0, 1\.0\]: must be a gain "
      r"in .* or a list \[gamma_u, gamma_r\] of two",
      {"simulation": {"estimate_gains": "[1.0, 1.0, 1.0]", "level": '"dynamic"'}}),
    W("estimate-string", r"simulation\.estimate_gains'",
      {"simulation": {"estimate_gains": '"1"', "level": '"dynamic"'}}),
    W("estimate-baseline", r"simulation\.estimate_gains' = 1\.0: must not be given .* with "
      r"law = \"soeanto\"",
      {"simulation": {"estimate_gains": "1.0", "level": '"dynamic"', "law": '"soeanto"'}}),
    W("budget-negative", r"simulation\.torque_budget' = -1\.0: must be a torque in \(0, ",
      {"simulation": {"torque_budget": "-1.0", "level": '"dynamic"'}}),
    W("budget-kinematic", r"simulation\.torque_budget' = 1\.0: must not be given at the "
      r"kinematic level", {"simulation": {"torque_budget": "1.0"}}),
    W("heading-unknown", r"convergence\.heading' = 'wheel'",
      {"convergence": {"heading": '"wheel"'}}),
    W("slip-min-alone", r"perturbation\.slip_min' = 0\.0: needs perturbation\.slip_max "
      r"\(each pair draws U\[slip_min, slip_max\]\)", {"perturbation": {"slip_min": "0.0"}}),
    W("slip-min-above-max", r"perturbation\.slip_min' = 0\.02: must be <= slip_max = 0\.01",
      {"perturbation": {"slip_min": "0.02", "slip_max": "0.01"}}),
    W("slip-max-20", r"perturbation\.slip_max' = 20\.0: must be a velocity within ±10 m/s",
      {"perturbation": {"slip_min": "0.0", "slip_max": "20.0"}}),
    W("slip-and-its-range", r"perturbation\.slip_min' = 0\.0: must not be given with "
      r"perturbation\.slip \(a fixed value, or a range", {"perturbation": {
          "slip": "0.001", "slip_min": "0.0", "slip_max": "0.01"}}),
    W("torque-bias-range-kinematic", r"perturbation\.torque_bias_min' = -0\.1: must not be "
      r"given at level \"kinematic\"", {"perturbation": {"torque_bias_min": "-0.1",
                                                          "torque_bias_max": "0.1"}}),
    W("torque-bias-min-above-max-left", r"perturbation\.torque_bias_min' = \[-0\.1, 0\.2\]: "
      r"must be <= torque_bias_max = \[0\.1, 0\.1\] \(on each wheel\)", {
          "simulation": {"level": '"dynamic"'},
          "perturbation": {"torque_bias_min": "[-0.1, 0.2]", "torque_bias_max": "[0.1, 0.1]"}}),
    W("torque-bias-max-three-wheels", r"perturbation\.torque_bias_max' = \[0\.1, 0\.1, 0\.1\]: "
      r"must be a torque within ±1000 \[N m\] or a list \[right, left\] of two", {
          "simulation": {"level": '"dynamic"'},
          "perturbation": {"torque_bias_min": "-0.1", "torque_bias_max": "[0.1, 0.1, 0.1]"}}),
    W("torque-bias-min-string", r"perturbation\.torque_bias_min' = '-0\.1'", {
          "simulation": {"level": '"dynamic"'},
          "perturbation": {"torque_bias_min": '"-0.1"', "torque_bias_max": "0.1"}}),
    W("chunk-size-2-to-the-40", r"simulation\.chunk_size' = 1099511627776: must be a positive "
      r"integer <= 1,000,000,000", {"simulation": {"chunk_size": str(2**40)}}),
    W("profiles-count-1e10", r"profiles\.count' = 10000000000: must be a positive integer "
      r"<= 1,000,000,000", {"profiles": {"count": "10000000000"}}),
    W("counts-1e10", r"initial_conditions\.counts\.theta' = 10000000000: must be a positive "
      r"integer <= 1,000,000,000", {"initial_conditions": {
          "counts": "{ theta = 10000000000, s1 = 2, y1 = 3 }"}}),
    W("sobol-2-to-the-50", r"initial_conditions\.n' = 1125899906842624: must be a power of "
      r"two in \[1, 2\^40\]", {"initial_conditions": {"sampling": '"sobol"', "counts": None,
                                                       "n": str(2**50)}}),
    W("t-final-400-digits", r"simulation\.t_final' = 1000+: must be an integer in "
      r"\[-9223372036854775808, 9223372036854775807\]",
      {"simulation": {"t_final": "1" + "0" * 400}}),
    W("t-final-1e10", r"simulation\.t_final' = 10000000000\.0: must be a positive number of "
      r"seconds <= 1e\+09", {"simulation": {"t_final": "1e10"}}),
    W("t-final-bool", r"simulation\.t_final' = True: must be a finite number",
      {"simulation": {"t_final": "true"}}),
    W("curvatures-strings", r"profiles\.curvatures' = \['0\.1', 0\.2\]: must be a non-empty "
      r"list of curvatures", {"profiles": {"kind": '"constant"', "curvatures": '["0.1", 0.2]'}}),
    W("curvatures-bools", r"profiles\.curvatures' = \[True, False\]: must be a non-empty list",
      {"profiles": {"kind": '"constant"', "curvatures": "[true, false]"}}),
    W("dt-save-beyond-t-final", r"simulation\.dt_save' = 50\.0: must be an interval <= "
      r"t_final = 20\.0 \(a multiple of dt that divides t_final\)",
      {"simulation": {"dt_save": "50.0"}}),
    M("saturation-1e300", 2, r"--saturation: expected a positive, finite voltage \[V\] <= "
      r"10000, found 1e\+300", "--level", "actuator", "--x0", "0,0,0", "--saturation", "1e300"),
    M("dead-zone-1e300", 2, r"--dead-zone: expected a width in \[0, 10000\] V, found 1e\+300",
      "--level", "actuator", "--x0", "0,0,0", "--dead-zone", "1e300"),
    M("estimate-kinematic", 2, r"--estimate-gains: acts in the torque law: expected --level "
      r"dynamic or actuator, found 'kinematic'", "--estimate-gains", "1"),
    M("estimate-zero", 2, r"--estimate-gains: expected a positive, finite gain \[1/s\^2\]",
      "--estimate-gains", "0", "--level", "dynamic"),
    M("budget-nan", 2, r"--torque-budget: expected a positive, finite torque \[N m\]",
      "--torque-budget", "nan", "--level", "dynamic"),
    M("budget-kinematic", 2, r"--torque-budget: acts in the torque law", "--torque-budget",
      "1"),
    M("k-vel-1e300", 2, r"--k-vel: expected a positive, finite gain \[1/s\] <= 1e\+06, found "
      r"1e\+300", "--k-vel", "1e300"),
    M("t-final-not-a-multiple-of-dt", 2, r"--t-final: expected a multiple of the fixed step "
      r"--dt = 0\.05 s, found 1\.03 s", "--t-final", "1.03"),
]


def R(cid, match, axes):  # noqa: N802 - a robustness study over the default sweep config
    base = "".join(f"[base.{sec}]\n" + "".join(f"{k} = {v}\n" for k, v in keys.items())
                   for sec, keys in SWEEP.items())
    text = base + "".join(f'[[axis]]\nname = "a{i}"\nkey = "simulation.saturation"\n'
                          f"levels = {levels}\n" for i, levels in enumerate(axes))
    return Case(f"robustness-{cid}", "robustness", 2, match, files={"r.toml": text},
                args=["@tmp/r.toml", "--controller", str(CONTROLLER), "--out", "@tmp/study"])


CASES += [
    R("levels-1e4", r"robustness config key 'axis\[0\]\.levels' holds 10000 levels: must be "
      r"a list of 2 to 100 levels", [json.dumps(["off", *range(1, 10000)])]),
    R("axes-1000", r"robustness config key 'axis' holds 1000 \[\[axis\]\] tables: must be 1 "
      r"to 100", ['["off", 1.0]'] * 1000),
]
BAD_PROFILES.update({
    "t-booleans": (json.dumps({"t": [False, True], "c": [0, 0]}),
                   r"'t' and 'c' must be lists of numbers, found False at t\[0\]"),
    "c-booleans": (json.dumps({"t": [0, 1], "c": [0, True]}),
                   r"'t' and 'c' must be lists of numbers, found True at c\[1\]"),
    "t-numbers-as-strings": (json.dumps({"t": [0, "1"], "c": [0, 0]}),
                             r"'t' and 'c' must be lists of numbers, found '1' at t\[1\]"),
})
# integral action: only with the virtual-target formulation, a 4th Y_lim entry only with it
VT_TARGET = "[target]\nmode = \"soeanto\"\n"
CASES += [
    C("integral-fixed-target", "[integral]\nenabled = true\n",
      r"config key 'integral\.enabled' = True: is allowed only with the 'virtual-target' "
      r"formulation \(target\.mode = 'soeanto' or 'lmi'\), not target\.mode = 'fixed'"),
    C("integral-enabled-text", VT_TARGET + "[integral]\nenabled = \"yes\"\n",
      r"config key 'integral\.enabled' = 'yes': must be true or false"),
    C("integral-box-zero", VT_TARGET + "[integral]\nenabled = true\nbox = 0.0\n",
      r"config key 'integral\.box' = 0\.0: must be a number in \(0, 1e6\] m s"),
    C("integral-box-inf", VT_TARGET + "[integral]\nenabled = true\nbox = inf\n",
      r"config key 'integral\.box' = inf"),
    C("integral-unknown-key", VT_TARGET + "[integral]\nof = \"s1\"\n",
      r"config key 'integral\.of' is unknown"),
    C("y-lim-4-without-integral", VT_TARGET + "[lmi]\nY_lim = [2.0, 20.0, 20.0, 1.0]\n",
      r"config key 'lmi\.Y_lim' = \[2\.0, 20\.0, 20\.0, 1\.0\]: must be a list of 3 numbers "
      r"\(one per state\); a 4th \(for z\) only with integral\.enabled = true"),
    C("y-lim-5", VT_TARGET + "[integral]\nenabled = true\n[lmi]\nY_lim = [1.0, 1.0, 1.0, 1.0, "
      "1.0]\n", r"config key 'lmi\.Y_lim' = \[1\.0, 1\.0, 1\.0, 1\.0, 1\.0\]: must be a list "
      r"of 3 numbers \(one per state\), or 4 with integral\.enabled = true"),
    C("integral-contains-4", VT_TARGET + "[integral]\nenabled = true\n[region]\ncontains = "
      "[[0.0, 0.0, 0.0, 1.0]]\n", r"region\.contains"),
]
BAD_ARTIFACTS.update({
    "nested-1e5-deep": (DEEP, r"controller artifact '.*art\.json' nests its tables or lists "
                              r"too deeply"),
    "integer-of-5000-digits": ('{"format": ' + "7" * 5000 + "}",
                               r"controller artifact '.*art\.json' holds a number too long"),
})
BAD_PROFILES.update({
    "nested-40-deep": ("[" * 40 + "]" * 40, r"profile '.*p\.json' nests its tables or lists "
                                             r"more than 32 levels deep"),
})

# the controller artifacts and profiles, for both commands that read them
for name, (content, match) in BAD_ARTIFACTS.items():
    target = "@tmp/nope.json" if content is None else "@tmp/art.json"
    files = {} if content is None else {"art.json": content}
    CASES.append(M(f"controller-{name}", 2, match, "--controller", target, files=files))
    CASES.append(W(f"controller-{name}", match, None, "--controller", target, files=files))
for name, (content, match) in BAD_PROFILES.items():
    CASES.append(M(f"profile-{name}", 2, match, "--profile", "@tmp/p.json",
                   files={"p.json": content}))


def _snapshot(folder: Path) -> dict[str, str]:
    """Every file and folder under `folder`, with a hash of each file's bytes."""
    out = {}
    for path in sorted(folder.rglob("*")):
        rel = str(path.relative_to(folder))
        out[rel] = "dir" if path.is_dir() else hashlib.sha256(path.read_bytes()).hexdigest()
    return out


@pytest.fixture()
def nothing_runs(monkeypatch):
    """Replace every slow stage by a stand-in that fails loudly: a case that gets past the
    checks to the solver, the integrators, the sweep, the tuning or the reproduction ends as
    an internal error (exit 1), which its exit-code assertion catches."""
    import pwapv_jax
    import synthesis
    from pwapv import _reproduce, _sweep_run, _tune_study

    def stop(*args, **kwargs):
        raise AssertionError("a malformed input reached the work")

    monkeypatch.setattr(synthesis, "Synthesizer", stop)
    monkeypatch.setattr(pwapv_jax, "simulate", stop)
    monkeypatch.setattr(_sweep_run, "sweep", stop)
    monkeypatch.setattr(pwapv_jax, "split_host_cpu", stop)
    monkeypatch.setattr(_tune_study, "Objective", stop)  # the workers build it there
    monkeypatch.setattr(_reproduce, "run_reproduce", stop)


def test_the_suite_is_large_and_covers_every_command():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids)), "case ids must be unique"
    assert len(CASES) >= 150
    commands = {c.command for c in CASES}
    assert {"synthesize", "simulate", "sweep", "tune", "reproduce"} <= commands


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_malformed_input_is_refused_cleanly(case, tmp_path, capsys, nothing_runs):
    argv = case.build(tmp_path)
    before = _snapshot(tmp_path)
    code = main(argv)
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    errors = [line for line in err.splitlines() if "error:" in line or "error " in line]
    assert len(errors) == 1, err
    assert errors[0].startswith("pwapv"), errors[0]
    assert re.search(case.match, errors[0]), f"{case.match!r} not in {errors[0]!r}"
    assert code == case.code, err
    assert _snapshot(tmp_path) == before  # nothing written, nothing changed
    assert "wrote" not in out


# ---- printed choices and warnings (accepted, but said) ------------------------------------
@pytest.fixture()
def stop_at_the_solve(monkeypatch):
    """The synthesis stops where the work would start: as if interrupted (exit 130)."""
    import synthesis

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(synthesis, "Synthesizer", interrupted)


@pytest.mark.parametrize("text,said", [
    ("", r"config '.*cfg\.toml' is empty: those sections take the thesis preset's values "
         r"\(\[vehicle\] mass = 6, inertia = 8, half_track = 0\.1, wheel_radius = 0\.05; "
         r"\[motor\] K_b = 0\.0001"),
    ("[lmi]\nalpha = 0.02\n", r"has no \[vehicle\], \[motor\], \[path\], \[partition\], "
                              r"\[approximation\], \[target\], \[region\]"),
    ("[vehicle]\nmass = 7.0\n[motor]\nK_m = 1.0\n[path]\nspeed = 0.1\n",
     r"has no \[partition\], \[approximation\], \[lmi\], \[target\], \[region\]: those "
     r"sections take the thesis preset's values$"),
])
def test_defaults_taken_are_printed(text, said, tmp_path, capsys, stop_at_the_solve):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(text)
    assert main(["synthesize", str(cfg), "--out", str(tmp_path / "c.json")]) == 130
    notes = [ln for ln in capsys.readouterr().err.splitlines() if ": note: " in ln]
    assert len(notes) == 1 and re.search(said, notes[0]), notes


def test_a_complete_config_prints_no_defaults_note(tmp_path, capsys, stop_at_the_solve):
    import synthesis

    data = synthesis.preset("thesis").to_dict()
    lines = []
    for section, keys in data.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in keys.items()]
    cfg = tmp_path / "cfg.toml"
    cfg.write_text("\n".join(lines) + "\n")
    assert synthesis.load_config(cfg) == synthesis.preset("thesis")
    assert main(["synthesize", str(cfg), "--out", str(tmp_path / "c.json")]) == 130
    assert ": note: " not in capsys.readouterr().err


def test_sweep_warns_for_profiles_outside_the_design(tmp_path, capsys, monkeypatch):
    """The warning `simulate` gives for a profile outside the design, for the sweep's
    profiles, computed from the config before any trajectory (here c in [-5, 5] and a rate
    above the design's 2 1/(m s) against the artifact's [-1, 1])."""
    import pwapv_jax

    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pwapv_jax, "split_host_cpu", stop)
    art = json.loads(CONTROLLER.read_text())["path"]
    (tmp_path / "sweep.toml").write_text(toml(SWEEP, {"profiles": {
        "c_min": "-5.0", "c_max": "5.0", "rate_max": "4.0"}}))
    argv = ["sweep", str(tmp_path / "sweep.toml"), "--controller", str(CONTROLLER), "--out",
            str(tmp_path / "s.nc")]
    assert main(argv) == 130
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if ": warning: " in ln]
    lo, hi = art["curvature_min"], art["curvature_max"]
    assert warnings == [
        f"pwapv sweep: warning: the profiles' curvature spans [-5, 5] 1/m, outside the "
        f"design range [{lo:.4g}, {hi:.4g}]; the controller's design does not cover it",
        f"pwapv sweep: warning: the profiles' |dc/dt| reaches 4 1/(m·s), above the design "
        f"bound {art['curvature_rate_max']:.4g}; the controller's design does not cover it"]
    # inside the design: no warning
    (tmp_path / "sweep.toml").write_text(toml(SWEEP))
    assert main(argv) == 130
    assert ": warning: " not in capsys.readouterr().err


def test_simulate_and_sweep_share_the_design_range_words(tmp_path):
    """The sweep's check says what `pwapv_jax.check_limits` says of one profile spanning the
    same range at the same rate (an independent path to the same words)."""
    import pwapv_jax as pj

    path = {"curvature_min": -1.0, "curvature_max": 1.0, "curvature_rate_max": 2.0}
    cfg = pwapv.SweepConfig.from_dict({
        "initial_conditions": {"theta": [0, 1], "s1": [0, 1], "y1": [0, 1],
                               "counts": {"theta": 1, "s1": 1, "y1": 1}},
        "profiles": {"c_min": -3.0, "c_max": 2.0, "rate_max": 5.0}})
    profile = pj.CurvatureProfile(pj_array([0.0, 1.0, 2.0]), pj_array([-3.0, 2.0, 2.0]))
    assert cfg.design_problems(path) == pj.check_limits(profile, -1.0, 1.0, 2.0)


def pj_array(values):
    import jax.numpy as jnp

    return jnp.asarray(values, dtype=float)


# ---- the size estimates are estimates of something real -----------------------------------
def test_sweep_memory_estimate_scales_with_pairs_and_chunks():
    def cfg(counts, chunk):
        return pwapv.SweepConfig.from_dict({
            "simulation": {"chunk_size": chunk},
            "initial_conditions": {"theta": [0, 1], "s1": [0, 1], "y1": [0, 1],
                                   "counts": dict(zip(("theta", "s1", "y1"), counts))}})

    small, big = cfg((2, 3, 4), 8).memory_estimate(), cfg((20, 3, 4), 80).memory_estimate()
    assert cfg((2, 3, 4), 8).n_pairs == 24 and cfg((20, 3, 4), 80).n_pairs == 240
    assert big["pairs"] == pytest.approx(10 * small["pairs"])
    assert big["chunk_size"] == pytest.approx(10 * small["chunk_size"])
    default = pwapv.load_sweep_config(Path(__file__).parents[1] / "pwapv" / "examples"
                                      / "sweep.toml")
    default.check_size()  # the shipped sweep (11,560 pairs) is far inside the limits
    assert sum(default.memory_estimate().values()) < 0.05e9
    with pytest.raises(SweepInputError, match=r"1\.16e\+04 pairs needs about 0\.00\d+ GB "
                       r"of memory, above the limit of 0\.0001 GB"):
        default.check_size(max_memory_gb=1e-4)


def test_step_limit_counts_the_rk4_steps():
    cfg = pwapv.SweepConfig.from_dict({
        "simulation": {"t_final": 10.0, "dt": 0.01, "dt_save": 0.5},
        "convergence": {"window": 5.0},
        "initial_conditions": {"theta": [0, 1], "s1": [0, 1], "y1": [0, 1],
                               "counts": {"theta": 1, "s1": 1, "y1": 1}}})
    cfg.check_size(max_steps=1000)  # exactly 10 / 0.01 = 1000 steps: allowed
    with pytest.raises(SweepInputError, match=r"gives 1e\+03 integration steps per "
                       r"trajectory, above the limit of 999"):
        cfg.check_size(max_steps=999)


def test_x0_bounds_are_the_sweep_bounds():
    """simulate's --x0 and the sweep's ranges refuse at the same bound, by state."""
    from pwapv._simulate import parse_x0

    names = ("theta", "s1", "y1")
    for k, name in enumerate(names):
        bound = 10 * math.pi if name == "theta" else 1e3
        x0 = [0.0, 0.0, 0.0]
        x0[k] = bound
        parse_x0(",".join(map(repr, x0)), names)  # the bound itself is allowed
        x0[k] = bound * 1.001
        with pytest.raises(InputError, match=f"{name} = "):
            parse_x0(",".join(map(repr, x0)), names)
        ic = {"theta": [0, 1], "s1": [0, 1], "y1": [0, 1],
              "counts": {"theta": 1, "s1": 1, "y1": 1}}
        ic[name] = [-bound, bound]
        pwapv.SweepConfig.from_dict({"initial_conditions": ic})
        ic[name] = [-bound * 1.001, bound]
        with pytest.raises(SweepInputError, match=rf"initial_conditions\.{name}' = "):
            pwapv.SweepConfig.from_dict({"initial_conditions": ic})


# ---- the error tiers ----------------------------------------------------------------------
def _undecodable() -> UnicodeDecodeError:
    try:
        b"\xff".decode("utf-8")
    except UnicodeDecodeError as err:
        return err
    raise AssertionError("0xff decoded")


@pytest.mark.parametrize("make,said", [
    (lambda: OSError(28, "No space left on device", "/data/out.npz"),
     r"error: '/data/out\.npz': No space left on device$"),
    (MemoryError, r"error: out of memory; ask for less"),
    (lambda: TypeError("'<' not supported between instances of 'dict' and 'float'"),
     r"error: a value has the wrong type: '<' not supported .* \(at .*\); rerun with -v"),
    (_undecodable, r"error: an input file is not UTF-8 text \(byte 0: invalid start byte\)$"),
], ids=["OSError", "MemoryError", "TypeError", "UnicodeDecodeError"])
def test_error_tiers_are_one_line_with_exit_code_2(make, said, capsys):
    from pwapv import _errors

    try:
        raise make()
    except Exception as raised:
        assert _errors.report_error(raised, "simulate", 0) == 2
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and re.search(said, lines[0]), lines


def test_a_bug_keeps_its_traceback_under_verbose(capsys):
    from pwapv import _errors

    try:
        raise KeyError("no such key")
    except KeyError as err:
        assert _errors.report_error(err, "sweep", 0) == 1
        line = capsys.readouterr().err.strip()
        assert "internal error (a bug in pwapv" in line and "Traceback" not in line
        assert _errors.report_error(err, "sweep", 1) == 1
        text = capsys.readouterr().err
        assert text.startswith("Traceback") and "KeyError" in text


def test_a_multi_line_message_is_printed_on_one_line(capsys):
    from pwapv import _errors

    assert _errors.report_error(InputError("first\nsecond\n"), "tune", 0) == 2
    assert capsys.readouterr().err == "pwapv tune: error: first; second\n"


# ---- real processes (at most three: each pays the JAX import) -----------------------------
@pytest.mark.parametrize("argv,said", [
    (["synthesize", "@tmp/bin.toml", "--out", "@tmp/c.json"],
     r"pwapv synthesize: error: config '.*bin\.toml' is not UTF-8 text"),
    (["simulate", "--controller", str(CONTROLLER), "--profile", "@tmp/p.json", "--x0",
      "pi/0,0,0", "--out", "@tmp/t.npz"], r"--x0: entry 1 \('pi/0'\) divides by zero"),
])
def test_in_a_real_process(argv, said, tmp_path):
    (tmp_path / "bin.toml").write_bytes(BINARY)
    (tmp_path / "p.json").write_text(json.dumps(PROFILE))
    argv = [a.replace("@tmp", str(tmp_path)) for a in argv]
    before = _snapshot(tmp_path)
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    run = subprocess.run([sys.executable, "-m", "pwapv.cli", *argv], capture_output=True,
                         text=True, timeout=120, env=env)
    assert run.returncode == 2
    assert "Traceback" not in run.stderr + run.stdout
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and re.search(said, lines[0]), run.stderr
    assert _snapshot(tmp_path) == before


def test_the_limits_are_documented():
    """--max-memory and --max-steps are in the help of the commands that take them."""
    from pwapv.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.choices and "sweep" in a.choices).choices
    for name in ("synthesize", "simulate", "sweep"):
        text = sub[name].format_help()
        assert "--max-memory GB" in text, name
        assert ("--max-steps N" in text) == (name != "synthesize"), name


# ---- nothing half-written: a command that fails after its work leaves no output -----------
def _nan(x):
    return [_nan(v) for v in x] if isinstance(x, list) else math.nan


def _solved_then(failure: str):
    """A stand-in for `synthesis.Synthesizer` whose `run` has solved, then fails as `failure`
    says: the solver's result raises, the artifact it returns is invalid (NaN gains), or the
    write itself fails when the temporary file is renamed into place."""
    artifact = json.loads(CONTROLLER.read_text())

    class Solved:
        def __init__(self, cfg):
            self.cfg = cfg

        def run(self):
            if failure == "raises":
                raise ArithmeticError("the solver overflowed after 12 iterations")
            if failure == "invalid":
                artifact["decision"]["Y"] = _nan(artifact["decision"]["Y"])
            return artifact
    return Solved


@pytest.mark.parametrize("failure", ["raises", "invalid", "rename"])
def test_synthesize_failing_after_the_solve_leaves_no_file(failure, tmp_path, capsys,
                                                           monkeypatch):
    import synthesis

    monkeypatch.setattr(synthesis, "Synthesizer", _solved_then(failure))
    if failure == "rename":
        def full_disk(self, target):
            raise OSError(28, "No space left on device")
        monkeypatch.setattr(Path, "replace", full_disk)
    cfg = tmp_path / "cfg.toml"
    cfg.write_text("[lmi]\nalpha = 0.5\n")
    code = main(["synthesize", str(cfg), "--out", str(tmp_path / "c.json")])
    err = capsys.readouterr().err
    assert code in (1, 2), err
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cfg.toml"]  # no c.json, .tmp, lock


def test_an_empty_tune_config_runs_on_its_defaults_and_says_so(tmp_path, capsys,
                                                               monkeypatch):
    """An empty tune config is checked in a second and runs the defaults, with a note that
    names them; the study stops where the work would start (as if interrupted)."""
    import time

    from pwapv import _tune

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(_tune, "run_study", interrupted)
    (tmp_path / "tune.toml").write_text("")
    t0 = time.perf_counter()
    code = main(["tune", str(tmp_path / "tune.toml"), "--out", str(tmp_path / "study")])
    assert time.perf_counter() - t0 < 30
    assert code == 130
    notes = [ln for ln in capsys.readouterr().err.splitlines() if ": note: " in ln]
    assert len(notes) == 1, notes
    assert re.search(r"tune config '.*tune\.toml' is empty: every key takes its default "
                     r"\(base\.preset = 'thesis-robust'.*64 initial conditions x 16 profiles",
                     notes[0]), notes


@pytest.mark.parametrize("writer", ["reproduce", "tune-history"])
def test_a_figure_that_fails_half_way_leaves_no_file(writer, tmp_path, monkeypatch):
    """A figure whose write fails after its first bytes (a full disk, an interrupt) leaves
    neither the figure nor its temporary file."""
    from matplotlib.figure import Figure

    from pwapv import _reproduce, _tune_report

    def half_written(self, path, **kwargs):
        Path(path).write_bytes(b"\x89PNG half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", half_written)
    with pytest.raises(OSError, match="No space left"):
        if writer == "reproduce":
            _reproduce._save(Figure(), tmp_path, "fig.png", [])
        else:
            _tune_report.plot_history([{"trial": 0, "score": 1.0}], tmp_path / "fig.png")
    assert list(tmp_path.iterdir()) == []
