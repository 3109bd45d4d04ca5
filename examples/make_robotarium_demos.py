"""Write robotarium-demos.json: expert coalitions for the paper's emergency-response mission.

The generator is `coalition_fleet.paper.experiments.robotarium.demonstrations` (the robotarium
experiment draws its demonstrations the same way).
Run: python examples/make_robotarium_demos.py [--n 24] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from coalition_fleet.paper.experiments.robotarium import demonstrations

HERE = Path(__file__).resolve().parent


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
