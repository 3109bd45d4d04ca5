"""Weights, must tasks and shortfall-first (docs/solver.md, "Weights, must and
shortfall-first"): the allocator stays exact, checked against brute force and SCIP; with
every weight 1 it is the paper's program to the bit; the explanation says why a task went
short; priorities come from documents, TASKS.toml and task requests."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support.brute_force import brute_force_lexicographic

from coalition_fleet.allocation.explain import explain
from coalition_fleet.allocation.lexicographic import level_value, levels_of
from coalition_fleet.allocation.priorities import weights_and_must
from coalition_fleet.allocation.requirements import met, tolerance
from coalition_fleet.allocation.solver import allocate, solve
from coalition_fleet.paper.instances import numerical_design


def values(top: int):
    """Whole numbers and two-decimal values in [0, top]: ties and near-ties both occur."""
    return st.integers(0, top).map(float) | st.floats(0, top, allow_nan=False).map(
        lambda v: round(v, 2))


@st.composite
def weighted_instances(draw):
    """Tiny teams (brute force enumerates them), with random weights and must flags."""
    S, U, M = draw(st.integers(1, 3)), draw(st.integers(1, 3)), draw(st.integers(1, 3))
    Q = np.array(draw(st.lists(st.lists(values(6), min_size=U, max_size=U), min_size=S,
                               max_size=S)))
    N = np.array(draw(st.lists(st.integers(0, 3), min_size=S, max_size=S)))
    Y = [np.array(draw(st.lists(st.lists(values(14), min_size=U, max_size=U), min_size=1,
                                max_size=3))) for _ in range(M)]
    w = np.array(draw(st.lists(st.sampled_from([0.25, 1.0, 4.0]) |
                               st.floats(0.001, 1000).map(lambda v: round(v, 3)),
                               min_size=M, max_size=M)))
    must = np.array(draw(st.lists(st.booleans(), min_size=M, max_size=M)))
    return Q, N, Y, w, must


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-6 * max(1.0, abs(b))


def _claims_hold(res, Q, N, Y, w, must, objective):
    """The allocation fits the team, and its objective and levels are what it says."""
    assert (res.X >= 0).all() and (res.X.sum(axis=0) <= N).all()
    ws = np.ones(len(Y)) if w is None else w
    must = None if must is None or not must.any() else must
    for lv, (name, value, bound) in zip(levels_of(len(Y), must, objective), res.levels):
        assert lv.name == name
        assert _close(level_value(lv, res.X, res.strategy, Q, Y, ws), value)
        assert bound <= value + 1e-9
    mismatch = sum(ws[m] * float(((Y[m][r] - res.X[m] @ Q) ** 2).sum())
                   for m, r in enumerate(res.strategy))
    assert _close(mismatch, res.objective)


def _weighted_matches_brute_force(inst, mode):
    """Σ_m w_m‖ŷ_m − Qᵀx_m‖² with random weights: the optimum of brute force, proved."""
    Q, N, Y, w, _ = inst
    res = allocate(Q, N, Y, mode=mode, time_limit_s=60, weights=w)
    from support.brute_force import brute_force

    if mode == "strict" and np.isinf(brute_force(Q, N, Y, True)[0]):
        assert res.status == "infeasible"
        return
    expected = brute_force_lexicographic(Q, N, Y, w, None, "mismatch",
                                         "auto" if mode == "strict" else "relaxed")
    assert res.status == "optimal" and _close(res.objective, expected[-1]), (
        res.objective, expected)
    assert res.bound <= res.objective + 1e-9
    _claims_hold(res, Q, N, Y, w, None, "mismatch")


def _lexicographic_matches_brute_force(inst, objective, mode):
    """Every level of the lexicographic program (must shortfall, shortfall, mismatch) at
    brute force's optimum, proved."""
    Q, N, Y, w, must = inst
    res = allocate(Q, N, Y, mode=mode, time_limit_s=60, weights=w, must=must,
                   objective=objective)
    expected = brute_force_lexicographic(Q, N, Y, w, must, objective, mode)
    assert res.status == "optimal"
    got = [v for _, v, _ in res.levels] or [res.objective]  # not lexicographic: no levels
    assert len(got) == len(expected) and all(map(_close, got, expected)), (got, expected)
    _claims_hold(res, Q, N, Y, w, must if must.any() else None, objective)
    tol = tolerance(Q, Y)
    if must.any() and got[0] == 0.0:  # every must task met, by the one rule
        assert all(met(res.X[m] @ Q, Y[m][res.strategy[m]], tol) for m in np.flatnonzero(must))


MODES = st.sampled_from(["strict", "relaxed"])
OBJECTIVES = st.sampled_from(["mismatch", "shortfall-first"])
LEX_MODES = st.sampled_from(["auto", "relaxed"])
QUICK = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FULL = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@QUICK
@given(weighted_instances(), MODES)
def test_weighted_matches_brute_force(inst, mode):
    _weighted_matches_brute_force(inst, mode)


@pytest.mark.slow
@FULL
@given(weighted_instances(), MODES)
def test_weighted_matches_brute_force_many(inst, mode):
    _weighted_matches_brute_force(inst, mode)


@QUICK
@given(weighted_instances(), OBJECTIVES, LEX_MODES)
def test_must_and_shortfall_first_match_brute_force(inst, objective, mode):
    _lexicographic_matches_brute_force(inst, objective, mode)


@pytest.mark.slow
@FULL
@given(weighted_instances(), OBJECTIVES, LEX_MODES)
def test_must_and_shortfall_first_match_brute_force_many(inst, objective, mode):
    _lexicographic_matches_brute_force(inst, objective, mode)


def test_weights_of_one_are_the_papers_program_to_the_bit():
    """All weights 1 (or every task normal) is the unweighted search itself: the same
    allocation, objective, bound and node count."""
    for inst in numerical_design(np.random.default_rng(3), 4):
        for mode in ("strict", "relaxed", "auto"):
            a = allocate(inst.Q, inst.N, inst.Y, mode, None, node_limit=3000)
            b = allocate(inst.Q, inst.N, inst.Y, mode, None, node_limit=3000,
                         weights=np.ones(len(inst.Y)), must=np.zeros(len(inst.Y), bool))
            assert a.status == b.status and a.objective == b.objective and a.bound == b.bound
            assert a.nodes == b.nodes and (a.X is None or (a.X == b.X).all())
            assert not b.levels
    assert weights_and_must(["normal", "normal"]) == (None, None)


def test_a_heavier_task_gets_the_robots():
    """Two tasks want the one robot: the unweighted program gives it to the one it fits
    better, a weight of 4 on the other turns that round."""
    Q = np.array([[1.0]])
    N = np.array([1])
    Y = [np.array([[1.0]]), np.array([[1.5]])]
    plain = allocate(Q, N, Y, "relaxed", 10)
    assert plain.X[:, 0].tolist() == [0, 1]  # 1 + 0.25 beats 0 + 2.25
    heavy = allocate(Q, N, Y, "relaxed", 10, weights=[4.0, 1.0])
    assert heavy.X[:, 0].tolist() == [1, 0] and heavy.objective == pytest.approx(2.25)


def test_shortfall_first_uses_the_idle_drone():
    """The issue's case: a search short of range, a drone whose payload the search does not
    ask for.  The paper's objective leaves the drone idle (its payload costs more than the
    range it adds); shortfall-first closes the range gap first."""
    Q = np.array([[2.0, 0.0], [3.0, 6.0]])  # ground: range 2; drone: range 3, payload 6
    N = np.array([1, 1])
    Y = [np.array([[6.0, 0.0]])]  # range 6, no payload
    paper = allocate(Q, N, Y, "auto", 10)
    assert paper.relaxed and paper.X[0].tolist() == [1, 0]  # 16 < 1 + 36
    first = allocate(Q, N, Y, "auto", 10, objective="shortfall-first")
    assert first.X[0].tolist() == [1, 1]
    assert [n for n, _, _ in first.levels] == ["shortfall", "mismatch"]
    assert first.levels[0][1] == pytest.approx(1.0) and first.status == "optimal"


def test_must_task_takes_the_robots_first_and_the_explanation_says_so():
    """An under-resourced team: the must task is met, the normal one goes short, and the
    explanation names the must task as the reason."""
    Q = np.array([[1.0, 0.0], [0.0, 1.0]])
    N = np.array([2, 1])
    Y = [np.array([[2.0, 1.0]]), np.array([[2.0, 0.0]])]  # patrol (normal), rescue (must)
    plain = allocate(Q, N, Y, "auto", 10)
    assert plain.X[1, 0] < 2  # the paper's program shares the two ground robots out
    must = np.array([False, True])
    res = allocate(Q, N, Y, "auto", 10, must=must)
    assert res.X[1].tolist() == [2, 0] and res.levels[0][1] == 0.0
    why = explain(Q, N, Y, res, ["patrol", "rescue"], ["ground", "air"], ["g", "a"],
                  must=must, priorities=["normal", "must"])
    patrol = why["tasks"][0]
    assert patrol["short_because"] == [{"task": "rescue", "priority": "must",
                                        "species": {"g": 2}}]
    assert "higher-priority rescue (must: 2 g)" in why["summary"]
    assert "must tasks met (rescue)" in why["summary"]


def test_must_tasks_that_cannot_all_be_met_say_what_is_short():
    Q = np.array([[1.0]])
    N = np.array([2])
    Y = [np.array([[2.0]]), np.array([[2.0]])]
    must = np.array([True, True])
    res = allocate(Q, N, Y, "auto", 10, must=must)
    assert res.status == "optimal" and res.levels[0][1] == pytest.approx(2.0)  # 1² + 1²
    why = explain(Q, N, Y, res, ["a", "b"], ["range"], ["g"], must=must)
    assert why["must_short"]["team"] == {"range": 2.0}
    assert why["summary"].startswith("must tasks cannot all be met")


def test_problem_documents_carry_priorities_and_the_objective():
    doc = {"traits": ["range"], "species": [{"name": "g", "count": 1, "traits": [1.0]}],
           "tasks": [{"name": "a", "strategies": [[1.0]]}, {"name": "b", "strategies": [[1.5]]}]}

    def served(d):
        return [t["name"] for t in solve(d)["tasks"] if t["assignment"]["g"]]

    assert served(doc) == ["b"]  # 1 + 0.25 beats 2.25
    assert served({**doc, "tasks": [doc["tasks"][0], doc["tasks"][1] | {"priority": "low"}]}) \
        == ["a"]  # 0.25 · 2.25 beats 1 + 0.25 · 0.25
    out = solve({**doc, "tasks": [doc["tasks"][0] | {"weight": 9.0}, doc["tasks"][1]]})
    assert out["tasks"][0]["assignment"]["g"] == 1 and out["tasks"][0]["weight"] == 9.0
    out = solve({**doc, "objective": "shortfall-first"})
    assert out["levels"][0]["name"] == "shortfall"
    for bad in ({"priority": "urgent"}, {"weight": 0}, {"weight": 1e6}):
        with pytest.raises(ValueError, match="problem"):
            solve({**doc, "tasks": [doc["tasks"][0] | bad]})
    with pytest.raises(ValueError):
        solve({**doc, "objective": "fastest"})


def test_allocate_refuses_bad_weights_in_one_line():
    Q, N, Y = np.array([[1.0]]), np.array([1]), [np.array([[1.0]])]
    for bad in ([0.0], [np.nan], [1.0, 1.0], [1e4]):
        with pytest.raises(ValueError, match="weight") as err:
            allocate(Q, N, Y, weights=bad)
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="objective"):
        allocate(Q, N, Y, objective="fastest")
    with pytest.raises(ValueError, match="must"):
        allocate(Q, N, Y, must=[1])


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(3))
def test_weighted_matches_scip_on_paper_design(seed):
    """4 species, 3 traits, 3 tasks, 3 strategies, random weights: SCIP's optimum."""
    from coalition_fleet.allocation.reference import solve_scip

    rng = np.random.default_rng(50 + seed)
    for inst in numerical_design(rng, 2):
        w = rng.choice([0.25, 1.0, 4.0], len(inst.Y)) * rng.uniform(0.5, 2.0, len(inst.Y))
        for strict in (True, False):
            ours = allocate(inst.Q, inst.N, inst.Y, "strict" if strict else "relaxed", None,
                            node_limit=200_000, weights=w)
            peer = solve_scip(inst.Q, inst.N, inst.Y, strict, 120, weights=w)
            if peer.status == "infeasible":
                assert ours.status == "infeasible"
                continue
            assert ours.status == "optimal" and peer.status == "optimal"
            assert abs(ours.objective - peer.objective) <= 1e-6 * max(1.0, peer.objective)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(3))
def test_lexicographic_matches_scip_on_paper_design(seed):
    """Must tasks and shortfall-first on the paper's design (under-resourced teams among
    them): each level at SCIP's optimum, level by level."""
    from coalition_fleet.allocation.reference import solve_scip_lexicographic

    rng = np.random.default_rng(70 + seed)
    for inst in numerical_design(rng, 2, n_min=3, n_max=12):
        M = len(inst.Y)
        w = rng.choice([0.25, 1.0, 4.0], M)
        must = np.zeros(M, bool)
        must[rng.integers(M)] = True
        for objective in ("mismatch", "shortfall-first"):
            ours = allocate(inst.Q, inst.N, inst.Y, "auto", None, node_limit=200_000,
                            weights=w, must=must, objective=objective)
            status, peer, _ = solve_scip_lexicographic(inst.Q, inst.N, inst.Y, w, must,
                                                       objective, "auto", 120)
            assert ours.status == "optimal" and status == "optimal"
            got = [v for _, v, _ in ours.levels]
            assert len(got) == len(peer)
            for a, b in zip(got, peer):
                assert abs(a - b) <= 1e-5 * max(1.0, abs(b)), (got, peer)


@pytest.mark.slow
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(weighted_instances(), MODES)
def test_weighted_coupling_dual_stays_exact(inst, mode):
    """The Lagrangian bound (large teams only by default) on tiny weighted teams: each
    task's pairs priced at μ / w_m keep pruning and screening exact."""
    from support.brute_force import brute_force

    from coalition_fleet.allocation import solver

    Q, N, Y, w, _ = inst
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(solver, "LAGRANGE_FROM", 1)
        res = allocate(Q, N, Y, mode=mode, time_limit_s=60, weights=w)
    if mode == "strict" and np.isinf(brute_force(Q, N, Y, True)[0]):
        assert res.status == "infeasible"
        return
    expected = brute_force_lexicographic(Q, N, Y, w, None, "mismatch",
                                         "auto" if mode == "strict" else "relaxed")
    assert res.status == "optimal" and _close(res.objective, expected[-1])
    assert res.bound <= res.objective + 1e-9


def test_weighted_coupling_dual_bounds_every_pattern():
    """Σ_m w_m φ_m(μ / w_m) − μᵀN never exceeds a weighted pattern's integer optimum."""
    import itertools

    from support.brute_force import brute_force_lexicographic as lex

    from coalition_fleet.allocation.lagrangian import CouplingDual

    rng = np.random.default_rng(5)
    for _ in range(6):
        Q = rng.integers(0, 5, (2, 2)).astype(float)
        N = rng.integers(1, 4, 2)
        Y = [rng.integers(0, 9, (2, 2)).astype(float) for _ in range(2)]
        w = rng.choice([0.25, 1.0, 4.0], 2)
        dual = CouplingDual(Q, N, Y, False, 0.0, [np.ones(2, bool)] * 2, weights=w)
        dual.ascend(np.inf, steps=20)
        for pattern in itertools.product(range(2), range(2)):
            opt = lex(Q, N, [Y[m][r:r + 1] for m, r in enumerate(pattern)], w, None,
                      "mismatch", "relaxed")[-1]
            assert dual.pattern(pattern, [np.ones(2, bool)] * 2) <= opt + 1e-7


def test_weighted_pattern_enumeration_is_exact():
    """A weighted box settled by enumeration: its bound is below every allocation of the
    box, and when complete its allocation is brute force's weighted optimum."""
    import itertools

    from coalition_fleet.allocation.enumeration import PairEnumerator

    rng = np.random.default_rng(11)
    for _ in range(40):
        S, U, M = 2, 2, 2
        Q = rng.integers(0, 4, (S, U)).astype(float)
        N = rng.integers(1, 4, S)
        Y = rng.integers(0, 9, (M, U)).astype(float)
        w = rng.choice([0.25, 1.0, 4.0], M)
        lam = rng.uniform(0, 3, S)
        lo, hi = np.zeros((M, S), np.int64), np.repeat(N[None, :], M, axis=0)
        enum = PairEnumerator(Q, N, False, 1e-9)
        best = np.inf
        for xs in itertools.product(*[range(n + 1) for n in np.repeat(N, M)]):
            X = np.array(xs).reshape(S, M).T
            if (X.sum(axis=0) <= N).all():
                best = min(best, float((w * ((X @ Q - Y) ** 2).sum(axis=1)).sum()))
        verdict = enum.pattern(Y, lam, lo, hi, np.inf, w)
        assert verdict.bound <= best + 1e-9
        if verdict.complete and verdict.X is not None:
            got = float((w * ((verdict.X @ Q - Y) ** 2).sum(axis=1)).sum())
            assert abs(got - best) <= 1e-9 * max(1.0, best)


def test_solve_takes_the_objective_and_prints_the_levels(tmp_path, capsys):
    """`coalition-fleet solve --objective shortfall-first`: the drone case of issue 34, in
    JSON (valid against result.schema.json) and in words; a bad priority exits 2."""
    import json

    import jsonschema

    from coalition_fleet.allocation.documents import schema
    from coalition_fleet.cli import main

    doc = {"traits": ["range", "payload"],
           "species": [{"name": "ground", "count": 1, "traits": [2.0, 0.0]},
                       {"name": "drone", "count": 1, "traits": [3.0, 6.0]}],
           "tasks": [{"name": "search", "strategies": [[6.0, 0.0]], "priority": "high"}]}
    path = tmp_path / "p.json"
    path.write_text(json.dumps(doc))
    assert main(["solve", str(path), "--json", "--objective", "shortfall-first"]) == 0
    out = json.loads(capsys.readouterr().out)
    jsonschema.validate({k: v for k, v in out.items() if k != "file"}, schema("result"))
    assert out["tasks"][0]["assignment"] == {"ground": 1, "drone": 1}
    assert [lv["name"] for lv in out["levels"]] == ["shortfall", "mismatch"]
    assert out["tasks"][0]["weight"] == 4.0
    assert main(["solve", str(path), "--objective", "shortfall-first"]) == 0
    assert "level shortfall: 4" in capsys.readouterr().out  # 4 · (6 − 5)²
    path.write_text(json.dumps({**doc, "tasks": [doc["tasks"][0] | {"priority": "vip"}]}))
    assert main(["solve", str(path)]) == 2
    err = capsys.readouterr().err
    assert "priority" in err and "Traceback" not in err and err.count("\n") == 1
