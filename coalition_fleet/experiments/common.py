"""Pieces the experiments share: expert demonstrations, and running the methods on teams."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from .. import baselines as B
from ..learn import StrategyLearner
from ..model import Demonstration, Team
from ..solver import allocate
from .report import Row, measured, rows_for

MEMORY_TEAMS = 2  # teams per method rerun under tracemalloc for the peak-memory figure


@dataclass
class Demonstrations:
    """Expert assignments with the teams they were made for."""

    species: tuple[str, ...]
    traits: tuple[str, ...]
    tasks: tuple[str, ...]
    teams: list[tuple[np.ndarray, np.ndarray]]  # (Q, N) per demonstration
    X: list[np.ndarray]  # M×S per demonstration
    intended: list[np.ndarray]  # the strategy index the expert pursued, per task

    def records(self) -> list[Demonstration]:
        return [Demonstration(Team(self.species, self.traits, Q, N), X,
                              np.ones(len(self.tasks), bool))
                for (Q, N), X in zip(self.teams, self.X)]

    def demonstrated(self) -> list[np.ndarray]:
        """Per task, every demonstration's aggregated traits y_m^(i) = Q^(i)ᵀ x_m^(i)."""
        return [np.array([X[m] @ Q for (Q, _), X in zip(self.teams, self.X)])
                for m in range(len(self.tasks))]


def expert_demonstrations(rng: np.random.Generator, draw_team: Callable[[], tuple],
                          Y: list[np.ndarray], n: int, noise: float = 0.05,
                          max_tries: int = 50, time_limit_s: float = 0.25
                          ) -> tuple[list, list, list]:
    """n successful expert assignments: for each team the expert picks one true strategy per
    task, aims at it with a relative error of `noise` per trait (experts are not exact), and
    solves the strict program (its best assignment within `time_limit_s`: experts are good,
    not provably optimal); teams that cannot meet the aim are redrawn (demonstrations are
    past successes)."""
    teams, Xs, intended = [], [], []
    tries = 0
    while len(Xs) < n:
        tries += 1
        if tries > max_tries * n:
            raise RuntimeError(f"only {len(Xs)} of {n} demonstrations found feasible teams")
        Q, N = draw_team()
        pick = np.array([rng.integers(len(Ym)) for Ym in Y])
        aim = [np.clip(Ym[r] * rng.normal(1.0, noise, size=Ym.shape[1]), 0, None)[None, :]
               for Ym, r in zip(Y, pick)]
        a = allocate(Q, N, aim, "strict", time_limit_s)
        if a.X is None:
            continue
        teams.append((Q, N))
        Xs.append(a.X)
        intended.append(pick)
    return teams, Xs, intended


def learned_strategies(demos: Demonstrations, **kwargs) -> tuple[list[np.ndarray], dict]:
    """Our strategies from the demonstrations (the automatic criterion unless told)."""
    learner = StrategyLearner(**kwargs).fit(demos.records(), demos.traits, demos.tasks)
    return learner.strategies_.requirements(), dict(learner.n_strategies_)


def progress() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), transient=True)


def run_methods(methods: Sequence[str], teams: Sequence[tuple[np.ndarray, np.ndarray]],
                tasks: Sequence[str], reference: list[np.ndarray], strategies: list[np.ndarray],
                demonstrated: list[np.ndarray], rng: np.random.Generator,
                time_limit_s: float, bc: B.BehaviouralCloning | None = None,
                judge: Callable[[np.ndarray, np.ndarray, np.ndarray], list[bool]] | None = None,
                label: str = "") -> list[Row]:
    """Every method on every team; rows scored against the reference strategies.

    `judge(X, Q, N)` gives each task's success where the experiment has an outcome model.
    """
    M = len(tasks)
    calls: dict[str, Callable] = {
        "ours": lambda Q, N: B.ours(Q, N, strategies, time_limit_s),
        "NH": lambda Q, N: B.no_heterogeneity(Q, N, demonstrated, time_limit_s),
        "NC": lambda Q, N: B.no_context(Q, N, strategies, rng, time_limit_s),
        "NA": lambda Q, N: B.no_abstraction(Q, N, demonstrated, time_limit_s),
        "RA": lambda Q, N: B.random_allocation(N, M, rng),
        "BC": lambda Q, N: bc.predict(Q, N),
    }
    rows: list[Row] = []
    with progress() as bar:
        job = bar.add_task(f"{label} methods × teams", total=len(methods) * len(teams))
        for method in methods:
            # memory is traced on a rerun of the first teams only: tracing slows Python down
            # several times, so the timed runs are untraced
            call = calls[method]
            peak = max(measured(lambda Q=Q, N=N, call=call: call(Q, N))[1]
                       for Q, N in teams[:MEMORY_TEAMS])
            for j, (Q, N) in enumerate(teams):
                out = call(Q, N)
                success = judge(out.X, Q, N) if judge is not None else None
                rows += rows_for(j, method, tasks, out, peak, Q, N, reference, success)
                bar.advance(job)
    return rows
