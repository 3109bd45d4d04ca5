"""Write the bundled demonstration logs (MCAP) that `demo` and `learn LOG.mcap` read.

- coalition_fleet/paper/scenarios/robotarium-demos.mcap: the 24 Robotarium demonstrations
  (the generator of `coalition_fleet.paper.experiments.robotarium`, seed 0).
- coalition_fleet/paper/scenarios/starcraft-demos.mcap: the paper's nine StarCraft
  demonstrations (`coalition_fleet.paper.experiments.starcraft.PAPER_COALITIONS`, means =
  the paper's inferred strategies; the experiment itself searches its own in the simulator).

Each is a `demonstration/1` message on `coalition/<fleet>/operator/demonstration`, as an
operator's `coalition-fleet operator demonstrate` would have logged it.
Run: python examples/make_demo_logs.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coalition_fleet.logs.recorder import McapLog
from coalition_fleet.paper.experiments import starcraft
from coalition_fleet.paper.experiments.robotarium import demonstrations
from coalition_fleet.paper.scenarios import load
from coalition_fleet.protocol import Keys

OUT = Path(__file__).resolve().parents[1] / "coalition_fleet" / "paper" / "scenarios"
T0 = 1_765_000_000_000_000_000  # fixed log times, so the files are reproducible


def write(path: Path, fleet: str, doc: dict) -> None:
    key = Keys(fleet).operator("demonstration")
    log = McapLog(path, {"fleet": {"name": fleet, "source": "examples/make_demo_logs.py"}})
    for i, d in enumerate(doc["demonstrations"]):
        log.write(key, "demonstration/1", {"schema": "demonstration/1", "traits": doc["traits"],
                                           "tasks": doc["tasks"], "species": d["species"],
                                           "assignment": d["assignment"],
                                           "source": "operator"}, T0 + i * 10**9)
    log.close()
    print(f"wrote {path} ({len(doc['demonstrations'])} demonstrations)")


def starcraft_document() -> dict:
    sc = load("starcraft")
    names = list(sc["species"])
    raw = np.array([sc["species"][s] for s in names], float)
    idx = [names.index(s) for s in starcraft.DEMO_SPECIES]
    Q = starcraft.model_traits(raw[idx])
    traits = [f"{t}_per_s" if t == "cooldown_s" else ("fast" if t == "speed" else t)
              for t in sc["traits"]]
    demos = []
    for coalition in starcraft.PAPER_COALITIONS:
        species = [{"name": s, "count": max(coalition.get(s, 0), 1),
                    "traits": [float(v) for v in Q[k]]}
                   for k, s in enumerate(starcraft.DEMO_SPECIES)]
        demos.append({"species": species, "assignment": {"battle": dict(coalition)}})
    return {"traits": traits, "tasks": ["battle"], "demonstrations": demos}


def main() -> None:
    write(OUT / "robotarium-demos.mcap", "robotarium",
          demonstrations(24, np.random.default_rng(0)))
    write(OUT / "starcraft-demos.mcap", "starcraft", starcraft_document())


if __name__ == "__main__":
    main()
