"""Shape aliases used across `pwapv_jax` (jaxtyping), kept in one place.

Dimension names: `n` kinematic states (3: θ, s1, y1), `m` kinematic inputs (1: r), `M`
regions, `N` state size of the simulated level (3, 5 or 7), `p` inputs of the level (1 or 2),
`K` profile knots, `T` saved time points, `G` grid points.
"""

from jaxtyping import Array, ArrayLike, Bool, Float, Int


Scalar = Float[Array, ""]
ScalarLike = float | Float[ArrayLike, ""]
Pair = Float[Array, "2"]
KinState = Float[Array, " n"]
KinInput = Float[Array, " m"]
Matrix = Float[Array, "n n"]
Gain = Float[Array, "m n"]
RegionMatrices = Float[Array, "M m n"]
RegionVectors = Float[Array, "M m"]
Edges = Float[Array, " M1"]
Grid = Float[Array, " G"]
State = Float[Array, " N"]
Input = Float[Array, " p"]
Knots = Float[Array, " K"]
Times = Float[Array, " T"]
StatePath = Float[Array, "T N"]
InputPath = Float[Array, "T p"]
RegionIndex = Int[Array, ""]
RegionPath = Int[Array, " T"]
Flag = Bool[Array, ""]
FlagPath = Bool[Array, " T"]

__all__ = [
    "Scalar", "ScalarLike", "Pair", "KinState", "KinInput", "Matrix", "Gain",
    "RegionMatrices", "RegionVectors", "Edges", "Grid", "State", "Input", "Knots", "Times",
    "StatePath", "InputPath", "RegionIndex", "RegionPath", "Flag", "FlagPath",
]
