"""pwapv-jax, the JAX side: PWAPV steering, backstepping to torques and voltages, paths,
integrators, the Soeanto baseline and the `pwapv simulate` command.

JAX should run in float64 (`jax.config.update("jax_enable_x64", True)`), as the reference
integrator is meant to; `pwapv simulate` and `pwapv reproduce` switch it on themselves.
"""

from ._baseline import SoeantoLoop as SoeantoLoop
from ._closed_loop import ClosedLoop as ClosedLoop, DERIVATIVES as DERIVATIVES, LEVELS as LEVELS
from ._controller import PWAPVController as PWAPVController, wrap_angle as wrap_angle
from ._demo import demo_artifact as demo_artifact
from ._integrate import (
    simulate as simulate,
    solve_reference as solve_reference,
    solve_rk4 as solve_rk4,
    Trajectory as Trajectory,
)
from ._model import (
    body_accelerations as body_accelerations,
    kinematics as kinematics,
    motor_torque_rates as motor_torque_rates,
    Plant as Plant,
    torques_for as torques_for,
    voltage_for as voltage_for,
    wheel_rates as wheel_rates,
)
from ._paths import (
    check_limits as check_limits,
    CurvatureProfile as CurvatureProfile,
    load_profile as load_profile,
    path_geometry as path_geometry,
    profile_from_dict as profile_from_dict,
    profile_from_segments as profile_from_segments,
    random_profile as random_profile,
    save_profile as save_profile,
    vehicle_pose as vehicle_pose,
)
from ._scenario import (
    thesis_profile as thesis_profile,
    THESIS_T_FINAL as THESIS_T_FINAL,
    THESIS_X0S as THESIS_X0S,
)
