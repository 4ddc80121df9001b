"""Shared boundary of pwapv-jax: the `pwapv-controller/1` artifact and the `pwapv` command line.

Nothing here imports cvxpy or JAX; each half imports this package, never the other half.
"""

from ._artifact import (
    artifact_hash as artifact_hash,
    ArtifactError as ArtifactError,
    dumps_artifact as dumps_artifact,
    FORMAT as FORMAT,
    load_artifact as load_artifact,
    save_artifact as save_artifact,
    validate_artifact as validate_artifact,
)


__version__ = "0.1.0"
