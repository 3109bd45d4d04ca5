"""The paper's "Numerical analyses": 4 species, 3 traits, 3 tasks, 3 strategies per task
(means of a 3-component Gaussian mixture), 6–33 robots per species, 240 expert
demonstrations, 60 unseen target teams from under- to over-resourced; all six methods."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coalition_fleet.allocation.solver import allocate
from coalition_fleet.paper.baselines import BehaviouralCloning
from coalition_fleet.paper.experiments import report
from coalition_fleet.paper.experiments.common import (
    Demonstrations,
    expert_demonstrations,
    learned_strategies,
    run_methods,
)
from coalition_fleet.paper.instances import mixture_strategies, species_traits

METHODS = ("ours", "NH", "NC", "NA", "RA", "BC")


def design(rng: np.random.Generator, S: int = 4, U: int = 3, M: int = 3, P: int = 3,
           n_min: int = 6, n_max: int = 33):
    """Base traits, the true strategies, and a team generator around the base."""
    base = species_traits(rng, S, U)
    Y = mixture_strategies(rng, base, M, P, (n_min + n_max) / 2)

    def draw_team():
        Q = np.round(np.clip(base * rng.uniform(0.7, 1.3, size=base.shape), 0, None), 2)
        return Q, rng.integers(n_min, n_max + 1, size=S)

    return base, Y, draw_team


def run_dataset(rng: np.random.Generator, out: Path | None, name: str, methods, *,
                S=4, U=3, M=3, P=3, n_demos=240, n_teams=60, node_limit=2000,
                meta: dict | None = None) -> tuple[list, dict]:
    """One dataset: demonstrations, learning, every method on the target teams."""
    base, Y, draw_team = design(rng, S, U, M, P)
    species = tuple(f"species_{s}" for s in range(S))
    traits = tuple(f"trait_{u}" for u in range(U))
    tasks = tuple(f"task_{m}" for m in range(M))
    teams, Xs, intended = expert_demonstrations(rng, draw_team, Y, n_demos)
    demos = Demonstrations(species, traits, tasks, teams, Xs, intended)
    strategies, k = learned_strategies(demos)
    targets = [draw_team() for _ in range(n_teams)]
    under = sum(allocate(Q, N, Y, "strict", None, node_limit).X is None for Q, N in targets)
    bc = None
    if "BC" in methods:
        bc = BehaviouralCloning(random_state=int(rng.integers(2**31))).fit(teams, Xs)
    rows = run_methods(methods, targets, tasks, Y, strategies, demos.demonstrated(), rng,
                       node_limit, bc=bc, label=name)
    info = {"species": S, "traits": U, "tasks": M, "strategies_per_task": P,
            "demonstrations": n_demos, "target_teams": n_teams,
            "under_resourced_teams": int(under), "node_limit": node_limit,
            "learned_strategies": k, **(meta or {})}
    summary = report.write(out, name, rows, methods, info) if out is not None else {}
    return rows, summary


def run(out: Path, seed: int = 0, quick: bool = False) -> dict:
    rng = np.random.default_rng([seed, 1])
    # 2 s: with less, a loaded machine can cut the strict solve short, and auto mode relaxes
    sizes = dict(n_demos=30, n_teams=5, node_limit=2000) if quick else {}
    _, summary = run_dataset(rng, out, "numerical", METHODS, meta={"seed": seed,
                                                                   "quick": quick}, **sizes)
    return summary
