"""Time to the first result and the compiled run of one `evaluate` call, exp-motor.

    python benchmarks/bench_first_result.py

`evaluate` of 32 pairs over 40 s, exp-motor at dt 0.01 s, actuator level, thesis derivatives,
the demo controller of tests/data, for the nominal motor and for R_a +10 % (a pole active):
the first call (trace and compile) and then two compiled runs, with the load average. To
compare two versions, run it in fresh processes one after the other, each with the version's
source tree first on the path (`PYTHONPATH=/path/to/tree python benchmarks/...`).
"""

import os
import time

import jax
import numpy as np


jax.config.update("jax_enable_x64", True)

import pwapv  # noqa: E402
import pwapv_jax as pj  # noqa: E402


CONTROLLER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "data",
                          "jax_demo_controller.json")


def main() -> None:
    art = pwapv.load_artifact(CONTROLLER)
    ctl, plant = pj.PWAPVController.from_artifact(art), pj.Plant.from_artifact(art)
    settings = pj.EvalSettings.make(40.0, 0.01, 0.5, window=5.0, method="exp-motor")
    batch = pj.stack_profiles([pj.random_profile(0, 60.0, -1.0, 1.0, 2.0, n_pieces=3)])
    rng = np.random.default_rng(0)
    x0s = rng.uniform(-1, 1, (32, 3)) * np.array([2.5, 1.0, 1.0])
    pidx = np.zeros(32, int)
    print(f"pwapv_jax from {pj.__file__}; load average before: {os.getloadavg()}")
    for name, mismatch in (("nominal motor", None), ("R_a +10 %", {"R_a": 0.1})):
        loop = pj.ClosedLoop.build(ctl, plant, "actuator", derivatives="thesis", k_vel=1.0,
                                   k_torque=1.0)
        if mismatch:
            loop = loop.perturbed(pj.Perturbation.make(**mismatch))
        times = []
        for _ in range(3):
            start = time.perf_counter()
            pj.evaluate(loop, batch, x0s, pidx, settings, chunk_size=32)
            times.append(time.perf_counter() - start)
        print(f"{name}: first {times[0]:.1f} s, runs {times[1]:.2f} s, {times[2]:.2f} s, "
              f"load {os.getloadavg()[0]:.2f}", flush=True)


if __name__ == "__main__":
    main()
