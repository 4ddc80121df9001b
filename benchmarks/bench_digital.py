"""What a zero-order hold costs at each level (issue 13): one trajectory of the demo
controller (tests/data/jax_demo_controller.json) at c = 0.5 1/m from [θ, s1, y1] =
[0.3, 0.1, -0.2], 4 s, continuous against held at 20 Hz, side by side.

    python benchmarks/bench_digital.py

Prints the final [θ, s1, y1] of both runs per level (RK4 at dt = 0.01 s; exp-motor at the
actuator level, which integrates the motor pole a held voltage leaves).
"""

import jax


jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import pwapv  # noqa: E402
import pwapv_jax as pj  # noqa: E402
from pwapv_jax._perturb import Perturbation  # noqa: E402


art = pwapv.load_artifact("tests/data/jax_demo_controller.json")
prof = pj.CurvatureProfile(jnp.array([0.0, 10.0]), jnp.array([0.5, 0.5]))
x1_0 = jnp.array([0.3, 0.1, -0.2])
for level in ("kinematic", "dynamic", "actuator"):
    loop = pj.ClosedLoop.from_artifact(art, level, "exact")
    method = "exp-motor" if level == "actuator" else "rk4"
    runs = {name: pj.simulate(lp, prof, x1_0, 4.0, dt_save=0.5, method=method, dt=0.01)
            for name, lp in (("continuous", loop),
                             ("ZOH 20 Hz", loop.perturbed(Perturbation.make(control_rate=20.0))))}
    for name, tr in runs.items():
        x1 = np.asarray(loop.kinematic_state(tr.x[-1]))
        print(f"{level:9s} {name:10s} final [theta, s1, y1] = {np.array2string(x1, precision=4)}")
