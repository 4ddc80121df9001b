"""Curvature profiles c(t), their builders, and the reconstruction of paths for plots.

A profile is piecewise linear in time between breakpoints and constant outside them. The
Serret–Frenet frame moves at the constant speed ṡ, so time and arc length are the same
coordinate up to that speed: s = ṡ·t.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from pwapv_contract import InputError, read_file

from ._custom_types import Knots, Scalar, ScalarLike


class ProfileError(InputError):
    """A curvature profile that cannot be read or is not a profile; the message names it."""


# The largest |curvature| a profile may hold [1/m], as the synthesis config's physical range:
# beyond it the path is a typo, and 1e300 would overflow the closed loop's first step.
MAX_CURVATURE = 1e3

def _check_knots(t: Any, c: Any, source: str) -> tuple[np.ndarray, np.ndarray]:
    """Validate concrete knot arrays and return them as float64 numpy arrays."""
    for name, values in (("t", t), ("c", c)):
        # numpy reads True as 1.0 and "2" as 2.0: a profile's knots are numbers, never these
        if getattr(values, "dtype", None) is not None and np.dtype(values.dtype).kind == "b":
            raise ProfileError(f"{source}: 't' and 'c' must be lists of numbers, found "
                               f"booleans in '{name}'")
        for i, x in enumerate(values if isinstance(values, (list, tuple)) else ()):
            if isinstance(x, (bool, np.bool_, str, bytes)) or x is None:
                raise ProfileError(f"{source}: 't' and 'c' must be lists of numbers, found "
                                   f"{x!r} at {name}[{i}]")
    try:
        t = np.asarray(t, dtype=float)
        c = np.asarray(c, dtype=float)
    except (TypeError, ValueError) as err:
        raise ProfileError(f"{source}: 't' and 'c' must be lists of numbers ({err})") from None
    if t.ndim != 1 or c.ndim != 1:
        raise ProfileError(f"{source}: 't' and 'c' must be flat lists, found shapes "
                           f"{t.shape} and {c.shape}")
    if t.shape != c.shape:
        raise ProfileError(f"{source}: 't' and 'c' must have the same length, found "
                           f"{t.size} and {c.size}")
    if t.size < 2:
        raise ProfileError(f"{source}: a profile needs at least 2 points, found {t.size}")
    for name, arr in (("t", t), ("c", c)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise ProfileError(f"{source}: '{name}' must be finite, found {arr[bad[0]]} at "
                               f"index {bad[0]}")
    bad = np.flatnonzero(np.abs(c) > MAX_CURVATURE)
    if bad.size:
        raise ProfileError(f"{source}: 'c' must lie within |c| <= {MAX_CURVATURE:g} 1/m (a "
                           f"turn radius of 1 mm), found {c[bad[0]]:g} at index {bad[0]}")
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        j = int(bad[0])
        raise ProfileError(f"{source}: times must be strictly increasing, found t[{j + 1}] = "
                           f"{t[j + 1]} after t[{j}] = {t[j]}")
    return t, c


class CurvatureProfile(eqx.Module):
    """Path curvature c(t), piecewise linear between knots and constant outside them.

    **Fields:**

    - `t`: (K,) knot times [s], strictly increasing, K ≥ 2.
    - `c`: (K,) curvature at the knots [1/m].

    Built from concrete arrays, the values are checked (finite, increasing times); built
    from traced arrays (inside `jit`/`vmap`), only the shapes are.
    """

    t: Knots
    c: Knots

    def __check_init__(self):
        if jnp.ndim(self.t) != 1 or jnp.shape(self.t) != jnp.shape(self.c):
            raise ProfileError(f"CurvatureProfile: expected 't' and 'c' of the same shape (K,), "
                               f"found {jnp.shape(self.t)} and {jnp.shape(self.c)}")
        if jnp.shape(self.t)[0] < 2:
            raise ProfileError(f"CurvatureProfile: expected at least 2 knots, found "
                               f"{jnp.shape(self.t)[0]}")
        if not isinstance(self.t, jax.core.Tracer) and not isinstance(self.c, jax.core.Tracer):
            _check_knots(self.t, self.c, "CurvatureProfile")

    def _piece(self, t: ScalarLike):
        # The number of knots <= t, minus one: the piece holding t. Counting is elementwise,
        # cheaper under vmap than a binary search for the few knots a profile has.
        return jnp.sum(self.t <= t) - 1

    def __call__(self, t: ScalarLike) -> Scalar:
        """Curvature c(t) [1/m] at time `t` [s]; constant outside the knots."""
        j = jnp.clip(self._piece(t), 0, self.t.shape[0] - 2)
        t0, t1, c0, c1 = self.t[j], self.t[j + 1], self.c[j], self.c[j + 1]
        w = jnp.clip((t - t0) / (t1 - t0), 0.0, 1.0)
        return c0 + w * (c1 - c0)

    def rate(self, t: ScalarLike) -> Scalar:
        """ċ(t) [1/(m·s)], the slope of the piece holding `t`; 0 outside the knots.

        At a knot the slope of the piece starting there is returned (right-continuous).
        """
        j = self._piece(t)
        jc = jnp.clip(j, 0, self.t.shape[0] - 2)
        slope = (self.c[jc + 1] - self.c[jc]) / (self.t[jc + 1] - self.t[jc])
        return jnp.where((j >= 0) & (j < self.t.shape[0] - 1), slope, 0.0)

    def to_dict(self) -> dict[str, list[float]]:
        """The JSON form `{"t": [...], "c": [...]}`."""
        return {"t": np.asarray(self.t).tolist(), "c": np.asarray(self.c).tolist()}


def profile_from_dict(obj: Any, source: str = "profile") -> CurvatureProfile:
    """Build a profile from a parsed JSON object `{"t": [...], "c": [...]}`.

    **Raises:** `ValueError` naming `source` for a missing key, fewer than 2 points,
    non-finite values or times that do not increase.
    """
    if not isinstance(obj, dict):
        raise ProfileError(f"{source}: expected a JSON object {{\"t\": [...], \"c\": [...]}}, "
                           f"found {type(obj).__name__}")
    for key in ("t", "c"):
        if key not in obj:
            raise ProfileError(f"{source}: missing key '{key}' (expected {{\"t\": [...], "
                               f"\"c\": [...]}})")
    t, c = _check_knots(obj["t"], obj["c"], source)
    return CurvatureProfile(jnp.asarray(t), jnp.asarray(c))


def load_profile(path: str | Path) -> CurvatureProfile:
    """Read a curvature profile JSON file `{"t": [...], "c": [...]}` (seconds, 1/m)."""
    path = Path(path)
    obj = read_file(path, "profile", ProfileError)
    return profile_from_dict(obj, source=f"profile '{path}'")


def save_profile(profile: CurvatureProfile, path: str | Path) -> Path:
    """Write a profile as the JSON that `load_profile` and `pwapv simulate --profile` read.

    **Arguments:** `profile`; `path`: the file to write. **Returns:** the path.
    """
    path = Path(path)
    path.write_text(json.dumps(profile.to_dict()))
    return path


def check_limits(profile: CurvatureProfile, c_min: float, c_max: float,
                 rate_max: float, tol: float = 1e-9) -> list[str]:
    """Ways in which a profile leaves the curvature range or rate bound a design assumed.

    **Returns:** a list of human-readable problems (empty when within limits).
    """
    t, c = np.asarray(profile.t), np.asarray(profile.c)
    problems = []
    if c.min() < c_min - tol or c.max() > c_max + tol:
        problems.append(f"curvature spans [{c.min():.4g}, {c.max():.4g}] 1/m, outside the "
                        f"design range [{c_min:.4g}, {c_max:.4g}]")
    rate = np.abs(np.diff(c) / np.diff(t)).max()
    if rate > rate_max * (1 + 1e-9) + tol:
        problems.append(f"|dc/dt| reaches {rate:.4g} 1/(m·s), above the design bound "
                        f"{rate_max:.4g}")
    return problems


def _segment(seg: Any) -> tuple[float, float]:
    """(curvature 1/m, length m) of a segment spec."""
    if isinstance(seg, dict):
        kind = seg.get("kind")
        if kind == "straight":
            return 0.0, float(seg["length"])
        if kind == "arc":
            if "length" in seg:
                return float(seg["curvature"]), float(seg["length"])
            # An arc given by its turning angle [rad]: length = |angle| / |c|.
            cur = float(seg["curvature"])
            return cur, abs(float(seg["angle"])) / abs(cur)
        raise ValueError(f"segment {seg!r}: expected kind 'straight' or 'arc'")
    seg = tuple(seg)
    if seg[0] == "straight" and len(seg) == 2:
        return 0.0, float(seg[1])
    if seg[0] == "arc" and len(seg) == 3:
        return float(seg[1]), float(seg[2])
    raise ValueError(f"segment {seg!r}: expected ('straight', length) or "
                     f"('arc', curvature, length)")


def profile_from_segments(segments: Sequence[Any], speed: float, rate_max: float,
                          ) -> CurvatureProfile:
    """A profile from straight and circular segments driven at constant `speed`.

    Each jump of curvature between segments is replaced by a linear ramp at exactly
    `rate_max`, centred on the nominal junction: the area under c(s), hence the heading
    change of the path, is that of the nominal segments.

    **Arguments:**

    - `segments`: sequence of `("straight", length_m)`, `("arc", curvature_1/m, length_m)`
      or dicts `{"kind": "straight"|"arc", "length": ..., "curvature": ..., "angle": ...}`.
    - `speed`: ṡ [m/s] > 0.
    - `rate_max`: the bound on |ċ| [1/(m·s)] > 0.

    **Raises:** `ValueError` if a segment is too short for the ramps at its ends.
    """
    if speed <= 0 or rate_max <= 0:
        raise ValueError(f"profile_from_segments: expected speed > 0 and rate_max > 0, found "
                         f"{speed} and {rate_max}")
    parts = [_segment(s) for s in segments]
    if not parts:
        raise ValueError("profile_from_segments: expected at least one segment, found none")
    for _, length in parts:
        if not length > 0:
            raise ValueError(f"profile_from_segments: segment lengths must be > 0, found "
                             f"{length}")
    durations = [length / speed for _, length in parts]
    junctions = np.concatenate([[0.0], np.cumsum(durations)])
    half = [abs(parts[j + 1][0] - parts[j][0]) / rate_max / 2 for j in range(len(parts) - 1)]
    ts, cs = [0.0], [parts[0][0]]
    for j in range(len(parts) - 1):
        left = half[j - 1] if j > 0 else 0.0
        if half[j] + left > durations[j] + 1e-12:
            raise ValueError(f"profile_from_segments: segment {j} lasts {durations[j]:.3g} s, "
                             f"shorter than its curvature ramps ({half[j] + left:.3g} s)")
        if half[j] == 0.0:
            continue
        tj = junctions[j + 1]
        for tk, ck in ((tj - half[j], parts[j][0]), (tj + half[j], parts[j + 1][0])):
            if tk > ts[-1] + 1e-12:
                ts.append(tk)
                cs.append(ck)
            else:  # back-to-back ramps: the end of one is the start of the next
                cs[-1] = ck
    if half and half[-1] > durations[-1] + 1e-12:
        raise ValueError(f"profile_from_segments: the last segment lasts {durations[-1]:.3g} s, "
                         f"shorter than its ramp ({half[-1]:.3g} s)")
    if junctions[-1] > ts[-1] + 1e-12:
        ts.append(junctions[-1])
        cs.append(parts[-1][0])
    return profile_from_dict({"t": ts, "c": cs}, source="profile_from_segments")


def random_profile(seed: int, t_final: float, c_min: float, c_max: float, rate_max: float,
                   n_pieces: int = 6, p_straight: float = 0.3) -> CurvatureProfile:
    """A seeded random profile within (c_min, c_max) and |ċ| ≤ rate_max.

    The profile holds `n_pieces` constant-curvature pieces joined by linear ramps; it always
    has `2·n_pieces` knots, so profiles from different seeds stack for `vmap`.

    **Arguments:**

    - `seed`: integer seed (numpy `default_rng`).
    - `t_final`: duration [s] covered by the knots.
    - `c_min`, `c_max`: curvature range [1/m]; `rate_max`: bound on |ċ| [1/(m·s)].
    - `n_pieces`: number of constant pieces (≥ 1); `p_straight`: probability a piece is straight.
    """
    if not c_min < c_max or rate_max <= 0 or t_final <= 0 or n_pieces < 1:
        raise ValueError(f"random_profile: expected c_min < c_max, rate_max > 0, t_final > 0, "
                         f"n_pieces >= 1, found {c_min}, {c_max}, {rate_max}, {t_final}, "
                         f"{n_pieces}")
    rng = np.random.default_rng(seed)
    levels = rng.uniform(c_min, c_max, n_pieces)
    straight = rng.uniform(size=n_pieces) < p_straight
    if c_min <= 0.0 <= c_max:
        levels[straight] = 0.0
    # Every ramp can take at most (c_max − c_min)/rate_max; share the rest at random.
    ramp = (c_max - c_min) / rate_max
    slack = t_final - ramp * n_pieces
    if slack <= 0:
        raise ValueError(f"random_profile: t_final = {t_final} s is too short for {n_pieces} "
                         f"pieces at rate_max = {rate_max}")
    holds = rng.dirichlet(np.ones(n_pieces)) * slack
    ts, cs = [0.0], [levels[0]]
    t = 0.0
    for j in range(n_pieces):
        t += holds[j]
        ts.append(t)
        cs.append(levels[j])
        if j + 1 < n_pieces:
            t += abs(levels[j + 1] - levels[j]) / rate_max
        else:
            t = t_final
        t = max(t, ts[-1] + 1e-6)
        ts.append(t)
        cs.append(levels[j + 1] if j + 1 < n_pieces else levels[j])
    ts, cs = np.asarray(ts[1:]), np.asarray(cs[1:])
    ts[0] = 0.0
    return profile_from_dict({"t": ts, "c": cs}, source="random_profile")


def path_geometry(profile: CurvatureProfile, speed: float, s: np.ndarray,
                  n_grid: int = 20001) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inertial position and heading of the Serret–Frenet frame at arc lengths `s`.

    Integrates dθ_c/ds = c, dX/ds = cos θ_c, dY/ds = sin θ_c from s = 0 (X = Y = θ_c = 0),
    with c(s) = profile(s/speed), on a fine grid (trapezoid rule), then interpolates.

    **Arguments:** `s` (T,) arc lengths [m] (may be negative); `speed` [m/s].

    **Returns:** X (T,), Y (T,) [m] and θ_c (T,) [rad].
    """
    s = np.asarray(s, dtype=float)
    lo, hi = min(0.0, float(s.min())), max(0.0, float(s.max()))
    if hi - lo == 0.0:
        hi = lo + 1e-9
    grid = np.linspace(lo, hi, n_grid)
    tk, ck = np.asarray(profile.t), np.asarray(profile.c)
    c = np.interp(grid / speed, tk, ck)

    def cumulative(f):
        out = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(grid))])
        return out - np.interp(0.0, grid, out)

    theta_c = cumulative(c)
    X, Y = cumulative(np.cos(theta_c)), cumulative(np.sin(theta_c))
    return np.interp(s, grid, X), np.interp(s, grid, Y), np.interp(s, grid, theta_c)


def vehicle_pose(profile: CurvatureProfile, speed: float, s: np.ndarray, theta: np.ndarray,
                 s1: np.ndarray, y1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The robot's inertial X, Y [m] and heading θ_v [rad] from the error states.

    **Arguments:** `s` (T,) arc length of the frame point [m] (ṡ·t for the PWAPV loops);
    `theta`, `s1`, `y1` (T,) the error states.
    """
    Xp, Yp, tc = path_geometry(profile, speed, s)
    X = Xp + np.asarray(s1) * np.cos(tc) - np.asarray(y1) * np.sin(tc)
    Y = Yp + np.asarray(s1) * np.sin(tc) + np.asarray(y1) * np.cos(tc)
    return X, Y, np.asarray(theta) + tc

