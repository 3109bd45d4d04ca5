"""Strict incumbents staffed pair by pair (incumbent.pair_point, incumbent.staffed_by_pairs,
incumbent.restaffed).

With more species than traits the strict program's QPs are 0 near every point, so the tree's
rounded points overshoot the requirements far more than the best integer points do; these
tests hold the MILP that finds those points to brute force, and the search that uses them to
the search without them and to brute force.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from coalition_fleet import allocate
from coalition_fleet.allocation import solver
from coalition_fleet.allocation.incumbent import Evaluator, local_search, pair_point, restaffed
from coalition_fleet.allocation.requirements import tolerance


def _reachable_team(seed: int, species: int = 8, traits: int = 3, tasks: int = 3):
    """Requirements a little below demonstrated coalitions' traits, as learned strategies are:
    reachable, so the best integer points overshoot little."""
    rng = np.random.default_rng(seed)
    Q = np.round(rng.uniform(1, 10, size=(species, traits)), 2)
    demos = rng.integers(0, 6, size=(tasks, species))
    Y = [np.round(np.atleast_2d(d @ Q - rng.uniform(0, 4, size=traits)), 2) for d in demos]
    N = demos.sum(axis=0) + rng.integers(1, 4, size=species)
    return Q, N, Y


@pytest.mark.parametrize("seed", range(6))
def test_pair_point_finds_the_least_overshoot_of_a_small_box(seed):
    rng = np.random.default_rng(seed)
    Q = np.round(rng.uniform(0, 1, size=(5, 3)), 3)
    Q[rng.random((5, 3)) < 0.3] = 0.0
    left = rng.integers(2, 7, size=5)
    X = np.array(list(itertools.product(*[range(n + 1) for n in left])))
    T = X @ Q
    y = np.maximum(T[rng.integers(len(T))] - rng.uniform(0, 0.3, size=3), 0.0)
    cost = np.where((T >= y).all(axis=1), ((T - y) ** 2).sum(axis=1), np.inf)
    x = pair_point(Q, left, y, node_limit=10_000)
    e = x @ Q - y
    assert (0 <= x).all() and (x <= left).all()
    assert (e >= -1e-9).all()  # meets the requirement
    # the tangents cannot tell overshoots below a thousandth of a robot's worth apart
    floor = 3 * (2e-3 * Q.max()) ** 2
    assert e @ e <= 1.25 * cost.min() + floor


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(3))
def test_staffed_incumbents_overshoot_far_less_than_the_tree_alone(seed, monkeypatch):
    Q, N, Y = _reachable_team(seed)
    staffed = allocate(Q, N, Y, "strict", time_limit_s=None, node_limit=300)
    monkeypatch.setattr(solver, "PAIRS_STAFF_MAX", 0)
    alone = allocate(Q, N, Y, "strict", time_limit_s=None, node_limit=300)
    assert staffed.objective is not None and alone.objective is not None
    # measured: 4.1 against 29.5, 2.9 against 30.9, 1.8 against 15.1
    assert staffed.objective < 0.5 * alone.objective
    assert staffed.bound <= staffed.objective


@pytest.mark.parametrize("mode", ["strict", "auto"])
@pytest.mark.parametrize("seed", range(2))
def test_searches_with_staffed_incumbents_match_brute_force(seed, mode):
    # 7 species of up to 5 robots: too many for exact pairs by enumeration, so the staffed
    # incumbent is offered; one task keeps brute force to 6^7 points
    rng = np.random.default_rng(100 + seed)
    Q = np.round(rng.uniform(1, 10, size=(7, 3)), 2)
    N = np.full(7, 5)
    d = rng.integers(0, 4, size=(2, 7))
    Y = [np.round(d @ Q - rng.uniform(0, 4, size=(2, 3)), 2)]
    assert not solver.PairEnumerator.fits(N)
    res = allocate(Q, N, Y, mode, time_limit_s=60)
    # one task: brute force is every count vector against every strategy (support.brute_force
    # enumerates the same, task by task, at ten times the cost)
    T = np.array(list(itertools.product(range(6), repeat=7))) @ Q
    tol = tolerance(Q, Y)
    best = min(float(np.where((T >= y - tol).all(axis=1), ((T - y) ** 2).sum(axis=1), np.inf)
                     .min()) for y in Y[0])
    assert res.status == "optimal"
    assert res.objective == pytest.approx(best, rel=1e-7, abs=1e-9)


def test_restaffing_reaches_what_one_and_two_robot_moves_cannot():
    # one robot of species 3 meets (1, 1, 1) with an overshoot of 3; one each of species 0-2
    # meets it exactly, three robots away: no addition, removal or swap of one robot improves
    Q = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [2.0, 2.0, 2.0]])
    N = np.array([1, 1, 1, 2])
    Y = [np.array([[1.0, 1.0, 1.0]]), np.array([[1.0, 1.0, 1.0]])]
    ev = Evaluator(Q, Y, True, 1e-9)
    start = np.array([[0, 0, 0, 1], [0, 0, 0, 1]])
    assert local_search(start, N, ev)[1] == pytest.approx(6.0)
    X, value = restaffed(start, N, ev, Y, node_limit=1000)
    assert value == pytest.approx(3.0)  # the optimum: only one task can have species 0-2
    assert value == pytest.approx(ev.total(X)[0])
    assert (X.sum(axis=0) <= N).all() and (X >= 0).all()


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(3))
def test_restaffing_keeps_the_team_and_never_loses(seed):
    Q, N, Y = _reachable_team(seed, species=10)
    ev = Evaluator(Q, Y, True, 1e-9)
    start = allocate(Q, N, Y, "strict", time_limit_s=None, node_limit=30).X
    X, value = restaffed(start, N, ev, Y, node_limit=500)
    assert (X.sum(axis=0) <= N).all() and (X >= 0).all()
    assert value == pytest.approx(ev.total(X)[0])
    assert value <= ev.total(start)[0]


@pytest.mark.parametrize("index", [1, 4])
def test_local_search_from_a_strict_point_keeps_it_strict_and_improves_it(index):
    """From an allocation that meets every requirement, the descent stays on such allocations
    and ends no worse.  It used to descend on the merit (a small price on shortfalls, in
    scaled units) and, from the feasibility MILP's points of the strict fleet-scale teams,
    ended just short of a requirement every time: the caller then kept the unpolished point."""
    from support.fleet_scale import teams as fleet_teams

    from coalition_fleet.allocation.documents import parse_problem
    from coalition_fleet.allocation.feasibility import strict_feasibility
    from coalition_fleet.allocation.requirements import FEAS_TOL, unit
    from coalition_fleet.allocation.solver import _pareto_minimal

    team, library, _, _ = parse_problem(fleet_teams()[index]["doc"])
    Y = library.requirements()
    sigma = unit(team.Q, Y)
    Q, Y = team.Q / sigma, [Ym / sigma for Ym in Y]
    found = strict_feasibility(Q, team.N, [_pareto_minimal(Ym) for Ym in Y], FEAS_TOL, 1000)
    assert found.X is not None
    ev = Evaluator(Q, Y, True, FEAS_TOL)
    X = np.minimum(found.X, team.N[None, :])
    start = ev.total(X)[0]
    assert np.isfinite(start)  # the MILP's rows are the requirements, within its tolerance
    Xd, value = local_search(X, team.N, ev)
    assert (Xd.sum(axis=0) <= team.N).all() and (Xd >= 0).all()
    assert np.isfinite(value) and value == pytest.approx(ev.total(Xd)[0])
    assert value < 0.9 * start  # far from the optimum, one-robot moves gain a lot


def test_the_pattern_milp_improves_a_strict_fleet_scale_point():
    """From a strict point of fleet-scale team 1 (the feasibility MILP's, polished), the MILP
    over that point's strategies, with tangents exact at it, gives an allocation that fits
    the team, meets every requirement and is better (incumbent.pattern_milp)."""
    from support.fleet_scale import teams as fleet_teams

    from coalition_fleet.allocation.documents import parse_problem
    from coalition_fleet.allocation.feasibility import strict_feasibility
    from coalition_fleet.allocation.incumbent import pattern_milp
    from coalition_fleet.allocation.requirements import FEAS_TOL, unit
    from coalition_fleet.allocation.solver import _pareto_minimal

    team, library, _, _ = parse_problem(fleet_teams()[1]["doc"])
    Y = library.requirements()
    sigma = unit(team.Q, Y)
    Q, Y = team.Q / sigma, [Ym / sigma for Ym in Y]
    ev = Evaluator(Q, Y, True, FEAS_TOL)
    found = strict_feasibility(Q, team.N, [_pareto_minimal(Ym) for Ym in Y], FEAS_TOL, 1000)
    X, start = local_search(np.minimum(found.X, team.N[None, :]), team.N, ev)
    assert np.isfinite(start)
    _, strategy = ev.total(X)
    Xp = pattern_milp(Q, team.N, X, [Y[m][r] for m, r in enumerate(strategy)], True, 300,
                      np.inf)
    assert Xp is not None and (Xp >= 0).all() and (Xp.sum(axis=0) <= team.N).all()
    value = ev.total(Xp)[0]
    assert np.isfinite(value) and value < 0.9 * start
