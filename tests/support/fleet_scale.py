"""The five fleet-scale teams of tests/data/fleet-scale (copied from ../shared/instances, so a
clean clone has them) and Gurobi 14's best objective on each in 60 s (`optima.json`)."""

from __future__ import annotations

import json
from pathlib import Path

DIR = Path(__file__).resolve().parents[1] / "data" / "fleet-scale"


def teams() -> list[dict]:
    """Per team: `file` (its path), `mode` (strict or relaxed), `objective` (Gurobi's best in
    60 s), `proven` (whether Gurobi proved it optimal) and `doc` (the problem document)."""
    rows = json.loads((DIR / "optima.json").read_text())
    return [{"file": DIR / r["file"], "mode": r["mode"], "objective": r["objective"],
             "proven": r["gurobi_60s"] == "proven optimal",
             "doc": json.loads((DIR / r["file"]).read_text())} for r in rows]
