"""Problem 5.1 and the numpy re-check of its certificate."""

import copy

import numpy as np
import pytest

import pwapv
import synthesis


FORMULATIONS = ["thesis", "two-sided", "robust"]


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_recheck_equals_cvxpy_constraint_values(synthesized, formulation):
    art, s = synthesized(formulation)
    assert art["certificate"]["solved"]
    vertices = s.problem.vertices
    for i, k, v, expr in s.problem.lmis:
        rho = s.grid[k]
        ours = synthesis.lmi_lhs(art, i, rho, vertices[v])
        np.testing.assert_allclose(ours, expr.value, rtol=1e-7, atol=1e-9 * max(
            1.0, np.abs(expr.value).max()))


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_recheck_margin_matches_solver_t(synthesized, formulation):
    art, _ = synthesized(formulation)
    c = art["certificate"]
    assert abs(c["margin_grid"] - c["solver_margin"]) <= 1e-6 * max(1.0, abs(c["solver_margin"]))
    assert len(c["dense_grid"]) >= 10 * (len(art["rho"]["grid"]) - 1)
    assert 0.0 in c["dense_grid"]
    assert np.asarray(c["max_eig_dense"]).shape == (art["M"], len(c["dense_grid"]))


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_thesis_data_is_not_certified_and_says_why(synthesized, formulation):
    # Findings items 2-3: s1 is uncontrollable at c = 0, so no alpha > 0 certificate holds.
    art, _ = synthesized(formulation)
    c = art["certificate"]
    assert c["certified"] is False
    assert c["strictly_feasible_claimed"] is False
    assert c["margin"] > 0
    assert 0.0 in c["uncontrollable_rho_dense"]
    dense = np.asarray(c["dense_grid"])
    ranks = np.asarray(c["controllability_rank_dense"])
    assert np.all(ranks[:, dense == 0.0] == 2)
    assert np.all(ranks[:, np.abs(dense) > 0.01] == 3)


def test_robust_is_well_conditioned_with_moderate_gains(synthesized):
    art, _ = synthesized("robust")
    c = art["certificate"]
    assert c["cond_Q"] <= art["parameters"]["cond_max"] * (1 + 1e-6)
    assert c["max_abs_K"] <= art["parameters"]["gain_max"] * (1 + 1e-6)
    thesis, _ = synthesized("thesis")
    assert thesis["certificate"]["max_abs_K"] > 1e3  # findings item 6


def test_thesis_rate_bound_is_one_sided(synthesized):
    art, _ = synthesized("thesis")
    assert "two_sided_worst_eig_dense" in art["certificate"]
    assert art["certificate"]["checks"]["dQ_drho_le_lambda_max"]["ok"]


@pytest.mark.parametrize("formulation", ["thesis", "robust"])
def test_dpp_resolve_equals_fresh_build(synthesized, formulation):
    _, s = synthesized(formulation)
    assert s.problem.problem.is_dpp()
    alpha, mu = 0.02, np.full(5, -2.0 if formulation == "robust" else -50.0)
    again = s.run(alpha=alpha, mu=mu)
    cfg = s.cfg.replace(alpha=alpha, mu=list(mu))
    fresh = synthesis.synthesize(cfg)
    assert again["parameters"]["alpha"] == 0.02
    np.testing.assert_allclose(again["certificate"]["solver_margin"],
                               fresh["certificate"]["solver_margin"], rtol=1e-5, atol=1e-8)


def test_infeasible_configuration_ends_in_clear_status():
    # |k_i*(c)| = u |c| = 0.1 at c = +-1 cannot be below k_lim = 0.05: the equilibrium
    # equality and (4.17) conflict, so even the margin problem is infeasible.
    cfg = synthesis.preset("thesis").replace(k_lim=0.05)
    art = synthesis.synthesize(cfg)
    c = art["certificate"]
    assert c["solved"] is False and c["certified"] is False
    assert "infeasible" in c["status"] or "solver_error" in c["status"]
    assert [a[0] for a in c["attempts"]] == ["CLARABEL", "SCS"]
    pwapv.validate_artifact(art)  # the failure is still a valid, recorded outcome


def _easy_artifact(synthesized):
    """A hand-made strongly stable system on which the thesis LMIs hold with margin."""
    art, _ = synthesized("thesis")
    art = copy.deepcopy(art)
    M, n = art["M"], art["n"]
    art["system"]["A"]["c0"] = np.broadcast_to(-np.eye(n), (M, n, n)).copy()
    art["system"]["A"]["c1"] = np.zeros((M, n, n))
    art["system"]["a"]["c0"] = np.zeros((M, n))
    art["system"]["a"]["c1"] = np.zeros((M, n))
    art["uncertainty"]["W_A"] = np.zeros((M, n, n))
    art["uncertainty"]["W_a"] = np.zeros((M, n, n))
    art["uncertainty"]["containment"] = {"contained": [True] * M, "worst_gauge": [0.0] * M}
    art["decision"]["Q"] = {"c0": np.eye(n), "c1": np.zeros((n, n))}
    # The thesis's mu k_lim^2 {1 + l^2 (1 - l^2)^-1} B B^T term is +12.5 B B^T off the
    # central region, so the theta gain must be large enough to beat it.
    Y = np.zeros((M, 1, n))
    Y[:, 0, 0] = -10.0
    art["decision"]["Y"] = {"c0": Y, "c1": np.zeros((M, 1, n))}
    art["decision"]["k"] = {"c0": np.zeros((M, 1)), "c1": np.zeros((M, 1))}
    return art


def test_certified_only_when_every_check_passes(synthesized):
    art = _easy_artifact(synthesized)
    # The LMI formulas themselves hold with margin on the hand-made system ...
    grid = np.asarray(art["rho"]["grid"], dtype=float)
    assert synthesis._certificate._worst_eigs(art, grid).max() < 0
    # ... but the re-check does not take a system or a containment flag from the artifact
    # (issue 12): it re-derives both from the path, the partition and the approximation, so
    # the hand-made file is not certified, and says which stored fields do not hold.
    c = synthesis.recheck(art, sample_points=2000)
    assert not c["certified"]
    failed = {k for k, v in c["checks"].items() if not v["ok"]}
    assert {"system_rederived", "bounds_contained_dense"} <= failed
    assert {"system.A.c0", "system.a.c1"} <= set(c["checks"]["system_rederived"]["value"])
    # The same gains with a Q that is not positive definite at rho = 1 are not certified.
    bad = copy.deepcopy(art)
    bad["decision"]["Q"]["c1"] = -1.5 * np.eye(3)
    assert not synthesis.recheck(bad, sample_points=2000)["certified"]


def test_printed_problem_margin_is_the_schur_constant():
    # Findings item 2: with the printed table and bounds, the best largest eigenvalue is
    # rho_bar lambda_max + 1/eps_1: the constant blocks of (5.9) make it infeasible.
    cfg = synthesis.preset("thesis").replace(method="thesis-table")
    art = synthesis.synthesize(cfg)
    c = art["certificate"]
    expected = cfg.path.curvature_rate_max * cfg.lmi.lambda_max + 1.0 / cfg.lmi.eps[0]
    assert c["solved"] and not c["certified"]
    np.testing.assert_allclose(c["margin"], expected, rtol=1e-3)
    assert c["cond_Q"] > 1e6  # findings item 6: near-singular Q, huge gains
