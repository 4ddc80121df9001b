"""The contract layer of pwapv-jax: what both halves agree on, and nothing else.

The `pwapv-controller/2` artifact (the frozen, validated `Artifact`; format 1 still loads;
reading, writing, validation, hashing), reading the project's input files, the one way to
declare and check a config file (`Schema`), and the thesis's numbers. It imports numpy and
the standard library only: never cvxpy, never JAX, and never `synthesis`, `pwapv_jax` or
`pwapv` (the layers above it; `tests/test_layers.py` checks this).
"""

from . import thesis as thesis
from ._artifact import (
    Affine as Affine,
    Artifact as Artifact,
    artifact_hash as artifact_hash,
    ArtifactError as ArtifactError,
    check_controller as check_controller,
    content_digest as content_digest,
    Decision as Decision,
    dumps_artifact as dumps_artifact,
    FORMAT as FORMAT,
    FORMATS_READ as FORMATS_READ,
    integrity_status as integrity_status,
    load_artifact as load_artifact,
    Motor as Motor,
    PathSpec as PathSpec,
    save_artifact as save_artifact,
    STATE_NAMES as STATE_NAMES,
    TARGET_MODES as TARGET_MODES,
    validate_artifact as validate_artifact,
    Vehicle as Vehicle,
)
from ._checks import (
    DERIVATIVES as DERIVATIVES,
    divides as divides,
    LEVELS as LEVELS,
    RK4_REAL_STABILITY as RK4_REAL_STABILITY,
    save_every as save_every,
)
from ._errors import InputError as InputError
from ._frozen import FrozenDict as FrozenDict, FrozenList as FrozenList
from ._io import read_config as read_config, read_file as read_file
from ._limits import (
    check_memory as check_memory,
    check_steps as check_steps,
    DEFAULT_MAX_MEMORY_GB as DEFAULT_MAX_MEMORY_GB,
    DEFAULT_MAX_STEPS as DEFAULT_MAX_STEPS,
    IC_AXES as IC_AXES,
    limit_value as limit_value,
    state_bound as state_bound,
    state_bound_text as state_bound_text,
    STATE_UNITS as STATE_UNITS,
)
from ._schema import (
    above as above,
    ABSENT as ABSENT,
    at_least as at_least,
    at_most as at_most,
    between as between,
    ConfigInputError as ConfigInputError,
    declare as declare,
    FINITE as FINITE,
    finite_number as finite_number,
    interval_text as interval_text,
    Key as Key,
    one_of as one_of,
    REQUIRED as REQUIRED,
    Rule as Rule,
    Schema as Schema,
    SEED as SEED,
    SEED_MAX as SEED_MAX,
    with_defaults as with_defaults,
    within as within,
)
from ._version import __version__ as __version__
