"""Metrics and statistics on cases small enough to compute by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from coalition_fleet.paper.metrics import (
    exact_mismatch,
    meets,
    min_mismatch,
    score_tasks,
    success_rate,
    utilisation,
)
from coalition_fleet.paper.stats import compare

Q = np.array([[1.0, 0.0], [0.0, 2.0]])  # species a: 1 of trait 0; species b: 2 of trait 1


def test_exact_mismatch_is_the_relative_distance_to_the_nearest_strategy():
    Y = np.array([[3.0, 4.0], [10.0, 0.0]])
    # x = (3, 1) gives traits (3, 2): distance 2 to (3, 4) (norm 5), 7.28 to (10, 0) (norm 10)
    assert exact_mismatch([3, 1], Q, Y) == pytest.approx(min(2 / 5, math.hypot(7, 2) / 10))
    assert exact_mismatch([3, 2], Q, Y) == 0.0


def test_min_mismatch_ignores_overprovision_and_is_zero_when_a_strategy_is_met():
    Y = np.array([[3.0, 4.0]])
    assert min_mismatch([5, 5], Q, Y) == 0.0  # traits (5, 10) ≥ (3, 4)
    # traits (1, 10): short by 2 on trait 0 only → 2 / 5
    assert min_mismatch([1, 5], Q, Y) == pytest.approx(0.4)
    # the nearest strategy to being met counts: (1, 10) meets (0, 6) fully
    assert min_mismatch([1, 5], Q, np.array([[3.0, 4.0], [0.0, 6.0]])) == 0.0
    assert exact_mismatch([5, 5], Q, Y) > 0  # while E_exact does penalise it


def test_zero_strategy_is_normalised_by_one():
    assert exact_mismatch([1, 0], Q, np.zeros((1, 2))) == pytest.approx(1.0)
    assert min_mismatch([0, 0], Q, np.zeros((1, 2))) == 0.0


def test_utilisation_success_and_meets():
    assert utilisation([2, 1], [4, 4]) == pytest.approx(3 / 8)
    assert success_rate(3, 4) == 75.0
    assert math.isnan(success_rate(0, 0))
    assert meets([3, 2], Q, np.array([[3.0, 4.0]]))
    assert not meets([2, 2], Q, np.array([[3.0, 4.0]]))


def test_met_in_the_paper_is_met_in_a_plan_at_the_tolerance_s_edge():
    """The paper's "requirements met" is the plans' rule (requirements.met within the
    problem's tolerance: FEAS_TOL times its largest trait or requirement, here species b's
    1000), not a scale of the task's own (its 10 gave 1e-8, and the coalition a tol/2 short
    counted as unmet in the paper while its plan said met)."""
    from coalition_fleet.allocation.requirements import met, tolerance

    Qb = np.array([[1.0, 0.0], [0.0, 1000.0]])
    tol = tolerance(Qb, [np.array([[10.0, 0.0]]), np.array([[0.0, 1000.0]])])
    assert tol == pytest.approx(1e-6)
    Y = [np.array([[10.0 + tol / 2, 0.0]]), np.array([[10.0 + 2 * tol, 0.0]]),
         np.array([[0.0, 1000.0]])]
    X = np.array([[10, 0], [10, 0], [0, 1]])
    scores = score_tasks(X, Qb, [30, 1], Y)
    tol = tolerance(Qb, Y)
    assert [s.met for s in scores] == [met(X[m] @ Qb, Y[m][0], tol) for m in range(3)] == \
        [True, False, True]
    # alone, a task is its own problem, whose unit is the team's 1000 all the same
    assert meets(X[0], Qb, Y[0]) and not meets(X[1], Qb, Y[1])


def test_score_tasks_checks_the_shape():
    s = score_tasks(np.array([[3, 2], [0, 0]]), Q, [4, 4], [np.array([[3.0, 4.0]])] * 2)
    assert s[0].met and s[0].e_min == 0.0 and s[0].ru == pytest.approx(5 / 8)
    assert not s[1].met and s[1].e_min == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shape"):
        score_tasks(np.zeros((3, 2)), Q, [4, 4], [np.array([[3.0, 4.0]])] * 2)


def test_kruskal_and_dunn_separate_shifted_samples_and_not_equal_ones():
    rng = np.random.default_rng(0)
    a, b, c = rng.normal(0, 1, 40), rng.normal(0, 1, 40), rng.normal(3, 1, 40)
    res = compare("e", {"a": a, "b": b, "c": c})
    assert res.kruskal_p < 1e-6
    assert res.p("a", "c") < 1e-4 and res.p("b", "c") < 1e-4
    assert res.p("a", "b") > 0.05
    assert math.isnan(res.p("a", "a"))
    same = compare("e", {"a": np.zeros(5), "b": np.zeros(5)})
    assert same.kruskal_p == 1.0


def test_no_headline_number_comes_from_an_unfinished_search():
    """Issue 17, item 5: NA stopped at its limit on every team and its errors were its
    unfinished searches'.  Rows of stopped searches are left out of medians and tests, and
    summarised apart."""
    from coalition_fleet.paper.experiments.report import Row, markdown, summarize

    def row(team, method, status, e):
        return Row(team, method, "t", e, e, 0.1, e == 0, e, e, e, e == 0, None, False, status,
                   0, 1.0, 1.0)

    rows = [row(j, "ours", "optimal", 0.0) for j in range(4)] + \
        [row(j, "NA", "node_limit", 0.5) for j in range(3)] + [row(3, "NA", "optimal", 0.1)]
    s = summarize(rows, ("ours", "NA"), {})
    na = s["methods"]["NA"]
    assert na["teams"] == 1 and na["e_min"]["median"] == pytest.approx(10.0)
    assert na["stopped"]["teams"] == 3 and na["stopped"]["e_min"]["median"] == 50.0
    assert "## Runs stopped at their limit" in markdown(s, "x")
    rows = [r for r in rows if r.status != "optimal" or r.method == "ours"]  # NA never ends
    s = summarize(rows, ("ours", "NA"), {})
    assert s["methods"]["NA"]["teams"] == 0 and not s["tests"]  # nothing to compare
    assert "| NA | 3 |" in markdown(s, "x")


def test_success_is_compared_paired_by_trial():
    """Issue 17: every method meets the same trials, so success is compared trial by trial
    (exact McNemar): only trials the two disagree on count, and a method that wins the
    same trials as ours is not told apart however many trials there are."""
    from scipy.stats import binomtest

    from coalition_fleet.paper.experiments.report import Row, markdown, summarize
    from coalition_fleet.paper.stats import paired_success

    ours = {j: j % 4 != 0 for j in range(40)}  # wins 30 of 40
    worse = {j: j % 2 == 0 for j in range(40)}  # 20 of 40: 20 trials only ours, 10 only it
    same = dict(ours)
    got = paired_success(ours, {"worse": worse, "same": same, "none": {}})
    assert (got["worse"].pairs, got["worse"].ours_only, got["worse"].other_only) == (40, 20, 10)
    raw = binomtest(20, 30, 0.5).pvalue
    assert got["same"].p == 1.0 and got["none"].pairs == 0
    assert got["worse"].p == pytest.approx(min(1.0, raw * 3))  # BH: the smallest of three

    def row(team, method, won):
        return Row(team, method, "t", 0.0, 0.0, 0.1, True, 0.0, 0.0, 0.0, True, won, False,
                   "optimal", 0, 1.0, 1.0)

    rows = [row(j, "ours", w) for j, w in ours.items()] + \
        [row(j, "RA", w) for j, w in worse.items()]
    s = summarize(rows, ("ours", "RA"), {})
    assert s["tests"]["sr"]["RA"] == {"pairs": 40, "ours_only": 20, "other_only": 10,
                                      "p": pytest.approx(raw),
                                      # 20 against 10 discordant trials: p 0.099
                                      "direction": "no difference"}
    assert "| RA | 40 | 20 | 10 |" in markdown(s, "x")
