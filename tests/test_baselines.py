"""Every baseline respects the team; BC's violations are counted, not hidden."""

from __future__ import annotations

import numpy as np
import pytest

from coalition_fleet.paper import baselines as B
from coalition_fleet.paper.experiments.combat import Army, fight
from coalition_fleet.paper.experiments.starcraft import model_traits
from coalition_fleet.paper.instances import numerical_design
from coalition_fleet.paper.scenarios import load

TEAMS = numerical_design(np.random.default_rng(5), 6)


@pytest.mark.parametrize("seed", range(3))
def test_program_and_random_baselines_stay_within_the_team(seed):
    rng = np.random.default_rng(seed)
    t = TEAMS[seed]
    demonstrated = [np.repeat(Ym, 4, axis=0) * rng.uniform(0.9, 1.1, (4 * len(Ym), 3))
                    for Ym in t.Y]
    outs = [B.ours(t.Q, t.N, t.Y, 5), B.no_heterogeneity(t.Q, t.N, demonstrated, 5),
            B.no_context(t.Q, t.N, t.Y, rng, 5), B.no_abstraction(t.Q, t.N, demonstrated, 5),
            B.random_allocation(t.N, len(t.Y), rng)]
    for out in outs:
        assert out.X.shape == (len(t.Y), len(t.N))
        assert (out.X >= 0).all() and (out.X.sum(axis=0) <= t.N).all()
    assert (outs[-1].X.sum(axis=0) == t.N).all()  # RA uses every robot


def test_nh_uses_one_requirement_the_mean_of_the_demonstrations():
    t = TEAMS[0]
    demonstrated = [np.array([[10.0, 0, 0], [0, 10.0, 0]])] * len(t.Y)
    a = B.no_heterogeneity(t.Q, t.N, demonstrated, 5)
    b = B.ours(t.Q, t.N, [np.array([[5.0, 5.0, 0]])] * len(t.Y), 5)
    assert np.array_equal(a.X, b.X)


def test_fit_to_team_counts_what_it_cuts():
    X, v = B.fit_to_team(np.array([[3.6, -1.0], [2.2, 1.4]]), np.array([3, 5]))
    assert v == 3  # rounded, it asks for 4 + 2 = 6 robots of species 0; the team has 3
    assert (X.sum(axis=0) <= [3, 5]).all() and (X >= 0).all()


def test_behavioural_cloning_learns_a_mapping_and_reports_violations():
    rng = np.random.default_rng(1)
    teams, Xs = [], []
    Q = np.array([[1.0, 2.0], [2.0, 1.0]])
    for _ in range(80):  # the expert always sends 8 robots of species 0 and half of species 1
        N = rng.integers(10, 20, size=2)
        teams.append((Q, N))
        Xs.append(np.array([[8, 0], [0, N[1] // 2]]))
    bc = B.BehaviouralCloning(random_state=0).fit(teams, Xs)
    out = bc.predict(Q, np.array([12, 12]))
    assert (out.X.sum(axis=0) <= 12).all() and out.violations == 0
    assert abs(out.X[0, 0] - 8) <= 1 and abs(out.X[1, 1] - 6) <= 2
    small = bc.predict(Q, np.array([3, 12]))  # it still asks for about 8 of the 3 robots
    assert (small.X.sum(axis=0) <= [3, 12]).all() and small.violations > 0
    with pytest.raises(ValueError, match="same species"):
        B.BehaviouralCloning().fit([(np.zeros((2, 2)), [1, 1]), (np.zeros((3, 2)), [1, 1, 1])],
                                   [np.zeros((1, 2)), np.zeros((1, 3))])


def test_combat_model_follows_the_square_law_and_the_papers_demonstrations():
    sc = load("starcraft")
    names = list(sc["species"])
    raw = np.array([sc["species"][s] for s in names], float)
    enemy = Army(np.array([sc["enemy"].get(s, 0) for s in names]), raw)
    zealots = names.index("zealot")
    big, small = np.zeros(len(names), int), np.zeros(len(names), int)
    big[zealots], small[zealots] = 60, 5
    assert fight(Army(big, raw), enemy).won and not fight(Army(small, raw), enemy).won
    assert not fight(Army(np.zeros(len(names), int), raw), enemy).won
    # strategy 3 of the paper's table (21 Zealots, 9 Marauders) beats 10 Stalkers + 15 Zealots
    s3 = np.zeros(len(names), int)
    s3[zealots], s3[names.index("marauder")] = 21, 9
    assert fight(Army(s3, raw), enemy).won
    t = model_traits(raw)
    assert t[names.index("stalker"), 8] == 1 and t[zealots, 8] == 0  # speed > 4
    assert t[zealots, 7] == pytest.approx(1 / 0.86)  # cooldown inverted
    # 21 Zealots + 9 Marauders aggregate to the paper's strategy 3
    assert s3 @ t == pytest.approx(np.array(sc["inferred_strategies"]["strategies"][2]), rel=1e-3)


def test_copies_of_one_task_get_their_coalitions_in_one_order_whatever_the_solver_gave():
    """StarCraft's four battles are copies of one task: an outcome and any permutation of
    its tasks become the same outcome, what each task pursued moving with its coalition."""
    from coalition_fleet.paper.experiments.common import canonical

    X = np.array([[3, 1], [0, 5], [3, 0], [0, 4]])
    reqs = [np.full((1, 2), k) for k in range(4)]
    out = B.Outcome(X, 0.0, strategy=np.arange(4), requirements=reqs)
    rng = np.random.default_rng(0)
    for _ in range(5):
        p = rng.permutation(4)
        c = canonical(B.Outcome(X[p], 0.0, strategy=p, requirements=[reqs[i] for i in p]))
        assert np.array_equal(c.X, canonical(out).X)
        assert np.array_equal(c.X, [[0, 4], [0, 5], [3, 0], [3, 1]])
        for row, s, r in zip(c.X, c.strategy, c.requirements):
            assert np.array_equal(row, X[s]) and r[0, 0] == s  # pursued what it pursued
