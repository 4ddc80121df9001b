"""pwapv-jax, the JAX side: PWAPV steering, backstepping to torques and voltages, paths,
integrators, the Soeanto baseline, batched evaluation (region of convergence, sampled
Lyapunov check, a sweep's problem and its chunks, sharding) and gradient refinement of the
gains. The sweep's config, results file and resume are the application's (`pwapv.sweep`).

Importing the package loads JAX and equinox (every module needs them) but not diffrax (the
reference integrator imports it on first use) nor optax (`refine_gains` and `surrogate` are
loaded on first access, through the module `__getattr__` below); the plots' matplotlib is
imported inside the functions that use it.

JAX should run in float64 (`jax.config.update("jax_enable_x64", True)`), as the reference
integrator is meant to; the `pwapv` command switches it on at start-up, the library never
does, and `evaluate(dtype="float64")` raises while it is off.
"""

from ._baseline import SoeantoLoop as SoeantoLoop
from ._closed_loop import ClosedLoop as ClosedLoop, DERIVATIVES as DERIVATIVES, LEVELS as LEVELS
from ._controller import PWAPVController as PWAPVController, wrap_angle as wrap_angle
from ._demo import demo_artifact as demo_artifact
from ._evaluate import (
    DTYPES as DTYPES,
    EvalSettings as EvalSettings,
    evaluate as evaluate,
    METRICS as METRICS,
    Metrics as Metrics,
    ProfileBatch as ProfileBatch,
    stack_profiles as stack_profiles,
    trajectory_metrics as trajectory_metrics,
    validate_dtype as validate_dtype,
)
from ._integrate import (
    EXPLICIT_METHODS as EXPLICIT_METHODS,
    real_stability as real_stability,
    simulate as simulate,
    solve_reference as solve_reference,
    solve_rk4 as solve_rk4,
    Trajectory as Trajectory,
)
from ._lyapunov import (
    check_artifact as check_artifact,
    lyapunov_rate as lyapunov_rate,
    LyapunovReport as LyapunovReport,
    sampled_check as sampled_check,
)
from ._metrics import (
    gain_usability as gain_usability,
    HEADINGS as HEADINGS,
    INCLUDE_S1 as INCLUDE_S1,
    peaks as peaks,
    SETTLE_POS as SETTLE_POS,
    SETTLE_THETA as SETTLE_THETA,
    SETTLE_WINDOW as SETTLE_WINDOW,
    settling_time as settling_time,
)
from ._model import (
    body_accelerations as body_accelerations,
    current_loop_gains as current_loop_gains,
    current_loop_voltages as current_loop_voltages,
    DEFAULT_CURRENT_BANDWIDTH as DEFAULT_CURRENT_BANDWIDTH,
    kinematics as kinematics,
    MOTOR_LAWS as MOTOR_LAWS,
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
from ._perturb import (
    draw_perturbations as draw_perturbations,
    Perturbation as Perturbation,
)
from ._roc import (
    eval_set as eval_set,
    EvalPairs as EvalPairs,
    fraction_interval as fraction_interval,
    FractionInterval as FractionInterval,
    ic_grid as ic_grid,
    ic_sobol as ic_sobol,
    plot_maps as plot_maps,
    PROFILE_SEED_STRIDE as PROFILE_SEED_STRIDE,
    random_profiles as random_profiles,
    report_section as report_section,
    summary as summary,
)
from ._scenario import (
    thesis_profile as thesis_profile,
    THESIS_T_FINAL as THESIS_T_FINAL,
    THESIS_X0S as THESIS_X0S,
)
from ._sharding import (
    initialize_distributed as initialize_distributed,
    make_mesh as make_mesh,
    split_host_cpu as split_host_cpu,
)
from ._sweep import (
    build_problem as build_problem,
    evaluate_chunks as evaluate_chunks,
    SweepInputError as SweepInputError,
)
from ._target import Target as Target, TARGET_MODES as TARGET_MODES


# Names whose modules pull in a heavy optional library, loaded on first access (PEP 562).
_LAZY = {"refine_gains": "._refine", "surrogate": "._refine"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
