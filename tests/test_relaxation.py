"""The node relaxation is a valid lower bound, whatever ProxSuite's accuracy."""

from __future__ import annotations

import numpy as np
import pytest

from coalition_fleet.allocation.relaxation import HullRelaxation
from coalition_fleet.paper.instances import numerical_design


def _scaled(seed: int):
    inst = numerical_design(np.random.default_rng(seed), 1)[0]
    sigma = max(inst.Q.max(), max(y.max() for y in inst.Y))
    return inst.Q / sigma, inst.N, [y / sigma for y in inst.Y]


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("strict", [False, True], ids=["relaxed", "strict"])
def test_loose_solves_still_bound_the_tight_optimum(seed, strict):
    Q, N, Y = _scaled(seed)
    rng = np.random.default_rng(seed)
    M, S = len(Y), Q.shape[0]
    lo = np.zeros((M, S))
    hi = np.repeat(N[None, :].astype(float), M, axis=0)
    for _ in range(5):  # random sub-boxes as branching makes them (Σ_m lo_m ≤ N)
        a = rng.integers(0, N + 1, size=(M, S)).astype(float)
        lo_n = lo + a // (2 * M)
        hi_n = np.maximum(hi - rng.integers(0, 4, size=(M, S)), lo_n)
        en = [np.ones(len(y), bool) for y in Y]
        exact = HullRelaxation(Q, N, Y, strict, eps=1e-11)
        if strict and exact.infeasible(lo_n, hi_n, en):
            continue  # any number bounds an empty node from below
        tight = exact.solve(lo_n, hi_n, en)
        loose = HullRelaxation(Q, N, Y, strict, eps=1e-2).solve(lo_n, hi_n, en)
        assert not tight.infeasible and not loose.infeasible
        assert loose.bound <= tight.bound + 1e-9 * (1 + tight.bound)


@pytest.mark.parametrize("seed", range(6))
def test_hull_bound_never_exceeds_the_objective_at_integer_points(seed):
    """Pinning x to an integer point, the hull QP may not claim more than min_r ‖Qᵀx − ŷ^r‖²."""
    Q, N, Y = _scaled(seed)
    rng = np.random.default_rng(100 + seed)
    M, S = len(Y), Q.shape[0]
    relax = HullRelaxation(Q, N, Y, strict=False)
    for _ in range(5):
        X = np.minimum(rng.integers(0, N + 1, size=(M, S)), N // M)
        sol = relax.solve(X.astype(float), X.astype(float), [np.ones(len(y), bool) for y in Y])
        true = sum(((Y[m] - X[m] @ Q) ** 2).sum(axis=1).min() for m in range(M))
        assert sol.bound <= true + 1e-9
        np.testing.assert_allclose(sol.x, X, atol=1e-6)


def test_single_strategy_relaxation_is_the_continuous_least_squares():
    Q = np.array([[1.0, 0.0], [0.0, 2.0]])
    N = np.array([10, 10])
    relax = HullRelaxation(Q, N, [np.array([[3.5, 5.0]])], strict=False)
    sol = relax.solve(np.zeros((1, 2)), np.full((1, 2), 10.0), [np.ones(1, bool)])
    np.testing.assert_allclose(sol.x, [[3.5, 2.5]], atol=1e-6)
    assert abs(sol.bound) < 1e-8
    # with a box that cuts the optimum off, the bound is the box-constrained optimum
    sol = relax.solve(np.zeros((1, 2)), np.array([[2.0, 10.0]]), [np.ones(1, bool)])
    assert sol.bound == pytest.approx(1.5**2, rel=1e-7)


def test_strict_infeasible_node_is_certified():
    Q = np.array([[1.0, 0.0], [0.0, 1.0]])
    N = np.array([3, 3])
    Y = [np.array([[2.0, 2.0]]), np.array([[2.0, 2.0]])]  # together they need 4 of each
    relax = HullRelaxation(Q, N, Y, strict=True)
    box = np.repeat(N[None, :].astype(float), 2, axis=0)
    sol = relax.solve(np.zeros((2, 2)), box, [np.ones(1, bool)] * 2)
    assert sol.infeasible
    assert relax.infeasible(np.zeros((2, 2)), box, [np.ones(1, bool)] * 2)


def test_mostly_infeasible_strict_nodes_are_decided_by_the_lp_alone():
    """Once most strict nodes have been infeasible, the LP decides a node before any QP: the
    hard form and its elastic twin are not run on it, and a node the LP admits gets the
    same bound as in a relaxation that never went LP-first."""
    Q = np.eye(2)
    N = np.array([4, 4])
    Y = [np.array([[2.0, 2.0], [4.0, 0.0]])] * 2  # two strategies a task: the hull form
    on = [np.ones(2, bool)] * 2
    full = np.repeat(N[None, :].astype(float), 2, axis=0)
    starved = full.copy()
    starved[0, 0] = 1.0  # task 0 gets one robot of species 0: neither strategy is met
    relax = HullRelaxation(Q, N, Y, strict=True)
    qps = []
    for _ in range(6):
        before = relax.solves
        assert relax.solve(np.zeros((2, 2)), starved, on).infeasible
        qps.append(relax.solves - before)
    assert qps[0] > 0 and qps[-1] == 0
    before = relax.solves
    got = relax.solve(np.zeros((2, 2)), full, on)
    assert not got.infeasible and relax.solves > before  # admitted: the QP ran
    fresh = HullRelaxation(Q, N, Y, strict=True).solve(np.zeros((2, 2)), full, on)
    assert got.bound == pytest.approx(fresh.bound, rel=1e-6, abs=1e-8)


def test_sparse_hull_lp_agrees_with_the_node_lp():
    from coalition_fleet.allocation.relaxation import hull_lp_infeasible

    for seed in range(12):
        Q, N, Y = _scaled(seed)
        N = np.maximum(N // (1 + seed % 4), 0)  # from sufficient to starved teams
        relax = HullRelaxation(Q, N, Y, strict=True)
        box = np.repeat(N[None, :].astype(float), len(Y), axis=0)
        node = relax.infeasible(np.zeros_like(box), box, [np.ones(len(y), bool) for y in Y])
        assert hull_lp_infeasible(Q, N, Y) == node


def test_the_reused_node_lp_agrees_with_a_fresh_lp_on_every_box():
    """One highspy model per relaxation, re-solved from its last basis after each box and
    retargeting (node_lp.py), gives the verdict of a fresh scipy LP on the same node."""
    from scipy.optimize import linprog

    rng = np.random.default_rng(7)
    agree = infeasible = 0
    for seed in range(4):
        Q, N, Y = _scaled(seed)
        single = [y[:1] for y in Y]
        relax = HullRelaxation(Q, N, single, strict=True)
        for _ in range(40):
            relax.retarget([y[rng.integers(len(y))][None, :] for y in Y])
            hi = rng.integers(0, N + 1, size=(len(Y), len(N))).astype(float)
            lo = np.floor(hi * rng.random(hi.shape))
            got = relax.infeasible(lo, hi, [np.ones(1, bool)] * len(Y))
            rows = relax.C
            up, low = relax.u_in < 1e19, relax.l_in > -1e19
            fresh = linprog(np.zeros(relax.n), A_ub=np.vstack([rows[up], -rows[low]]),
                            b_ub=np.r_[relax.u_in[up], -relax.l_in[low]],
                            bounds=np.c_[lo.ravel(), hi.ravel()], method="highs")
            assert got == (fresh.status == 2)
            agree += 1
            infeasible += got
    assert agree == 160 and 0 < infeasible < 160  # both verdicts occur
