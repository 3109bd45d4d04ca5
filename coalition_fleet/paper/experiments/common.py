"""Pieces the experiments share: expert demonstrations, and running the methods on teams."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from coalition_fleet.allocation.model import Demonstration, Team
from coalition_fleet.allocation.solver import allocate
from coalition_fleet.learning.learn import StrategyLearner
from coalition_fleet.paper import baselines as B
from coalition_fleet.paper.experiments import engine
from coalition_fleet.paper.experiments.report import Row, measured, rows_for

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
                          max_tries: int = 50, node_limit: int = 200
                          ) -> tuple[list, list, list]:
    """n successful expert assignments: for each team the expert picks one true strategy per
    task, aims at it with a relative error of `noise` per trait (experts are not exact), and
    solves the strict program (its best assignment within `node_limit` nodes: experts are
    good, not provably optimal, and the same seed gives the same experts on any machine);
    teams that cannot meet the aim are redrawn (demonstrations are past successes)."""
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
        a = allocate(Q, N, aim, "strict", None, node_limit)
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


@dataclass
class Context:
    """What the methods know besides the target team (picklable, for worker processes)."""

    n_tasks: int
    strategies: list[np.ndarray]  # learned (or given) strategies per task
    demonstrated: list[np.ndarray]  # every demonstration's traits per task
    node_limit: int
    bc: B.BehaviouralCloning | None = None


def call_method(method: str, Q, N, ctx: Context, seed: int) -> B.Outcome:
    """One method on one team; random methods draw from their own seeded generator, so
    results do not depend on which process ran them or in what order."""
    rng = np.random.default_rng(seed)
    if method == "ours":
        return B.ours(Q, N, ctx.strategies, ctx.node_limit)
    if method == "NH":
        return B.no_heterogeneity(Q, N, ctx.demonstrated, ctx.node_limit)
    if method == "NC":
        return B.no_context(Q, N, ctx.strategies, rng, ctx.node_limit)
    if method == "NA":
        return B.no_abstraction(Q, N, ctx.demonstrated, ctx.node_limit)
    if method == "RA":
        return B.random_allocation(N, ctx.n_tasks, rng)
    if method == "BC":
        if ctx.bc is None:
            raise ValueError("BC needs a fitted model")
        return ctx.bc.predict(Q, N)
    raise ValueError(f"unknown method {method!r}")


def canonical(out: B.Outcome) -> B.Outcome:
    """The outcome with its tasks' coalitions in lexicographic order of their counts (and
    what the method pursued per task reordered alike): for tasks that are copies of one."""
    order = np.lexsort(out.X.T[::-1])
    return replace(out, X=out.X[order],
                   strategy=None if out.strategy is None else out.strategy[order],
                   requirements=None if out.requirements is None else
                   [out.requirements[i] for i in order])


def _job(args) -> tuple[B.Outcome, float | None]:
    """One (method, team) call where the engine runs it; for the first `MEMORY_TEAMS` teams
    also its peak Python heap, from a rerun under tracemalloc (tracing slows Python several
    times, so the timed run is untraced).  The rerun happens beside the others, in the pool;
    in the main process after the pool it ran serially, one core idle (quick grid 17.3-18.5 s
    then, 15.4-15.9 s now)."""
    *call, traced = args
    out = call_method(*call)
    return out, (measured(lambda: call_method(*call))[1] if traced else None)


def run_methods(methods: Sequence[str], teams: Sequence[tuple[np.ndarray, np.ndarray]],
                tasks: Sequence[str], reference: list[np.ndarray], strategies: list[np.ndarray],
                demonstrated: list[np.ndarray], rng: np.random.Generator,
                node_limit: int, bc: B.BehaviouralCloning | None = None,
                judge: Callable[[np.ndarray, np.ndarray, np.ndarray, int], list[bool]] | None
                = None,
                judge_all: Callable[[list[tuple[np.ndarray, int]]], list[list[bool]]]
                | None = None,
                interchangeable: bool = False, label: str = "") -> list[Row]:
    """Every method on every team; rows scored against the reference strategies, and
    against `strategies` (the learned ones, the paper's reference).

    The (method, team) calls run where `engine` says (a process per CPU by default, a Dask
    cluster if given), each timed where it runs; `judge(X, Q, N, j)` gives each task's success
    where the experiment has an outcome model (or `judge_all`, given every (X, j) at once,
    for a simulator that runs them as one batch), and peak memory is traced in this process
    on the first teams.

    `interchangeable`: the tasks are copies of one task (StarCraft's battles), so which copy
    a coalition goes to is arbitrary, and an exact solver may break that tie either way on
    two runs (its bounds can differ in their last bits).  Each outcome's coalitions are then
    put in one canonical order (`canonical`) before they are judged and scored, so the copy
    a coalition meets, and the rows, are a function of the coalitions alone.
    """
    ctx = Context(len(tasks), strategies, demonstrated, node_limit, bc)
    seeds = {(m, j): int(rng.integers(2**63)) for m in methods for j in range(len(teams))}
    keys = [(m, j) for m in methods for j in range(len(teams))]
    jobs = [(m, *teams[j], ctx, seeds[m, j], j < MEMORY_TEAMS) for m, j in keys]
    rows: list[Row] = []
    with progress() as bar:
        task = bar.add_task(f"{label} methods × teams", total=len(jobs))
        done = list(engine.map_ordered(_job, jobs, lambda: bar.advance(task)))
    outcomes = [out for out, _ in done]
    if interchangeable:
        outcomes = [canonical(out) for out in outcomes]
    # memory is traced on a rerun of the first teams only (`_job`)
    peaks = {m: max(p for (k, _), (_, p) in zip(keys, done) if k == m and p is not None)
             for m in methods}
    batch = judge_all([(out.X, j) for (_, j), out in zip(keys, outcomes)]) \
        if judge_all is not None else None
    for c, ((m, j), out) in enumerate(zip(keys, outcomes)):
        Q, N = teams[j]
        success = judge(out.X, Q, N, j) if judge is not None else \
            (batch[c] if batch is not None else None)
        rows += rows_for(j, m, tasks, out, peaks[m], Q, N, reference, strategies, success)
    return rows
