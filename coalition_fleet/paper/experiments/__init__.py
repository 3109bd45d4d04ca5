"""The paper's experiments, one command each: `coalition-fleet experiment NAME --out DIR`.

Each writes rows.csv, summary.json, summary.md and PNG plots into its output directory.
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
