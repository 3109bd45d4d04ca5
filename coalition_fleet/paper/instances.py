"""Random instances in the manner of the paper's "Numerical analyses" design.

S species, U traits, M tasks, P strategies per task.  Each task's strategies are the means of
a P-component Gaussian mixture in trait space; team sizes are uniform in [n_min, n_max] per
species.  Requirements are scaled so that the average team is about sufficiently resourced,
which makes the small teams under- and the large ones over-resourced (see LOW, HIGH).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# A strategy asks, per trait, for LOW..HIGH times a task's share of the average team's supply:
# with 6–33 robots per species about a quarter of the teams cannot meet the requirements
# (under-resourced), large teams leave many robots idle (over-resourced).
LOW, HIGH = 0.4, 1.8


@dataclass
class Instance:
    Q: np.ndarray  # S×U
    N: np.ndarray  # S
    Y: list[np.ndarray]  # per task, P_m×U strategies


def species_traits(rng: np.random.Generator, S: int, U: int) -> np.ndarray:
    """Non-negative traits; about a third are zero so species specialise."""
    Q = rng.uniform(1.0, 10.0, size=(S, U))
    Q[rng.random((S, U)) < 0.3] = 0.0
    for s in np.flatnonzero(Q.sum(axis=1) == 0):  # every species has some trait
        Q[s, rng.integers(U)] = rng.uniform(1.0, 10.0)
    return np.round(Q, 2)


def mixture_strategies(rng: np.random.Generator, Q: np.ndarray, M: int, P: int,
                       n_mean: float) -> list[np.ndarray]:
    """For each task, P well separated strategy means, in units the mean team can supply."""
    S, U = Q.shape
    supply = Q.sum(axis=0) * n_mean / M  # per-task share of the average team's traits
    out = []
    for _ in range(M):
        means = []
        for _ in range(P):
            v = rng.uniform(LOW, HIGH, size=U) * supply
            v[rng.random(U) < 0.3] = 0.0  # strategies differ in which traits they use
            means.append(v)
        out.append(np.round(np.array(means), 2))
    return out


def numerical_design(rng: np.random.Generator, n_teams: int, S: int = 4, U: int = 3, M: int = 3,
                     P: int = 3, n_min: int = 6, n_max: int = 33) -> list[Instance]:
    """Target teams sharing one strategy library; traits per team vary around a base."""
    base = species_traits(rng, S, U)
    Y = mixture_strategies(rng, base, M, P, (n_min + n_max) / 2)
    teams = []
    for _ in range(n_teams):
        Q = np.round(np.clip(base * rng.uniform(0.7, 1.3, size=base.shape), 0, None), 2)
        N = rng.integers(n_min, n_max + 1, size=S)
        teams.append(Instance(Q, N, Y))
    return teams


def demonstration_strategies(rng: np.random.Generator, Y: list[np.ndarray], per_strategy: int,
                             noise: float = 0.05) -> list[np.ndarray]:
    """The "no abstraction" library: every (noisy) demonstration is a strategy of its own."""
    out = []
    for Ym in Y:
        reps = np.repeat(Ym, per_strategy, axis=0)
        out.append(np.round(np.clip(reps * rng.normal(1.0, noise, size=reps.shape), 0, None), 2))
    return out
