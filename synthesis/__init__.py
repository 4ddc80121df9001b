"""Offline synthesis (cvxpy + Clarabel): PWA fit, uncertainty bounds, PWAPV LMIs, re-check.

This half never imports JAX. Its output is the `pwapv-controller/2` artifact
(`docs/artifact.md`).
"""

from ._approximation import (
    build_pwa_model as build_pwa_model,
    fit_pwa as fit_pwa,
    PWAModel as PWAModel,
    sample_thetas as sample_thetas,
    slab_ellipsoids as slab_ellipsoids,
)
from ._bounds import (
    Bounds as Bounds,
    build_bounds as build_bounds,
    containment_check as containment_check,
    containment_gauge as containment_gauge,
    solve_bounds as solve_bounds,
)
from ._certificate import (
    controllability_rank as controllability_rank,
    dense_grid as dense_grid,
    lmi_lhs as lmi_lhs,
    recheck as recheck,
    vt_lmi_lhs as vt_lmi_lhs,
    vt_lyapunov_samples as vt_lyapunov_samples,
    vt_recheck as vt_recheck,
)
from ._config import (
    check_size as check_size,
    Config as Config,
    config_from_dict as config_from_dict,
    CONFIG_SCHEMA as CONFIG_SCHEMA,
    ConfigError as ConfigError,
    DESIGN_RANGES as DESIGN_RANGES,
    design_rule as design_rule,
    FORMULATIONS as FORMULATIONS,
    load_config as load_config,
    memory_estimate as memory_estimate,
    PHYSICAL_RANGES as PHYSICAL_RANGES,
    preset as preset,
    PRESETS as PRESETS,
    RECOMMENDED as RECOMMENDED,
    recommended as recommended,
    RECOMMENDED_LMI as RECOMMENDED_LMI,
    TARGET_MODES as TARGET_MODES,
    THESIS_VT as THESIS_VT,
    THESIS_VT_INTEGRAL as THESIS_VT_INTEGRAL,
)
from ._lmi import (
    coefficients as coefficients,
    LMIProblem as LMIProblem,
    LMISolution as LMISolution,
    synthesis_grid as synthesis_grid,
)
from ._synthesize import (
    synthesize as synthesize,
    Synthesizer as Synthesizer,
    vt_keys as vt_keys,
    VT_TUNABLE as VT_TUNABLE,
)
from ._vt import slab_bounds as slab_bounds, speed_range as speed_range, VTProblem as VTProblem
