"""The paper's methods ("Baselines") as functions from a target team to an assignment X (M×S).

- ours: learned strategies and the exact program (opt)–(desired-task-req), Algorithm 1.
- NH (no heterogeneity): one requirement per task, the mean of its demonstrations
  (eq. unimodal), and the same program with that single strategy (a constrained least
  squares problem).
- NC (no context): learned strategies, one drawn at random per task whatever the team, and
  the program with that strategy.
- NA (no abstraction): every demonstration is a strategy; the full program.
- RA (random allocation): every robot joins a uniformly random task; coalitions are disjoint
  and every robot is used.
- BC (behavioural cloning): an MLP regressor from the team (counts and traits) to X, trained
  on the demonstrations; its output is rounded, clipped at zero and cut down to the team, and
  the robots it asked for beyond the team are counted as violations.

All program-based methods run the same exact solver with the same node limit (work, not wall
clock: the same seed gives the same rows on any machine), so they differ
only in the strategies they give it.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import numpy as np

from coalition_fleet.allocation.solver import allocate

NODE_LIMIT = 20_000  # branch-and-bound nodes per solve unless an experiment says otherwise

METHODS = ("ours", "NH", "NC", "NA", "RA", "BC")


@dataclass
class Outcome:
    """One method's assignment for one team."""

    X: np.ndarray  # M×S robot counts, within the team
    seconds: float
    status: str = "ok"  # the solver's status for program-based methods
    relaxed: bool = False  # Algorithm 1 dropped the requirements
    violations: int = 0  # BC: robots asked for beyond the team, before cutting down
    strategy: np.ndarray | None = None  # chosen strategy per task, where there is one
    requirements: list[np.ndarray] | None = None  # the strategies the method gave the program


def _program(Q, N, Y, node_limit: int) -> Outcome:
    t0 = time.perf_counter()
    a = allocate(Q, N, Y, "auto", None, node_limit)
    seconds = time.perf_counter() - t0
    X = a.X if a.X is not None else np.zeros((len(Y), len(N)), np.int64)
    return Outcome(X, seconds, a.status, a.relaxed, strategy=a.strategy,
                   requirements=[np.atleast_2d(Ym) for Ym in Y])


def ours(Q, N, strategies: list[np.ndarray], node_limit: int = NODE_LIMIT) -> Outcome:
    """The learned strategies and the exact program."""
    return _program(Q, N, strategies, node_limit)


def no_heterogeneity(Q, N, demonstrated: list[np.ndarray], node_limit: int = NODE_LIMIT
                     ) -> Outcome:
    """NH: the mean of each task's demonstrated trait vectors as its only strategy."""
    return _program(Q, N, [np.nanmean(y, axis=0, keepdims=True) for y in demonstrated],
                    node_limit)


def no_context(Q, N, strategies: list[np.ndarray], rng: np.random.Generator,
               node_limit: int = NODE_LIMIT) -> Outcome:
    """NC: one learned strategy per task, chosen at random."""
    pick = [int(rng.integers(len(Ym))) for Ym in strategies]
    out = _program(Q, N, [Ym[r:r + 1] for Ym, r in zip(strategies, pick)], node_limit)
    out.strategy = np.array(pick)
    return out


def no_abstraction(Q, N, demonstrated: list[np.ndarray], node_limit: int = NODE_LIMIT
                   ) -> Outcome:
    """NA: every demonstration a strategy of its own."""
    return _program(Q, N, [y[~np.isnan(y).any(axis=1)] for y in demonstrated], node_limit)


def random_allocation(N, n_tasks: int, rng: np.random.Generator) -> Outcome:
    """RA: each robot to a uniformly random task."""
    t0 = time.perf_counter()
    X = np.zeros((n_tasks, len(N)), np.int64)
    for s, n in enumerate(np.asarray(N, np.int64)):
        X[:, s] = np.bincount(rng.integers(n_tasks, size=int(n)), minlength=n_tasks)
    return Outcome(X, time.perf_counter() - t0)


def fit_to_team(X: np.ndarray, N: np.ndarray) -> tuple[np.ndarray, int]:
    """Round, clip at zero and cut an assignment down to the team; also return how many
    robots it asked for beyond the team (the violations)."""
    X = np.maximum(np.rint(np.asarray(X, float)), 0).astype(np.int64)
    N = np.asarray(N, np.int64)
    over = np.maximum(X.sum(axis=0) - N, 0)
    for s in np.flatnonzero(over):  # take from the largest coalitions first
        for _ in range(int(over[s])):
            X[int(np.argmax(X[:, s])), s] -= 1
    return X, int(over.sum())


class BehaviouralCloning:
    """BC: an MLP regressor (scikit-learn) from a team's counts and traits to its assignment.

    The input has a fixed layout, so every demonstration and target team must have the same
    species in the same order; the paper leaves BC out of experiments where they differ.
    """

    def __init__(self, hidden_layer_sizes=(64, 64), random_state: int = 0,
                 max_iter: int = 2000) -> None:
        self.hidden_layer_sizes = hidden_layer_sizes
        self.random_state = random_state
        self.max_iter = max_iter

    @staticmethod
    def _features(Q, N) -> np.ndarray:
        return np.concatenate([np.asarray(N, float), np.asarray(Q, float).ravel()])

    def fit(self, teams: list[tuple[np.ndarray, np.ndarray]], assignments: list[np.ndarray]
            ) -> BehaviouralCloning:
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.neural_network import MLPRegressor
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler

        if not teams or len(teams) != len(assignments):
            raise ValueError("BC needs one assignment per demonstration team")
        if len({np.asarray(Q).shape for Q, _ in teams}) != 1:
            raise ValueError("BC needs every demonstration team to have the same species")
        F = np.array([self._features(Q, N) for Q, N in teams])
        T = np.array([np.asarray(X, float).ravel() for X in assignments])
        self.shape_ = np.asarray(assignments[0]).shape
        self.model_ = make_pipeline(
            StandardScaler(),
            MLPRegressor(hidden_layer_sizes=self.hidden_layer_sizes, max_iter=self.max_iter,
                         random_state=self.random_state))
        with warnings.catch_warnings(record=True) as caught:  # reported, not printed
            warnings.simplefilter("always", ConvergenceWarning)
            self.model_.fit(F, T)
        self.converged_ = not any(issubclass(w.category, ConvergenceWarning) for w in caught)
        return self

    def predict(self, Q, N) -> Outcome:
        t0 = time.perf_counter()
        raw = self.model_.predict(self._features(Q, N)[None, :])[0].reshape(self.shape_)
        X, violations = fit_to_team(raw, N)
        return Outcome(X, time.perf_counter() - t0, violations=violations)
