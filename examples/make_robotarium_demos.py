"""Write robotarium-demos.json: expert coalitions for the paper's emergency-response mission.

Each demonstration is a team of the four Robotarium species in random numbers whose robots'
coverage and payload differ from the nominal ones by up to ±5 % (batteries, sensors); for
every task the expert picks one of the paper's strategies that the team can still staff and
sends the robots it names.
Run: python examples/make_robotarium_demos.py [--n 24] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
MISSION = json.loads((HERE / "robotarium.json").read_text())
CONTINUOUS = {"coverage_m2", "payload_lb"}
# The robots each strategy of the paper's table names (species -> count), by task.
COALITIONS = {
    "move_debris": [{"aerial": 5}, {"ground": 5}],
    "search_urban": [{"ground": 4}, {"aerial": 4}],
    "retrieve_narrow": [{"mini_ground": 3}, {"mini_aerial": 6}],
}


def demonstrations(n: int, rng: np.random.Generator) -> dict:
    species = MISSION["species"]
    demos = []
    while len(demos) < n:
        counts = {s["name"]: int(rng.integers(2, 12)) for s in species}
        free = dict(counts)
        assignment = {}
        for task in rng.permutation(list(COALITIONS)):
            options = [c for c in COALITIONS[task] if all(free[s] >= k for s, k in c.items())]
            if not options:
                continue
            chosen = dict(options[rng.integers(len(options))])
            for s, k in chosen.items():
                free[s] -= k
            assignment[str(task)] = chosen
        if assignment:
            team = []
            for s in species:
                traits = [round(v * rng.uniform(0.95, 1.05), 3) if name in CONTINUOUS else v
                          for name, v in zip(MISSION["traits"], s["traits"])]
                team.append({"name": s["name"], "count": counts[s["name"]], "traits": traits})
            demos.append({"species": team, "assignment": assignment})
    return {"traits": MISSION["traits"], "tasks": list(COALITIONS), "demonstrations": demos}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=24)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=HERE / "robotarium-demos.json")
    a = p.parse_args()
    a.out.write_text(json.dumps(demonstrations(a.n, np.random.default_rng(a.seed)), indent=1)
                     + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
