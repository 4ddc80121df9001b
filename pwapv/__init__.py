"""The application layer of pwapv-jax: the `pwapv` command line and the jobs that use both
halves (`pwapv reproduce`, `pwapv tune`, `pwapv sweep`, `pwapv compare`).

It sits on top: it imports `synthesis`, `pwapv_jax` and the contract `pwapv_contract`, and
nothing imports it. The artifact's functions are re-exported here for convenience; they are
defined once, in `pwapv_contract`.

The sweep's names (`sweep`, `open_sweep`, `load_sweep_config`, `SweepConfig`, ...) load JAX,
so they are loaded on first access (the module `__getattr__` below): `import pwapv` and
`pwapv --help` stay light.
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
from ._compare import (
    compare_sweeps as compare_sweeps,
    CompareInputError as CompareInputError,
)
from ._startup import enable_x64 as enable_x64


# Names whose modules load JAX, loaded on first access (PEP 562).
_LAZY = {"load_sweep_config": "._sweep_config", "SweepConfig": "._sweep_config",
         "sweep_definition_text": "._sweep_config", "SweepInputError": "._sweep_config",
         "open_sweep": "._sweep_file", "sweep": "._sweep_run"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
