"""The application layer of pwapv-jax: the `pwapv` command line and the jobs that use both
halves (`pwapv reproduce`, `pwapv tune`).

It sits on top: it imports `synthesis`, `pwapv_jax` and the contract `pwapv_contract`, and
nothing imports it. The artifact's functions are re-exported here for convenience; they are
defined once, in `pwapv_contract`.
"""

from pwapv_contract import (
    Artifact as Artifact,
    artifact_hash as artifact_hash,
    ArtifactError as ArtifactError,
    dumps_artifact as dumps_artifact,
    FORMAT as FORMAT,
    load_artifact as load_artifact,
    save_artifact as save_artifact,
    validate_artifact as validate_artifact,
)
from pwapv_contract._version import __version__ as __version__

from ._cache import (
    disable_compilation_cache as disable_compilation_cache,
    enable_compilation_cache as enable_compilation_cache,
)
from ._startup import enable_x64 as enable_x64
