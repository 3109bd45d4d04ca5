"""The paper's experiments, one command each: `coalition-fleet experiment NAME --out DIR`.

Each writes rows.csv, summary.json, summary.md and PNG plots into its output directory;
under several seeds, one such directory per seed and a summary across them (`seeds`).
"""

from __future__ import annotations

from importlib import import_module
from pathlib import Path

EXPERIMENTS = ("numerical", "grid", "starcraft", "robotarium")


# the experiments whose world can be drawn otherwise, and their regimes' names: the
# numerical world (numerical.REGIMES) and StarCraft's team sizes (starcraft.SIZES)
REGIMES_OF = {"numerical": ("paper", "audit"), "grid": ("paper", "audit"),
              "starcraft": ("paper", "double", "large")}
REGIME_OF = tuple(REGIMES_OF)
REGIMES = tuple(dict.fromkeys(r for rs in REGIMES_OF.values() for r in rs))


def run(name: str, out: Path, seed: int = 0, quick: bool = False,
        regime: str | None = None) -> dict:
    """Run one experiment and return its summary (`regime`: one of REGIMES_OF[name])."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; choose one of {', '.join(EXPERIMENTS)}")
    kw = {}
    if regime is not None:
        if regime not in REGIMES_OF.get(name, ()):
            raise ValueError(f"regime {regime!r}: " + "; ".join(
                f"{', '.join(rs)} for {n}" for n, rs in REGIMES_OF.items()))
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
