"""Solving a cvxpy problem with Clarabel, falling back to SCS, and recording what happened."""

from __future__ import annotations

import dataclasses
import time
import warnings

import cvxpy as cp
import numpy as np


@dataclasses.dataclass
class SolveRecord:
    """What a solve did: the solver that produced the answer, its status, iterations, time.

    `attempts` lists every solver tried as (solver, status or error message).
    """

    solver: str
    status: str
    iterations: int | None
    solve_time_s: float
    attempts: list[tuple[str, str]]

    @property
    def ok(self) -> bool:
        return self.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)

    def to_dict(self) -> dict:
        return {
            "solver": self.solver,
            "status": self.status,
            "iterations": self.iterations,
            "solve_time_s": self.solve_time_s,
            "attempts": [list(a) for a in self.attempts],
        }


@dataclasses.dataclass
class GainSolution:
    """What every synthesis solves for: the affine decision values and the outcome.

    Affine quantities are (value at rho = 0, d/drho): `Q0`, `Q1` (n, n); `Y0`, `Y1`
    (M, m, n); `k0`, `k1` (M, m). `margin`: the solver's t (LMIs <= t I); `record`: the
    solve. `LMISolution` (problem 5.1) and `VTSolution` (the virtual target) add their own.
    """

    Q0: np.ndarray
    Q1: np.ndarray
    Y0: np.ndarray
    Y1: np.ndarray
    k0: np.ndarray
    k1: np.ndarray
    margin: float
    record: SolveRecord

    def decision(self) -> dict:
        """The artifact's `decision` values Q, Y, k ({"c0", "c1"} each)."""
        return {"Q": {"c0": self.Q0, "c1": self.Q1}, "Y": {"c0": self.Y0, "c1": self.Y1},
                "k": {"c0": self.k0, "c1": self.k1}}


_OPTIONS = {
    "CLARABEL": {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9, "max_iter": 300},
    "SCS": {"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iters": 50000},
}


def solve(prob: cp.Problem, first: str = "CLARABEL", fallback: bool = True) -> SolveRecord:
    """Solve `prob` with `first`, then with the other of Clarabel and SCS if that fails.

    A `cvxpy.SolverError` (Clarabel raises one for many infeasible LMIs, see findings item 8)
    and a non-optimal status are both recorded and lead to the next solver; nothing is raised.
    `fallback = False` tries `first` only (SCS can take minutes on large LMI problems).
    """
    order = [first] + ([s for s in ("CLARABEL", "SCS") if s != first] if fallback else [])
    attempts: list[tuple[str, str]] = []
    record = None
    for name in order:
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                # "Solution may be inaccurate" is recorded as the status optimal_inaccurate.
                warnings.simplefilter("ignore", UserWarning)
                prob.solve(solver=name, **_OPTIONS[name])
            status = str(prob.status)
        except (cp.SolverError, ArithmeticError, ValueError) as err:
            status = f"solver_error: {type(err).__name__}: {err}".strip()
        elapsed = time.perf_counter() - t0
        stats = prob.solver_stats if prob.status is not None else None
        iters = getattr(stats, "num_iters", None) if stats is not None else None
        attempts.append((name, status))
        record = SolveRecord(name, status, iters, elapsed, attempts)
        if record.ok:
            return record
    assert record is not None
    return record
