"""The paper's "Evaluation on Robotarium": the emergency-response mission (move debris, search
an urban area, retrieve from a narrow passage) with the strategies of its table, the test
team of 5 ground, 4 aerial, 3 miniature ground and 1 miniature aerial robots, 100 trials per
method.  A coalition succeeds when its robots do the task in a simulated arena
(`arena.py`: unicycle robots of the Robotarium's scale, speed and sensing drawn per trial);
until 2026-12-18 success was a trait check against the table, so the trials were 100
repeats of one question.  BC is left out, as in the paper (it cannot respect the team's
counts)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coalition_fleet.allocation.documents import parse_demonstrations
from coalition_fleet.paper.experiments import arena, report
from coalition_fleet.paper.experiments.common import run_methods
from coalition_fleet.paper.scenarios import load

METHODS = ("ours", "NH", "NC", "NA", "RA")
CONTINUOUS = {"coverage_m2", "payload_lb"}  # traits that vary from robot to robot
# The robots each strategy of the paper's table names (species -> count), by task.
COALITIONS = {
    "move_debris": [{"aerial": 5}, {"ground": 5}],
    "search_urban": [{"ground": 4}, {"aerial": 4}],
    "retrieve_narrow": [{"mini_ground": 3}, {"mini_aerial": 6}],
}


def demonstrations(n: int, rng: np.random.Generator) -> dict:
    """A demonstrations document: n expert coalitions for random teams of the four species.

    Robots' coverage and payload differ from the nominal ones by up to ±5 % (batteries,
    sensors); for every task, in random order, the expert picks one of the paper's strategies
    that the team can still staff and sends the robots it names.
    """
    mission = load("robotarium")
    species = mission["species"]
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
                          for name, v in zip(mission["traits"], s["traits"])]
                team.append({"name": s["name"], "count": counts[s["name"]], "traits": traits})
            demos.append({"species": team, "assignment": assignment})
    return {"traits": mission["traits"], "tasks": list(COALITIONS), "demonstrations": demos}


def run(out: Path, seed: int = 0, quick: bool = False) -> dict:
    rng = np.random.default_rng([seed, 4])
    mission = load("robotarium")
    Q = np.array([s["traits"] for s in mission["species"]], float)
    N = np.array([s["count"] for s in mission["species"]], np.int64)
    tasks = [t["name"] for t in mission["tasks"]]
    table = [np.array(t["strategies"], float) for t in mission["tasks"]]
    traits, demo_tasks, demos = parse_demonstrations(demonstrations(24, rng))
    assert list(demo_tasks) == tasks and list(traits) == mission["traits"]
    demonstrated = [np.array([d.aggregated_traits()[m] for d in demos]) for m in range(len(tasks))]
    runs = 10 if quick else 100

    names = [s["name"] for s in mission["species"]]
    traits = {s["name"]: dict(zip(mission["traits"], s["traits"])) for s in mission["species"]}
    trial_seed = int(rng.integers(2**63))  # trial j of every method: the same robots

    def judge(X, Q_, N_, j):
        return arena.trial(X, names, traits, tasks, seed=trial_seed + j)

    rows = run_methods(METHODS, [(Q, N)] * runs, tasks, table, table, demonstrated, rng,
                       node_limit=20_000, judge=judge, label="robotarium")
    meta = {"runs_per_method": runs, "team": dict(zip([s["name"] for s in mission["species"]],
                                                      N.tolist())),
            "demonstrations": len(demos), "seed": seed, "quick": quick,
            "success": "simulated execution in the arena (arena.py), per trial",
            "arena": {"deadline_s": arena.DEADLINE_S, "sweep_s": arena.SWEEP_S,
                      "speed_spread": arena.SPEED_SPREAD,
                      "sensing_spread": arena.SENSING_SPREAD}}
    summary = report.write(out, "robotarium", rows, METHODS, meta)
    per_task = {m: {t: 100.0 * np.mean([r.success for r in rows if r.method == m and r.task == t])
                    for t in tasks} for m in METHODS}
    summary["sr_per_task"] = per_task
    lines = ["", "## Success rate per task (%)", "", "| method | " + " | ".join(tasks) + " |",
             "|" + "---|" * (1 + len(tasks))]
    lines += [f"| {m} | " + " | ".join(f"{per_task[m][t]:.1f}" for t in tasks) + " |"
              for m in METHODS]
    with open(out / "summary.md", "a") as f:
        f.write("\n".join(lines) + "\n")
    report.save_json(out, summary)
    return summary
