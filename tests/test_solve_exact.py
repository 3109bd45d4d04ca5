"""The allocator is exact: it agrees with brute force and with SCIP."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support.brute_force import brute_force
from support.fleet_scale import teams as fleet_teams

from coalition_fleet import allocate
from coalition_fleet.allocation.documents import parse_problem
from coalition_fleet.allocation.feasibility import least_shortfall, strict_feasibility
from coalition_fleet.allocation.reference import solve_scip
from coalition_fleet.allocation.requirements import FEAS_TOL, met, unit
from coalition_fleet.allocation.solver import (
    FEASIBILITY_NODES,
    SHORTFALL_NODES,
    _pareto_minimal,
    result_document,
)
from coalition_fleet.paper.instances import demonstration_strategies, numerical_design


def values(top: int):
    """Whole numbers and two-decimal values in [0, top]: ties and near-ties both occur."""
    return st.integers(0, top).map(float) | st.floats(0, top, allow_nan=False).map(
        lambda v: round(v, 2))


def team(draw, S: int, U: int, top: int, most: int) -> tuple[np.ndarray, np.ndarray]:
    """Q (S×U, traits in [0, top]) and N (S, 0..most robots a species)."""
    Q = np.array(draw(st.lists(st.lists(values(top), min_size=U, max_size=U), min_size=S,
                               max_size=S)))
    return Q, np.array(draw(st.lists(st.integers(0, most), min_size=S, max_size=S)))


@st.composite
def tiny_instances(draw):
    S = draw(st.integers(1, 3))
    U = draw(st.integers(1, 3))
    M = draw(st.integers(1, 3))
    Q, N = team(draw, S, U, 6, 3)
    req = values(14)
    Y = [np.array(draw(st.lists(st.lists(req, min_size=U, max_size=U), min_size=1,
                                max_size=3))) for _ in range(M)]
    return Q, N, Y


def _close(a: float, b: float) -> bool:
    if np.isinf(a) or np.isinf(b):
        return np.isinf(a) and np.isinf(b)
    return abs(a - b) <= 1e-6 * max(1.0, abs(b))


def _check_allocation(res, Q, N, Y, strict):
    """What the solver returns is a real allocation with the objective it claims."""
    assert res.X.shape == (len(Y), len(N))
    assert (res.X >= 0).all() and (res.X.sum(axis=0) <= N).all()
    total = 0.0
    for m, r in enumerate(res.strategy):
        d = Y[m][r] - res.X[m] @ Q
        total += float(d @ d)
        if strict:
            assert (d <= 1e-9 * max(1.0, np.abs(Y[m]).max(), np.abs(Q).max())).all()
    assert _close(total, res.objective)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tiny_instances(), st.sampled_from(["strict", "relaxed"]))
def test_matches_brute_force(inst, mode):
    Q, N, Y = inst
    strict = mode == "strict"
    res = allocate(Q, N, Y, mode=mode, time_limit_s=60)
    expected, _ = brute_force(Q, N, Y, strict)
    if np.isinf(expected):
        assert res.status == "infeasible" and res.X is None
        return
    assert res.status == "optimal"
    assert _close(res.objective, expected), (res.objective, expected)
    assert res.bound <= res.objective + 1e-9 and res.gap <= 1e-6
    _check_allocation(res, Q, N, Y, strict)


@pytest.mark.slow
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tiny_instances(), st.sampled_from(["strict", "relaxed"]))
def test_matches_brute_force_with_the_coupling_dual(inst, mode):
    """The Lagrangian bound on Σ_m x_m ≤ N (lagrangian.py, large teams only by default)
    turned on for tiny teams: pruning and screening by priced pair values stay exact."""
    from coalition_fleet.allocation import solver

    Q, N, Y = inst
    strict = mode == "strict"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(solver, "LAGRANGE_FROM", 1)
        res = allocate(Q, N, Y, mode=mode, time_limit_s=60)
    expected, _ = brute_force(Q, N, Y, strict)
    if np.isinf(expected):
        assert res.status == "infeasible" and res.X is None
        return
    assert res.status == "optimal" and _close(res.objective, expected), (res.objective,
                                                                          expected)
    assert res.bound <= res.objective + 1e-9
    _check_allocation(res, Q, N, Y, strict)


@pytest.mark.slow
def test_coupling_dual_bounds_every_pattern():
    """Σ_m a_m^{r_m} − μᵀN never exceeds a pattern's integer optimum (brute force per
    pattern, the priced table after the multiplier steps)."""
    import itertools

    from coalition_fleet.allocation.lagrangian import CouplingDual

    rng = np.random.default_rng(3)
    for _ in range(6):
        S, U, M = 3, 2, 3
        Q = rng.integers(0, 4, (S, U)).astype(float)
        N = rng.integers(1, 4, S)
        Y = [np.round(rng.random((2, U)) * 8, 1) for _ in range(M)]
        for strict in (False, True):
            ok = [np.ones(2, bool) for _ in range(M)]
            if strict:
                ok = [(Ym <= N @ Q + 1e-9).all(axis=1) for Ym in Y]
                if not all(o.any() for o in ok):
                    continue
            dual = CouplingDual(Q, N, Y, strict, 1e-9, ok)
            dual.ascend(np.inf, steps=20)
            for pattern in itertools.product(range(2), repeat=M):
                if not all(ok[m][r] for m, r in enumerate(pattern)):
                    continue
                opt = brute_force(Q, N, [Y[m][r:r + 1] for m, r in enumerate(pattern)],
                                  strict)[0]
                assert dual.pattern(pattern, ok) <= opt + 1e-7 * max(1.0, opt)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tiny_instances(), st.sampled_from(["strict", "relaxed"]))
def test_two_cores_race_to_the_same_optimum(inst, mode):
    """The raced search (a second process, tasks and species permuted) maps its allocation
    back to the problem's own order: the same optimum as brute force."""
    from coalition_fleet.allocation.race import allocate_raced

    Q, N, Y = inst
    res = allocate_raced(Q, N, Y, mode=mode, time_limit_s=60)
    expected, _ = brute_force(Q, N, Y, mode == "strict")
    if np.isinf(expected):
        assert res.status == "infeasible" and res.X is None
        return
    assert res.status == "optimal" and _close(res.objective, expected)
    _check_allocation(res, Q, N, Y, mode == "strict")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tiny_instances())
def test_auto_is_algorithm_1(inst):
    """auto = strict if the team can meet the requirements, else the relaxed program."""
    Q, N, Y = inst
    res = allocate(Q, N, Y, mode="auto", time_limit_s=60)
    strict_opt, _ = brute_force(Q, N, Y, True)
    if np.isfinite(strict_opt):
        assert not res.relaxed and _close(res.objective, strict_opt)
    else:
        relaxed_opt, _ = brute_force(Q, N, Y, False)
        assert res.relaxed and res.notes and _close(res.objective, relaxed_opt)
    assert res.status == "optimal"


@st.composite
def pair_problems(draw):
    S = draw(st.integers(1, 4))
    U = draw(st.integers(1, 3))
    Q, N = team(draw, S, U, 5, 4)
    y = np.array(draw(st.lists(values(5).map(lambda v: 3 * v), min_size=U, max_size=U)))
    start = np.array([draw(st.integers(0, int(n))) for n in N])
    return Q, N, y, start


@pytest.mark.slow
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pair_problems(), st.booleans())
def test_pair_enumeration_is_exact(problem, strict):
    """A pair's optimum by enumeration (refined pairs of small teams) is brute force's, with
    or without the value of a feasible point to narrow the points it scores."""
    from coalition_fleet.allocation.enumeration import PairEnumerator

    Q, N, y, start = problem
    ftol = 1e-9 * max(1.0, float(Q.max(initial=0.0)), float(y.max(initial=0.0)))
    expected = brute_force(Q, N, [y[None, :]], strict)[0]
    enum = PairEnumerator(Q, N, strict, ftol)
    d = y - start @ Q
    ub = np.inf if strict and (d > ftol).any() else float(d @ d)
    for bound in (np.inf, ub):
        value, X = enum.solve(y, bound)
        if np.isinf(expected):
            assert np.isinf(value) and X is None
            continue
        assert _close(value, expected), (value, expected)
        d = y - X[0] @ Q
        assert (X >= 0).all() and (X[0] <= N).all() and _close(float(d @ d), value)
        assert not strict or (d <= ftol).all()


@st.composite
def pattern_problems(draw):
    """A team, one requirement vector per task, prices λ ≥ 0, a box and a cut."""
    S, U, M = draw(st.integers(1, 3)), draw(st.integers(1, 3)), draw(st.integers(2, 3))
    Q, N = team(draw, S, U, 5, 3)
    Y = np.array(draw(st.lists(st.lists(values(5).map(lambda v: 2 * v), min_size=U,
                                        max_size=U), min_size=M, max_size=M)))
    lam = np.array(draw(st.lists(st.floats(0, 20) | st.just(0.0), min_size=S, max_size=S)))
    lo = np.array([[draw(st.integers(0, int(n))) if draw(st.booleans()) else 0 for n in N]
                   for _ in range(M)])
    hi = np.array([[draw(st.integers(int(a), int(n))) if draw(st.booleans()) else int(n)
                    for a, n in zip(row, N)] for row in lo])
    return Q, N, Y, lam, lo, hi, draw(st.floats(0.5, 3.0) | st.just(np.inf))


@pytest.mark.slow
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pattern_problems(), st.booleans())
def test_pattern_enumeration_is_exact(problem, strict):
    """A count node settled by enumeration (`PairEnumerator.pattern`): its priced bound holds
    for every allocation of the box, and when it is complete its allocation is brute force's
    best of the box below the cut, or there is none."""
    import itertools

    from coalition_fleet.allocation.enumeration import PairEnumerator

    Q, N, Y, lam, lo, hi, factor = problem
    ftol = 1e-9 * max(1.0, float(Q.max(initial=0.0)), float(Y.max(initial=0.0)))
    values_ = []  # every allocation of the box that fits the team, with its value
    for flat in itertools.product(*[range(int(a), int(b) + 1)
                                    for a, b in zip(lo.ravel(), hi.ravel())]):
        X = np.array(flat, np.int64).reshape(lo.shape)
        if (X.sum(axis=0) > N).any():
            continue
        D = Y - X @ Q
        if strict and (D > ftol).any():
            continue
        values_.append((float((D * D).sum()), X))
    best = min((v for v, _ in values_), default=np.inf)
    cut = best * factor if np.isfinite(best) and best > 0 and np.isfinite(factor) else factor
    enum = PairEnumerator(Q, N, strict, ftol)
    for bad in (np.nan, np.inf):  # a failed QP's duals conclude nothing
        assert not enum.pattern(Y, np.full(len(N), bad), lo, hi, cut).complete
    verdict = enum.pattern(Y, lam, lo, hi, cut)
    scale = 1e-7 * max(1.0, best if np.isfinite(best) else 1.0)
    assert verdict.bound <= best + scale
    if not verdict.complete:
        return
    below = [v for v, _ in values_ if v < cut - scale]
    if verdict.X is None:
        assert not below, (below, cut)
        return
    X = verdict.X
    D = Y - X @ Q
    assert (X >= lo).all() and (X <= hi).all() and (X.sum(axis=0) <= N).all()
    assert not strict or (D <= ftol).all()
    assert _close(float((D * D).sum()), verdict.value) and verdict.value < cut
    assert _close(verdict.value, best)


@pytest.mark.slow
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pair_problems(), st.booleans(), st.lists(st.floats(0, 30), min_size=4, max_size=4))
def test_priced_pair_enumeration_is_exact(problem, strict, prices):
    """The priced pair problem φ(μ) by enumeration (the Lagrangian table of small teams) is
    brute force's minimum of ‖Qᵀx − ŷ‖² + μᵀx over the integer counts, from below, and its
    count vector reaches it."""
    import itertools

    from coalition_fleet.allocation.enumeration import PairEnumerator

    Q, N, y, _ = problem
    mu = np.array(prices[:len(N)])
    ftol = 1e-9 * max(1.0, float(Q.max(initial=0.0)), float(y.max(initial=0.0)))
    best = np.inf
    for x in itertools.product(*[range(int(n) + 1) for n in N]):
        d = np.array(x) @ Q - y
        if not (strict and (d < -ftol).any()):
            best = min(best, float(d @ d + mu @ np.array(x)))
    value, x = PairEnumerator(Q, N, strict, ftol).priced(y, mu)
    if np.isinf(best):
        assert np.isinf(value) and x is None
        return
    assert value <= best + 1e-12 and _close(value, best), (value, best)
    d = x @ Q - y
    assert (x >= 0).all() and (x <= N).all() and (not strict or (d >= -ftol).all())
    assert _close(float(d @ d + mu @ x), best)


def test_count_nodes_are_settled_by_enumeration(monkeypatch):
    """On the paper's design the priced enumeration closes the count trees: the same optima
    as branching alone, in a fraction of the nodes (node-bounded, so machine-independent)."""
    import coalition_fleet.allocation.solver as solver

    teams = numerical_design(np.random.default_rng(3), 8)
    for t in (teams[2], teams[3], teams[7]):
        settled = allocate(t.Q, t.N, t.Y, time_limit_s=None, node_limit=20_000)
        monkeypatch.setattr(solver, "PATTERN_ENUMERATE", False)
        branched = allocate(t.Q, t.N, t.Y, time_limit_s=None, node_limit=20_000)
        monkeypatch.setattr(solver, "PATTERN_ENUMERATE", True)
        assert settled.status == branched.status == "optimal"
        assert _close(settled.objective, branched.objective)
        assert settled.nodes * 2 < branched.nodes, (settled.nodes, branched.nodes)
        _check_allocation(settled, t.Q, t.N, t.Y, not settled.relaxed)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**32 - 1), st.sampled_from(["strict", "relaxed"]))
def test_matches_brute_force_with_many_strategies(seed, mode):
    """Tasks with enough strategies that their pairs are refined (by enumeration)."""
    from coalition_fleet.allocation.solver import SCREEN_FROM

    rng = np.random.default_rng(seed)
    S, U, M = int(rng.integers(2, 4)), int(rng.integers(1, 4)), int(rng.integers(1, 3))
    Q = rng.integers(0, 4, (S, U)).astype(float)
    N = rng.integers(0, 4, S)
    Y = [np.round(rng.random((SCREEN_FROM + int(rng.integers(0, 4)), U)) * 6, 1)
         for _ in range(M)]
    strict = mode == "strict"
    res = allocate(Q, N, Y, mode=mode, time_limit_s=60)
    expected, _ = brute_force(Q, N, Y, strict)
    if np.isinf(expected):
        assert res.status == "infeasible"
        return
    assert res.status == "optimal" and _close(res.objective, expected), (res.objective,
                                                                          expected)
    _check_allocation(res, Q, N, Y, strict)


def _scip_agrees(inst, strict):
    # ours bounded by nodes, not seconds: on a loaded machine the 120 s limit cut off a
    # search that proves in ~10,000 nodes (and passes alone), so the verdict was the load's
    ours = allocate(inst.Q, inst.N, inst.Y, mode="strict" if strict else "relaxed",
                    time_limit_s=None, node_limit=200_000)
    peer = solve_scip(inst.Q, inst.N, inst.Y, strict, time_limit_s=120)
    if peer.status == "infeasible":
        assert ours.status == "infeasible"
        return
    assert ours.status == "optimal"
    tol = 1e-6 * max(1.0, abs(peer.objective))
    if peer.status == "time_limit":  # a loaded machine: SCIP's proven interval must hold ours
        assert peer.bound - tol <= ours.objective <= peer.objective + tol, (
            ours.objective, peer.bound, peer.objective)
    else:
        assert peer.status == "optimal", peer.status
        assert abs(ours.objective - peer.objective) <= tol, (ours.objective, peer.objective)
    _check_allocation(ours, inst.Q, inst.N, inst.Y, strict)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("strict", [True, False], ids=["strict", "relaxed"])
def test_matches_scip_on_paper_design(seed, strict):
    """4 species, 3 traits, 3 tasks, 3 strategies, 6–33 robots: under- to over-resourced."""
    for inst in numerical_design(np.random.default_rng(seed), 3):
        _scip_agrees(inst, strict)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(2))
@pytest.mark.parametrize("strict", [True, False], ids=["strict", "relaxed"])
def test_matches_scip_with_dozens_of_strategies(seed, strict):
    rng = np.random.default_rng(100 + seed)
    inst = numerical_design(rng, 1)[0]
    inst.Y = [Ym[:24] for Ym in demonstration_strategies(rng, inst.Y, 8)]
    _scip_agrees(inst, strict)


def test_time_limit_reports_incumbent_bound_and_gap():
    rng = np.random.default_rng(7)
    inst = numerical_design(rng, 1, S=10, U=6, M=8, P=5, n_min=20, n_max=100)[0]
    res = allocate(inst.Q, inst.N, inst.Y, mode="relaxed", time_limit_s=0.5)
    assert res.status in ("optimal", "time_limit")
    assert res.X is not None and res.bound <= res.objective + 1e-9
    if res.status == "time_limit":
        assert res.gap > 0


def test_under_resourced_team_is_relaxed_and_says_so():
    Q = np.array([[1.0, 0.0], [0.0, 1.0]])
    N = np.array([2, 1])
    Y = [np.array([[5.0, 0.0]]), np.array([[0.0, 3.0], [3.0, 3.0]])]
    res = allocate(Q, N, Y)
    assert res.relaxed and res.status == "optimal"
    assert "cannot all be met" in res.notes[0]
    assert allocate(Q, N, Y, mode="strict").status == "infeasible"


def test_incumbents_are_reported_improving_and_end_at_the_result():
    """Anytime use: every reported allocation fits the team, each is better than the last,
    and the last one is what `allocate` returns."""
    inst = numerical_design(np.random.default_rng(3), 1, S=6, U=4, M=4, P=3)[0]
    seen = []
    res = allocate(inst.Q, inst.N, inst.Y, mode="relaxed", node_limit=3000, time_limit_s=None,
                   on_incumbent=seen.append)
    assert seen, "no incumbent reported"
    objectives = [s.objective for s in seen]
    assert all(b < a for a, b in zip(objectives, objectives[1:]))
    for s in seen:
        assert (s.X >= 0).all() and (s.X.sum(axis=0) <= inst.N).all() and s.relaxed
        mismatch = sum(min(float(((Ym - s.X[m] @ inst.Q) ** 2).sum(axis=1).min()), np.inf)
                       for m, Ym in enumerate(inst.Y))
        assert s.objective == pytest.approx(mismatch)
    assert objectives[-1] == pytest.approx(res.objective)
    assert [s.nodes for s in seen] == sorted(s.nodes for s in seen)


def test_node_limit_gives_the_same_answer_every_time():
    """Bounded by work, not by a clock: the same allocation and node count each run."""
    inst = numerical_design(np.random.default_rng(7), 1, S=10, U=6, M=8, P=5, n_min=20,
                            n_max=100)[0]
    runs = [allocate(inst.Q, inst.N, inst.Y, mode="auto", node_limit=40, time_limit_s=None)
            for _ in range(2)]
    assert runs[0].status == "node_limit"
    assert runs[0].nodes == runs[1].nodes
    assert runs[0].objective == runs[1].objective
    # ProxSuite's sums may differ in the last bits from one call to the next (Eigen's
    # vectorisation depends on memory alignment): the bound is equal to its tolerance
    assert runs[0].bound == pytest.approx(runs[1].bound, rel=1e-9)
    assert np.array_equal(runs[0].X, runs[1].X)
    assert runs[0].bound <= runs[0].objective


@pytest.mark.slow
def test_node_limit_with_the_coupling_dual_gives_the_same_answer_every_time():
    """Past the pairs, a fleet-scale search runs the multiplier steps (a node each) and
    then its tree: still a function of the input."""
    inst = numerical_design(np.random.default_rng(7), 1, S=10, U=6, M=8, P=5, n_min=20,
                            n_max=100)[0]
    runs = [allocate(inst.Q, inst.N, inst.Y, mode="strict", node_limit=140, time_limit_s=None)
            for _ in range(2)]
    assert runs[0].status == "node_limit"
    assert runs[0].nodes == runs[1].nodes == 140
    assert runs[0].objective == runs[1].objective
    assert runs[0].bound == pytest.approx(runs[1].bound, rel=1e-9)
    assert np.array_equal(runs[0].X, runs[1].X)


@pytest.mark.slow  # about 5 s of search over the three
@pytest.mark.parametrize("index", [0, 2, 3])
def test_fleet_scale_relaxed_teams_match_gurobi(index):
    """The under-resourced fleet-scale teams (tests/data/fleet-scale): proven infeasible in
    strict mode, then proven optimal in relaxed mode at Gurobi 14's proven optimum, within a
    node budget (about 10× what the search takes today), and the result is JSON."""
    t = fleet_teams()[index]
    assert t["mode"] == "relaxed" and t["proven"]
    team, library, _, _ = parse_problem(t["doc"])
    res = allocate(team.Q, team.N, library.requirements(), mode="auto", node_limit=30_000,
                   time_limit_s=None)
    assert res.status == "optimal" and res.relaxed
    assert res.objective == pytest.approx(t["objective"], rel=1e-6)
    assert (res.X.sum(axis=0) <= team.N).all()
    doc = result_document(team, library, res, "auto")
    assert json.loads(json.dumps(doc)) == doc  # plain Python numbers throughout


@pytest.mark.slow  # strict fleet-scale nodes and staffing MILPs: about 10 s
def test_a_strict_search_past_half_its_budget_uses_the_rest():
    """Auto mode gives up the strict program at half the budget only while it has no strict
    point.  Fleet-scale team 1 has one from its first MILPs; its tree reaches the staffing
    checkpoint (200 nodes) at node 300, past half of 320, and must go on to the limit (it used
    to end there, reported as "time_limit" at 300 of 320 nodes)."""
    team, library, _, _ = parse_problem(fleet_teams()[1]["doc"])
    res = allocate(team.Q, team.N, library.requirements(), mode="auto", node_limit=320,
                   time_limit_s=None)
    assert not res.relaxed
    assert res.status == "node_limit" and res.nodes == 320


def test_a_search_needs_some_limit():
    inst = numerical_design(np.random.default_rng(0), 1)[0]
    with pytest.raises(ValueError, match="time limit or a node limit"):
        allocate(inst.Q, inst.N, inst.Y, time_limit_s=None)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(2))
def test_fleet_scale_bounds_hold_against_scip(seed):
    """Fleet scale (8 tasks, 10 species, 6 traits, 5 strategies, 20–100 robots per species):
    neither solver proves these teams within its budget (docs/solver.md), so what is checked
    is that every proof holds: each solver's proven bound is below the other's allocation,
    and our allocation meets the requirements and has the objective we claim."""
    inst = numerical_design(np.random.default_rng(200 + seed), 1, S=10, U=6, M=8, P=5,
                            n_min=20, n_max=100)[0]
    ours = allocate(inst.Q, inst.N, inst.Y, mode="strict", node_limit=300, time_limit_s=None)
    # bounded by nodes, not the clock: at 20 s SCIP found no allocation on a loaded machine
    peer = solve_scip(inst.Q, inst.N, inst.Y, True, time_limit_s=600, node_limit=200)
    assert ours.X is not None and peer.X is not None, (ours.status, peer.status)
    _check_allocation(ours, inst.Q, inst.N, inst.Y, strict=True)
    slack = 1e-6 * max(1.0, abs(peer.objective))
    assert ours.bound <= peer.objective + slack, (ours.bound, peer.objective)
    assert peer.bound <= ours.objective + slack, (peer.bound, ours.objective)
    if ours.status == "optimal":
        assert ours.objective <= peer.objective + slack


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tiny_instances())
def test_feasibility_milp_is_exact(inst):
    """Its "infeasible" is a proof (the strict program has no allocation), and its point
    meets every requirement: it lets a strict search skip a tree that cannot find one."""
    Q, N, Y = inst
    Qf = np.asarray(Q, float)
    sigma = unit(Qf, Y)
    verdict = strict_feasibility(Qf / sigma, N, [np.asarray(y, float) / sigma for y in Y],
                                 FEAS_TOL, 1000)
    expected, _ = brute_force(Q, N, Y, True)
    assert verdict.infeasible == np.isinf(expected)
    if not verdict.infeasible:
        assert verdict.X is not None and (verdict.X.sum(axis=0) <= N).all()
        assert all(any(met(verdict.X[m] @ Qf, y, FEAS_TOL * sigma) for y in Y[m])
                   for m in range(len(Y)))


@pytest.mark.slow
@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(tiny_instances())
def test_least_shortfall_meets_every_requirement_where_a_team_can(inst):
    """The elastic MILP always holds a point that fits the team; solved to its end (tiny
    teams), that point meets every requirement exactly when some allocation does."""
    Q, N, Y = inst
    Qf = np.asarray(Q, float)
    sigma = unit(Qf, Y)
    X = least_shortfall(Qf / sigma, N, [np.asarray(y, float) / sigma for y in Y], FEAS_TOL,
                        1000)
    assert X is not None and (X >= 0).all() and (X.sum(axis=0) <= N).all()
    meets = all(any(met(X[m] @ Qf, y, FEAS_TOL * sigma) for y in Y[m]) for m in range(len(Y)))
    assert meets == np.isfinite(brute_force(Q, N, Y, True)[0])


@pytest.mark.slow
def test_least_shortfall_finds_the_strict_allocation_the_feasibility_milp_misses():
    """A team of the benchmark's big family (12 tasks, 16 species, 8 traits, 50–500 robots
    a species): the feasibility MILP holds no point after its 1,000 nodes, so the search
    used to stop its strict half without one and report a relaxed allocation; the
    least-shortfall MILP meets every requirement within the search's budget for it."""
    rng = np.random.default_rng([0, 6])  # benchmarks/solver.py: seed 0, family "big"
    inst = numerical_design(rng, 4, M=12, S=16, U=8, P=5, n_min=50, n_max=500)[3]
    sigma = unit(inst.Q, inst.Y)
    Q, Y = inst.Q / sigma, [np.asarray(y) / sigma for y in inst.Y]
    minimal = [_pareto_minimal(y) for y in Y]
    verdict = strict_feasibility(Q, inst.N, minimal, FEAS_TOL, FEASIBILITY_NODES)
    assert not verdict.infeasible and verdict.X is None
    X = least_shortfall(Q, inst.N, minimal, FEAS_TOL, SHORTFALL_NODES)
    assert X is not None and (X.sum(axis=0) <= inst.N).all()
    assert all(any(met(X[m] @ inst.Q, y, FEAS_TOL * sigma) for y in inst.Y[m])
               for m in range(len(inst.Y)))


def test_a_team_the_lp_admits_and_integers_do_not_is_proved_under_resourced_at_once():
    """The sums and the hull LP admit this team; no integer allocation meets every task.
    The feasibility MILP proves it after the pairs' roots (6 nodes; the strict tree took 47),
    so auto mode says why and solves the relaxed program with the rest of its budget."""
    Q, N = np.array([[3.0, 3.0], [3.0, 2.0], [3.0, 4.0]]), np.array([1, 1, 3])
    Y = [np.array([[5.0, 0.0], [3.0, 6.0]]), np.array([[11.0, 4.0], [5.0, 1.0]]),
         np.array([[1.0, 6.0], [5.0, 1.0]])]
    assert np.isinf(brute_force(Q, N, Y, True)[0])
    res = allocate(Q, N, Y, mode="strict", time_limit_s=None, node_limit=10)
    assert res.status == "infeasible" and res.X is None
    res = allocate(Q, N, Y, mode="auto", time_limit_s=None, node_limit=400)
    assert res.notes == ["requirements cannot all be met by this team: solved without them"]
    assert res.relaxed and res.status == "optimal"
    assert _close(res.objective, brute_force(Q, N, Y, False)[0])
