"""The paper's experiments, one command each: `coalition-fleet experiment NAME --out DIR`.

Each writes rows.csv, summary.json, summary.md and PNG plots into its output directory;
under several seeds, one such directory per seed and a summary across them (`seeds`).
"""

from __future__ import annotations

from importlib import import_module
from pathlib import Path

EXPERIMENTS = ("numerical", "grid", "starcraft", "robotarium")


def run(name: str, out: Path, seed: int = 0, quick: bool = False) -> dict:
    """Run one experiment and return its summary."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; choose one of {', '.join(EXPERIMENTS)}")
    return import_module(f".{name}", __name__).run(Path(out), seed=seed, quick=quick)


def run_many(name: str, out: Path, seeds: int, first_seed: int = 0,
             quick: bool = False) -> dict:
    """Run one experiment under `seeds` seeds from `first_seed` (seeds.run_seeds); one seed
    writes into `out` itself, as `run` does.  Returns the summary across seeds (or the
    single run's summary)."""
    if seeds == 1:
        return run(name, out, first_seed, quick)
    from coalition_fleet.paper.experiments.seeds import run_seeds

    return run_seeds(lambda d, s: run(name, d, s, quick), name, Path(out),
                     range(first_seed, first_seed + seeds))
