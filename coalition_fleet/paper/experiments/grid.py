"""The appendix's "Additional numerical analysis": 20 datasets, species in {2, 4, 6, 8, 10} ×
tasks in {2, 3, 4, 5}, each built like the numerical experiment (3 traits, 3 strategies per
task from a 3-component mixture), with RA, NH, NC and ours."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coalition_fleet.paper.experiments import report
from coalition_fleet.paper.experiments.numerical import run_dataset

METHODS = ("ours", "NH", "NC", "RA")
SPECIES = (2, 4, 6, 8, 10)
TASKS = (2, 3, 4, 5)


def run(out: Path, seed: int = 0, quick: bool = False, regime: str = "paper") -> dict:
    species, tasks = ((2, 4), (2, 3)) if quick else (SPECIES, TASKS)
    sizes = (dict(n_demos=24, n_teams=4, node_limit=500) if quick
             else dict(n_demos=60, n_teams=12, node_limit=2000))
    datasets = {}
    all_rows = []
    for S in species:
        for M in tasks:
            rng = np.random.default_rng([seed, 2, S, M])
            name = f"S{S}_M{M}"
            rows, summary = run_dataset(rng, out / name, f"grid {name}", METHODS, S=S, M=M,
                                        regime=regime, meta={"seed": seed, "quick": quick},
                                        **sizes)
            datasets[name] = summary
            all_rows += [report.Row(**{**r.__dict__, "team": 1000 * len(datasets) + r.team})
                         for r in rows]
    summary = report.write(out, "grid (all datasets pooled)", all_rows, METHODS,
                           {"datasets": len(datasets), "seed": seed, "quick": quick,
                            "regime": regime, **sizes})
    summary["datasets"] = {k: {m: {key: v[key]["median"] for key in report.METRICS}
                               for m, v in s["methods"].items() if v.get("teams")}
                           for k, s in datasets.items()}
    report.save_json(out, summary)
    lines = ["", "## Per dataset: median E_min / E_exact / RU (%)", "",
             "| dataset | " + " | ".join(METHODS) + " |", "|" + "---|" * (1 + len(METHODS))]
    for k, per in summary["datasets"].items():
        lines.append(f"| {k} | " + " | ".join(
            " / ".join(f"{per[m][key]:.1f}" for key in report.METRICS) if m in per else "—"
            for m in METHODS) + " |")
    with open(out / "summary.md", "a") as f:
        f.write("\n".join(lines) + "\n")
    return summary
