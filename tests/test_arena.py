"""The Robotarium-scale arena that judges the Robotarium experiment's coalitions (issue 17,
item 7): what each task physically needs, trials that differ, and determinism."""

from __future__ import annotations

import numpy as np
import pytest

from coalition_fleet.paper.experiments import arena

SPECIES = ["ground", "aerial", "mini_ground", "mini_aerial"]
TRAITS = {"ground": dict(coverage_m2=2, payload_lb=10, aerial=0, miniature=0),
          "aerial": dict(coverage_m2=2, payload_lb=10, aerial=1, miniature=0),
          "mini_ground": dict(coverage_m2=2, payload_lb=0, aerial=0, miniature=1),
          "mini_aerial": dict(coverage_m2=1, payload_lb=0, aerial=1, miniature=1)}
TASKS = ["move_debris", "search_urban", "retrieve_narrow"]
TABLE = np.array([[5, 0, 0, 0], [0, 4, 0, 0], [0, 0, 3, 0]])  # one strategy of each task


def rates(X, trials=40) -> np.ndarray:
    return np.array([arena.trial(np.array(X), SPECIES, TRAITS, TASKS, s)
                     for s in range(trials)]).mean(axis=0)


@pytest.mark.slow
def test_the_papers_coalitions_do_their_tasks_and_smaller_ones_fall_short():
    assert (rates(TABLE) >= [1.0, 1.0, 0.6]).all()
    short = rates([[4, 0, 0, 0], [0, 2, 0, 0], [0, 0, 1, 0]])
    assert short[0] == 0.0  # 40 lb cannot move 50 lb
    assert short[1] < 1.0 and short[2] == 0.0  # too little coverage in the time


def test_debris_needs_one_kind_of_carrier_and_the_passage_only_miniatures():
    mixed = rates([[3, 2, 0, 0], [0, 0, 0, 0], [5 - 3, 2, 0, 0]])
    assert mixed[0] == 0.0  # 30 lb pushed and 20 lb lifted do not add up
    assert mixed[2] == 0.0  # full-size robots stop at the passage's entrance


def test_trials_differ_and_each_is_a_function_of_its_seed():
    a = [arena.trial(TABLE, SPECIES, TRAITS, TASKS, s) for s in range(40)]
    assert a == [arena.trial(TABLE, SPECIES, TRAITS, TASKS, s) for s in range(40)]
    assert len({tuple(x) for x in a}) > 1  # speed and sensing vary: not one question
    r1 = arena.robots_for({"ground": 2}, TRAITS, np.random.default_rng([1, 0]))
    r2 = arena.robots_for({"ground": 2}, TRAITS, np.random.default_rng([2, 0]))
    assert [r.speed for r in r1] != [r.speed for r in r2]
