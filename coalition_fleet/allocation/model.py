"""The paper's objects as plain records: a team (Q, N), strategies (Ŷ_m) and assignments (X).

Symbols follow Srikanthan & Ravichandar, "Problem formulation":
S species, U traits, M tasks, P_m strategies for task m.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Team:
    """A heterogeneous team: species-trait matrix Q (S×U) and robots per species N (S)."""

    species: tuple[str, ...]
    traits: tuple[str, ...]
    Q: np.ndarray
    N: np.ndarray

    def __post_init__(self) -> None:
        Q = np.asarray(self.Q, dtype=float)
        N = np.asarray(self.N, dtype=np.int64)
        if Q.shape != (len(self.species), len(self.traits)):
            raise ValueError(
                f"Q has shape {Q.shape}, expected {(len(self.species), len(self.traits))}"
            )
        if N.shape != (len(self.species),):
            raise ValueError(f"N has shape {N.shape}, expected ({len(self.species)},)")
        object.__setattr__(self, "Q", Q)
        object.__setattr__(self, "N", N)


@dataclass(frozen=True)
class TaskStrategies:
    """The strategies of one task: rows of `requirements` are the vectors ŷ_m^(r) (P_m×U).

    `support` counts the demonstrations behind each strategy and `spread` is their
    per-trait standard deviation; both are empty for hand-written strategies.
    """

    name: str
    requirements: np.ndarray
    support: tuple[int, ...] = ()
    spread: np.ndarray | None = None

    def __post_init__(self) -> None:
        Y = np.atleast_2d(np.asarray(self.requirements, float))
        object.__setattr__(self, "requirements", Y)

    @property
    def n_strategies(self) -> int:
        return self.requirements.shape[0]


@dataclass(frozen=True)
class StrategyLibrary:
    """Strategies for every task, over one named trait space."""

    traits: tuple[str, ...]
    tasks: tuple[TaskStrategies, ...]
    info: dict = field(default_factory=dict)

    @property
    def task_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.tasks)

    def requirements(self) -> list[np.ndarray]:
        """Ŷ_m for every task, each P_m×U."""
        return [t.requirements for t in self.tasks]


@dataclass(frozen=True)
class Demonstration:
    """One expert assignment X^(i) (M×S counts) for the team Q^(i) it was given."""

    team: Team
    X: np.ndarray
    demonstrated: np.ndarray  # bool (M,): which tasks this demonstration covers

    def aggregated_traits(self) -> np.ndarray:
        """Y^(i) = X^(i) Q^(i), eq. (demo_trait_agg); rows of undemonstrated tasks are NaN."""
        Y = aggregated_traits(self.X, self.team.Q)
        Y[~self.demonstrated] = np.nan
        return Y


def aggregated_traits(X: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Task-trait matrix Y = X Q, i.e. y_m = Qᵀ x_m (Definition "aggregation")."""
    return np.asarray(X, float) @ np.asarray(Q, float)


@dataclass(frozen=True)
class TaskSpec:
    """A task the fleet is given: its name (the strategy library's) and, optionally, where
    it is ({lat, lon, alt}: aerial missions and the map).  A record of the model, not of a
    file: TASKS.toml (`fleets.read_tasks`) and task requests make them, and the
    coordinator's core plans with them without reading any file."""

    name: str
    location: dict[str, float] = field(default_factory=dict)
    # low, normal, high or must (allocation/priorities.py); `weight`, if given, replaces
    # the priority's weight in the objective
    priority: str = "normal"
    weight: float | None = None
