"""A run sharded over 2 (fake CPU) devices equals the single-device run (the sweep file bit for
bit)."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from _sweepfiles import assert_same_sweep_file

import pwapv
import pwapv_jax as pj
from pwapv_jax import _evaluate as ev
from pwapv_jax._sharding import make_mesh, shard_batch_fn


# Slow as a whole: subprocesses with forced host devices, each compiling the sweep.
pytestmark = pytest.mark.slow


ROOT = Path(__file__).parent.parent
CONTROLLER = ROOT / "tests" / "data" / "jax_demo_controller.json"
CONFIG = textwrap.dedent("""
    [simulation]
    level = "kinematic"
    t_final = 20.0
    dt = 0.05
    dt_save = 0.5
    chunk_size = 7
    [convergence]
    window = 5.0
    [initial_conditions]
    sampling = "sobol"
    theta = [-3.0, 3.0]
    s1 = [-0.5, 0.5]
    y1 = [-0.5, 0.5]
    n = 16
    [profiles]
    count = 2
    n_pieces = 2
""")

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import pwapv
    import pwapv_jax as pj
    from pwapv_jax._sharding import make_mesh
    from jax.sharding import AxisType
    cfg_path, out, npz = sys.argv[1:4]
    mesh = make_mesh()
    assert len(jax.devices()) == 2 and mesh.devices.size == 2, jax.devices()
    assert mesh.axis_types == (AxisType.Auto,)
    cfg = pwapv.load_sweep_config(cfg_path)
    art = pwapv.load_artifact(sys.argv[4])
    # sharding = "auto" picks up both devices
    pwapv.sweep(cfg, art, pwapv.artifact_hash(sys.argv[4]), out, progress=False)
    p = pj.build_problem(cfg, art)
    import pwapv_jax as pj
    from pwapv_jax._evaluate import evaluate
    loop = pj.ClosedLoop.build(p.loop.controller, p.loop.plant, "dynamic")
    P, I = p.profiles.size, len(p.x0s)
    got = evaluate(loop, p.profiles, np.tile(p.x0s, (P, 1)), np.repeat(np.arange(P), I),
                   p.settings, chunk_size=5, mesh=mesh)
    np.savez(npz, **got)
    print(json.dumps([str(d) for d in mesh.devices.ravel()]))
""")


def test_sharded_run_equals_single_device_run(tmp_path):
    cfg_path = tmp_path / "shard.toml"
    cfg_path.write_text(CONFIG)
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu"}
    res = subprocess.run([sys.executable, "-c", SCRIPT, str(cfg_path), str(tmp_path / "two.nc"),
                          str(tmp_path / "two.npz"), str(CONTROLLER)], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert len(json.loads(res.stdout.strip().splitlines()[-1])) == 2

    assert len(jax.devices()) == 1  # this process: one device
    cfg = pwapv.load_sweep_config(cfg_path)
    art = pwapv.load_artifact(CONTROLLER)
    pwapv.sweep(cfg, art, pwapv.artifact_hash(CONTROLLER), tmp_path / "one.nc", progress=False)
    assert_same_sweep_file(tmp_path / "one.nc", tmp_path / "two.nc")

    p = pj.build_problem(cfg, art)
    P, I = p.profiles.size, len(p.x0s)
    loop = pj.ClosedLoop.build(p.loop.controller, p.loop.plant, "dynamic")
    one = ev.evaluate(loop, p.profiles, np.tile(p.x0s, (P, 1)), np.repeat(np.arange(P), I),
                      p.settings, chunk_size=5)
    two = np.load(tmp_path / "two.npz")
    # At the dynamic level XLA's CPU code for a vmap of width 3 (per device) and of width 6
    # may round the last bit differently (fused multiply-adds in vectorised vs remainder
    # loops), so the comparison there is to 1e-13, and the flags must agree exactly.
    for k in ev.METRICS:
        np.testing.assert_allclose(two[k], one[k], rtol=1e-13, atol=1e-15, err_msg=k)
    for k in ("failed", "converged", "switches"):
        np.testing.assert_array_equal(two[k], one[k], err_msg=k)
    assert one["switches"].max() >= 1 and np.isfinite(one["peak_T"]).all()


def test_mesh_over_one_device_runs_the_same_code_path(count_traces):
    mesh = make_mesh()
    art = pwapv.load_artifact(CONTROLLER)
    loop = pj.ClosedLoop.build(pj.PWAPVController.from_artifact(art),
                               pj.Plant.from_artifact(art), "kinematic")
    prof = ev.stack_profiles([pj.random_profile(0, 10.0, -1, 1, 2, n_pieces=2)])
    s = ev.EvalSettings.make(10.0, 0.05, 0.5, window=5.0)
    x0s = np.random.default_rng(0).uniform(-1, 1, (9, 3))
    a = ev.evaluate(loop, prof, x0s, np.zeros(9, int), s, chunk_size=4, mesh=mesh)
    b = ev.evaluate(loop, prof, x0s, np.zeros(9, int), s, chunk_size=4)
    for k in ev.METRICS:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # the sharded executable is JAX's cached one: a second run with a new mesh object over
    # the same devices and new tunable values traces nothing again
    with count_traces("_sharded_call") as traces:
        tighter = ev.EvalSettings.make(10.0, 0.05, 0.5, theta_tol=0.01, window=5.0)
        ev.evaluate(loop, prof, x0s, np.zeros(9, int), tighter, chunk_size=4,
                    mesh=make_mesh())
    assert len(traces) == 0


def test_shard_batch_fn_keeps_the_argument_order():
    """Replicated arguments first, batched ones last, as the wrapped function takes them;
    a batch that does not divide over the devices is refused."""
    mesh = make_mesh()

    def fn(scale, offset, xs, ys):
        return scale * xs + offset - ys

    run = shard_batch_fn(fn, mesh, n_replicated=2)
    xs, ys = np.arange(4.0), np.array([1.0, 0.0, 2.0, 5.0])
    np.testing.assert_array_equal(np.asarray(run(np.float64(3.0), 0.5, xs, ys)),
                                  3.0 * xs + 0.5 - ys)
    if mesh.devices.size > 1:  # pragma: no cover - one device in this process
        with pytest.raises(ValueError, match="does not divide over"):
            run(np.float64(3.0), 0.5, xs[:3], ys[:3])


def test_split_host_cpu_before_and_after_jax_starts():
    # before JAX starts (a fresh process): the CPU becomes 3 devices, and the mesh spans them
    script = ("import pwapv_jax as pj, jax; n = pj.split_host_cpu(3); "
              "print(n, len(jax.devices()), pj.make_mesh().devices.size)")
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env.pop("XLA_FLAGS", None)
    res = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.split() == ["3", "3", "3"]
    # "auto" leaves a device count given in XLA_FLAGS alone
    script = "import pwapv_jax as pj, jax; print(pj.split_host_cpu(), len(jax.devices()))"
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=3"
    res = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.split() == ["0", "3"]
    # after (this process has run JAX): nothing changes, and that is reported
    assert len(jax.devices()) == 1  # starts JAX here if no earlier test has
    assert pj.split_host_cpu(4) == 0 and len(jax.devices()) == 1
    for bad in (0, -2, 1.5, True, "2"):
        with pytest.raises(ValueError, match="split_host_cpu: expected a positive integer"):
            pj.split_host_cpu(bad)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sweep_on_two_processes(cfg_path, out, *extra):
    """`pwapv sweep` as two processes joined by jax.distributed (one CPU device each)."""
    port = _free_port()
    procs = []
    for i in range(2):
        env = {**os.environ, "JAX_PLATFORMS": "cpu", "PWAPV_COORDINATOR": f"127.0.0.1:{port}",
               "PWAPV_NUM_PROCESSES": "2", "PWAPV_PROCESS_ID": str(i)}
        env.pop("XLA_FLAGS", None)
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "pwapv.cli", "sweep", str(cfg_path), "--controller",
             str(CONTROLLER), "--out", str(out), *extra], cwd=ROOT, env=env,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    results = []
    for p in procs:
        try:
            results.append(p.communicate(timeout=600))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
    for p, (_, err) in zip(procs, results):
        assert p.returncode == 0, err[-3000:]
    return results


def test_two_hosts_over_jax_distributed_equal_one_process(tmp_path):
    """Several hosts, simulated by two local processes: a fresh sweep and a resumed one each
    give the single-process file bit for bit (kinematic level; the provenance attributes
    aside)."""
    cfg_path = tmp_path / "hosts.toml"
    cfg_path.write_text(CONFIG.replace("chunk_size = 7", "chunk_size = 7\ncpu_devices = 1"))
    cfg = pwapv.load_sweep_config(cfg_path)
    art = pwapv.load_artifact(CONTROLLER)
    sha = pwapv.artifact_hash(CONTROLLER)
    pwapv.sweep(cfg, art, sha, tmp_path / "one.nc", progress=False)
    reference = tmp_path / "one.nc"

    results = _sweep_on_two_processes(cfg_path, tmp_path / "two.nc")
    assert "wrote" in results[0][0] and "wrote" not in results[1][0]  # process 0 reports
    assert_same_sweep_file(tmp_path / "two.nc", reference)

    def stop(j):
        if j == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        pwapv.sweep(cfg, art, sha, tmp_path / "part.nc", progress=False, on_chunk=stop)
    _sweep_on_two_processes(cfg_path, tmp_path / "part.nc", "--resume")
    assert_same_sweep_file(tmp_path / "part.nc", reference)
