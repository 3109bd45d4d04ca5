"""The paper's experiments, one command each: `coalition-fleet experiment NAME --out DIR`.

Each writes rows.csv, summary.json, summary.md and PNG plots into its output directory;
under several seeds, one such directory per seed and a summary across them (`seeds`).
"""

from __future__ import annotations

from importlib import import_module
from pathlib import Path

EXPERIMENTS = ("numerical", "grid", "starcraft", "robotarium")


REGIME_OF = ("numerical", "grid")  # the experiments whose world is drawn (numerical.Regime)


def run(name: str, out: Path, seed: int = 0, quick: bool = False,
        regime: str | None = None) -> dict:
    """Run one experiment and return its summary (`regime`: numerical.REGIMES' names)."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; choose one of {', '.join(EXPERIMENTS)}")
    kw = {}
    if regime is not None:
        from coalition_fleet.paper.experiments.numerical import REGIMES

        if name not in REGIME_OF or regime not in REGIMES:
            raise ValueError(f"regime {regime!r}: one of {', '.join(REGIMES)}, for "
                             f"{' and '.join(REGIME_OF)} only")
        kw["regime"] = regime
    return import_module(f".{name}", __name__).run(Path(out), seed=seed, quick=quick, **kw)


def run_many(name: str, out: Path, seeds: int, first_seed: int = 0,
             quick: bool = False, regime: str | None = None, resume: bool = False) -> dict:
    """Run one experiment under `seeds` seeds from `first_seed` (seeds.run_seeds); one seed
    writes into `out` itself, as `run` does.  Returns the summary across seeds (or the
    single run's summary).  `resume`: seeds already finished in `out` by the same command
    are read back, not rerun (seeds.run_seeds)."""
    if seeds == 1:
        return run(name, out, first_seed, quick, regime)
    from coalition_fleet.paper.experiments.seeds import run_seeds

    params = {"experiment": name, "quick": quick, "regime": regime}
    return run_seeds(lambda d, s: run(name, d, s, quick, regime), name, Path(out),
                     range(first_seed, first_seed + seeds), params, resume)
