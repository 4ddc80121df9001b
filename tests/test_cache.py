"""The persistent compilation cache of the `pwapv` command line: a second process compiles
nothing new, `--no-cache` writes nothing, an unwritable folder warns and the run goes on.

The counts are JAX's own monitoring events, recorded in each child process by a small
wrapper around `pwapv.cli.main`: `/jax/compilation_cache/cache_misses` is recorded when a
compiled program is written to the cache, `cache_hits` when one is loaded from it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from _configs import sweep_toml


ROOT = Path(__file__).resolve().parents[1]
CONTROLLER = str(Path(__file__).parent / "data" / "jax_demo_controller.json")
MISSES, HITS = "/jax/compilation_cache/cache_misses", "/jax/compilation_cache/cache_hits"
REQUESTS = "/jax/compilation_cache/compile_requests_use_cache"
WRAPPER = """
import collections, json, sys
import jax
counts = collections.Counter()
jax.monitoring.register_event_listener(lambda event, **kw: counts.update([event]))
from pwapv.cli import main
rc = main(sys.argv[2:])
with open(sys.argv[1], "w") as f:
    json.dump(dict(counts), f)
sys.exit(rc)
"""


def _run(tmp_path: Path, name: str, args: list[str], cache: Path, **env) -> tuple[dict, str]:
    """Run `pwapv ARGS` in a fresh process with `PWAPV_CACHE_DIR=cache`; (the monitoring
    event counts, stderr)."""
    counts = tmp_path / f"{name}.json"
    # pwapv's own defaults: JAX's cache variables of the calling shell left out
    child = {k: v for k, v in os.environ.items() if not k.startswith("JAX_PERSISTENT_CACHE")
             and k != "JAX_COMPILATION_CACHE_DIR"}
    child.update(PWAPV_CACHE_DIR=str(cache), PYTHONPATH=os.pathsep.join(
        [str(ROOT), str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")]), **env)
    run = subprocess.run([sys.executable, "-c", WRAPPER, str(counts), *args], cwd=ROOT,
                         env=child, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    return json.loads(counts.read_text()), run.stderr


def _sweep_args(tmp_path: Path, name: str) -> list[str]:
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(sweep_toml(counts=(2, 1, 1)))  # 2 initial conditions x 2 profiles
    return ["sweep", str(cfg), "--controller", CONTROLLER, "--out", str(tmp_path / name),
            "-q"]


def _entries(cache: Path) -> list[Path]:
    return [p for p in cache.rglob("*-cache") if p.is_file()] if cache.exists() else []


@pytest.mark.slow
def test_second_process_compiles_nothing_new(tmp_path):
    cache = tmp_path / "cache"
    first, _ = _run(tmp_path, "first", _sweep_args(tmp_path, "a.nc"), cache)
    files = _entries(cache)
    assert first.get(MISSES, 0) >= 1 and len(files) == first[MISSES]
    # one subfolder per JAX version and platform holds them
    (folder,) = {p.parent for p in files}
    assert folder.parent == cache and folder.name.startswith("xla-jax")
    second, _ = _run(tmp_path, "second", _sweep_args(tmp_path, "b.nc"), cache)
    assert second.get(MISSES, 0) == 0, second  # nothing compiled was new
    assert second[REQUESTS] == first[REQUESTS]
    assert second.get(HITS, 0) >= first[MISSES], (first, second)
    assert second[HITS] == second[REQUESTS] - (first[REQUESTS] - first[MISSES]
                                               - first.get(HITS, 0))
    assert len(_entries(cache)) == len(files)


@pytest.mark.slow
def test_no_cache_writes_nothing(tmp_path):
    cache = tmp_path / "cache"
    counts, _ = _run(tmp_path, "off", ["--no-cache", *_sweep_args(tmp_path, "a.nc")], cache)
    assert counts.get(REQUESTS, 0) == 0 and counts.get(MISSES, 0) == 0, counts
    assert _entries(cache) == []


def test_unwritable_folder_warns_and_the_command_runs(tmp_path, monkeypatch, capsys):
    from pwapv import cli
    from pwapv._cache import active_cache_folder, use_cache_folder

    before = active_cache_folder()

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("PWAPV_CACHE_DIR", str(blocker / "cache"))  # below a file: no folder
    try:
        assert cli.main(_sweep_args(tmp_path, "a.nc")) == 0
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
        assert err[0].startswith("pwapv sweep: warning: the compilation cache folder ")
        assert "cannot be written" in err[0] and "running without it" in err[0]
        assert (tmp_path / "a.nc").is_file()
        assert active_cache_folder() is None
    finally:
        use_cache_folder(before)  # this process's later tests: as they were


def test_library_import_leaves_jax_alone(tmp_path):
    """`import pwapv` sets no cache; `enable_compilation_cache(path)` uses the versioned
    subfolder of `path`, JAX_COMPILATION_CACHE_DIR as it is."""
    code = ("import jax, pwapv, os, sys\n"
            "assert jax.config.jax_compilation_cache_dir is None\n"
            "p = pwapv.enable_compilation_cache(sys.argv[1])\n"
            "assert jax.config.jax_compilation_cache_dir == str(p), p\n"
            "print(p)\n"
            "del os.environ['PWAPV_CACHE_DIR']\n"
            "os.environ['JAX_COMPILATION_CACHE_DIR'] = sys.argv[2]\n"
            "print(pwapv.enable_compilation_cache())\n")
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(PWAPV_CACHE_DIR=str(tmp_path / "unused"), PYTHONPATH=str(ROOT))
    run = subprocess.run([sys.executable, "-c", code, str(tmp_path / "root"),
                          str(tmp_path / "jax-own")], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    mine, jax_own = run.stdout.split()
    assert Path(mine).parent == tmp_path / "root" and Path(mine).is_dir()
    assert Path(jax_own) == tmp_path / "jax-own" and Path(jax_own).is_dir()
    assert not (tmp_path / "unused").exists()
