"""Solving a cvxpy problem with Clarabel, falling back to SCS, and recording what happened."""

from __future__ import annotations

import dataclasses
import time
import warnings

import cvxpy as cp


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
