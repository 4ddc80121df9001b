"""The independent numpy reference of the closed loops, shared by the tests.

Written from the thesis's equations (2.12), (2.13), (2.16), (5.5), (5.17), (5.20), (5.31)
directly in numpy and integrated by scipy, piece by piece between a profile's knots. It reads
the artifact's fields and nothing else: no `pwapv_jax` (or other package) code, so that a
test comparing the package against it compares two implementations.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp


class NumpyLoop:
    """The kinematic, dynamic and actuator closed loops of the thesis, in plain numpy.

    **Arguments:**

    - `art`: a validated artifact (only `decision`, `regions.edges`, `vehicle`, `motor`,
      `path.speed` and `parameters.alpha` are read).
    - `derivatives`: "thesis" (ṙ_des of (5.20), without the ċ terms) or "exact" (the
      analytic derivative of (5.5) along the loop, ċ terms included).
    - `gain`: the backstepping gains k_v = k_T [1/s]; None for alpha/2.
    - `v_max`: the actuator level's voltage clip [V] (inf: none).

    The law is complex-safe in x1 and c, so that Ṫ_des (actuator level) is the
    complex-step derivative of the torque law along the loop (c̈ = 0).
    """

    def __init__(self, art, derivatives="thesis", gain=None, v_max=np.inf):
        d = art["decision"]
        self.Q0, self.Q1 = np.asarray(d["Q"]["c0"]), np.asarray(d["Q"]["c1"])
        self.Y0, self.Y1 = np.asarray(d["Y"]["c0"]), np.asarray(d["Y"]["c1"])
        self.k0, self.k1 = np.asarray(d["k"]["c0"]), np.asarray(d["k"]["c1"])
        self.edges = np.asarray(art["regions"]["edges"])
        v, mo = art["vehicle"], art["motor"]
        self.M, self.I, self.ch, self.rw = (v["mass"], v["inertia"], v["half_track"],
                                            v["wheel_radius"])
        self.Kb, self.Km, self.Ra, self.La = mo["K_b"], mo["K_m"], mo["R_a"], mo["L_a"]
        self.speed = art["path"]["speed"]
        self.kv = art["parameters"]["alpha"] / 2 if gain is None else gain
        self.derivatives = derivatives
        self.v_max = v_max

    def law(self, x1, c):
        """(5.5) at x1 = [θ, s1, y1]: the wrapped state, K_i(c), r_des, ∂r_des/∂c, Q(c)⁻¹."""
        th = x1[0]
        w = th - 2 * np.pi * np.round(np.real(th) / (2 * np.pi))
        if np.real(w) <= -np.pi + 1e-12:  # θ = -π belongs to the last slab, as θ = π
            w = w + 2 * np.pi
        i = int(np.sum(self.edges[1:-1] < np.real(w)))
        xw = np.array([w, x1[1], x1[2]])
        Qi = np.linalg.inv(self.Q0 + c * self.Q1)
        Y = self.Y0[i] + c * self.Y1[i]
        K = (Y @ Qi)[0]
        dK = (self.Y1[i] @ Qi - Y @ Qi @ self.Q1 @ Qi)[0]
        return xw, K, K @ xw + self.k0[i][0] + c * self.k1[i][0], dK @ xw + self.k1[i][0], Qi

    def kin(self, x1, u, r, c):
        """(2.12): ẋ1 at forward speed u and turn rate r."""
        th, s1, y1 = x1
        sd = self.speed
        return np.array([r - c * sd, u * np.cos(th) + c * sd * y1 - sd,
                         u * np.sin(th) - c * sd * s1])

    def torques(self, x2, c, cdot):
        """T_des (5.17) at x2 = [u, r, θ, s1, y1], and r_des."""
        u, r, x1 = x2[0], x2[1], x2[2:]
        xw, K, rd, drd_dc, P = self.law(x1, c)
        rd_dot = K @ self.kin(x1, u, r, c)
        if self.derivatives == "exact":
            rd_dot = rd_dot + drd_dc * cdot
        grad = 2 * P @ xw
        au = -self.kv * (u - self.speed) - grad[1] * np.cos(x1[0]) - grad[2] * np.sin(x1[0])
        ar = rd_dot - self.kv * (r - rd) - grad[0]
        common, diff = self.M * self.rw / 2 * au, self.I * self.rw / (2 * self.ch) * ar
        return np.array([common + diff, common - diff]), rd

    def body(self, T, x2, c):
        """(2.13) with (2.12): ẋ2 = [u̇, ṙ, ẋ1] under the wheel torques T = [T_R, T_L]."""
        return np.concatenate([[(T[0] + T[1]) / (self.M * self.rw),
                                self.ch * (T[0] - T[1]) / (self.I * self.rw)],
                               self.kin(x2[2:], x2[0], x2[1], c)])

    def voltages(self, x, c, cdot):
        """The commanded voltages (5.31) at x = [T_R, T_L, u, r, θ, s1, y1], the wheel speeds
        φ and ẋ2."""
        T, x2 = x[:2], x[2:]
        u, r = x2[0], x2[1]
        x2dot = self.body(T, x2, c)
        h = 1e-30
        Td, rd = self.torques(x2, c, cdot)
        Td_dot = np.imag(self.torques(x2 + 1j * h * x2dot, c + 1j * h * cdot, cdot)[0]) / h
        a = (u - self.speed) / (self.M * self.rw)
        b = (r - rd) * self.ch / (self.I * self.rw)
        Tdot_cmd = Td_dot - self.kv * (T - Td) - np.array([a + b, a - b])
        phi = np.array([u + self.ch * r, u - self.ch * r]) / self.rw
        return self.La / self.Km * Tdot_cmd + self.Kb * phi + self.Ra * T / self.Km, phi, x2dot

    def rhs(self, level, t, x, prof_t, prof_c):
        """The closed loop's ẋ at `level` ("kinematic", "dynamic", "actuator") at time t
        [s] on the piecewise-linear curvature profile (prof_t, prof_c)."""
        c = np.interp(t, prof_t, prof_c)
        j = np.searchsorted(prof_t, t, side="right") - 1
        slopes = np.diff(prof_c) / np.diff(prof_t)
        cdot = slopes[j] if 0 <= j < slopes.size else 0.0
        if level == "kinematic":
            return self.kin(x, self.speed, self.law(x, c)[2], c)
        if level == "dynamic":
            return self.body(self.torques(x, c, cdot)[0], x, c)
        V, phi, x2dot = self.voltages(x, c, cdot)
        V = np.clip(V, -self.v_max, self.v_max)
        Tdot = self.Km / self.La * (V - self.Ra * x[:2] / self.Km - self.Kb * phi)
        return np.concatenate([Tdot, x2dot])

    def solve(self, level, x0, prof_t, prof_c, ts, *, method="DOP853", rtol=1e-11,
              atol=1e-13):
        """The states at the times `ts`, by scipy's `method`, one smooth piece of c(t) at a
        time (time is clamped inside [a, b) so that ċ is the slope of this piece even at
        its right end)."""
        inner = prof_t[(prof_t > ts[0]) & (prof_t < ts[-1])]
        bounds = np.concatenate([[ts[0]], inner, [ts[-1]]])
        out, x = [], np.asarray(x0, float)
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            def f(t, y, a=a, b=b):
                return self.rhs(level, min(max(t, a), np.nextafter(b, a)), y, prof_t, prof_c)

            sol = solve_ivp(f, (a, b), x, method=method, rtol=rtol, atol=atol,
                            dense_output=True)
            assert sol.success, sol.message
            last = b == bounds[-1]
            out.append(sol.sol(ts[(ts >= a) & ((ts < b) | last)]).T)
            x = sol.y[:, -1]
        return np.concatenate(out)


def solve_held(plant, law, x0, t_final, *, noise=None, noise_period=np.inf,
               control_period=None, method="DOP853", rtol=1e-11, atol=1e-13):
    """A sampled loop integrated by scipy's DOP853 interval by interval (issue 13).

    **Arguments:** `plant(t, x, command)`: the robot's ẋ under a command; `law(x_meas, t)`:
    the command from a measured state; `noise(k)`: the noise of hold interval k (in the state
    layout; None: none), held on [k·noise_period, (k + 1)·noise_period); `control_period`:
    the law is evaluated at multiples of it (from the measured state then) and held until the
    next (None: it is evaluated continuously at the measured state). The intervals are cut
    at every multiple of either period, so that each piece has a smooth right-hand side.

    **Returns:** (the state at `t_final`, the largest |x| per state at the pieces' ends).
    """
    cuts = [0.0, t_final]
    for T in (noise_period, control_period):
        if T is not None and np.isfinite(T):
            cuts += list(np.arange(1, int(round(t_final / T))) * T)
    cuts = np.unique(np.round(cuts, 12))
    x = np.asarray(x0, float)
    held, scale = None, np.abs(x)
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        n = np.zeros_like(x) if noise is None else noise(int(np.floor(a / noise_period + 1e-9)))
        if control_period is not None:
            k = a / control_period
            if abs(k - round(k)) < 1e-9:
                held = law(x + n, a)
            f = lambda t, y, h=held: plant(t, y, h)  # noqa: E731
        else:
            f = lambda t, y, n=n: plant(t, y, law(y + n, t))  # noqa: E731
        sol = solve_ivp(f, (a, b), x, method=method, rtol=rtol, atol=atol)
        assert sol.success, sol.message
        x = sol.y[:, -1]
        scale = np.maximum(scale, np.abs(x))
    return x, scale
