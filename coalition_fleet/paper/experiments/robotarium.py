"""The paper's "Evaluation on Robotarium": the emergency-response mission (move debris, search
an urban area, retrieve from a narrow passage), the test team of 5 ground, 4 aerial, 3
miniature ground and 1 miniature aerial robots, 100 trials per method.

- **Ours and NC learn their strategies from each seed's 24 demonstrations**, as in the
  paper; NH and NA use the demonstrations directly.  The paper's strategy table is the
  reference every method is scored against (E_min, E_exact, the capability check), never
  an allocator's input: handing it to ours made the reference, the input and the
  simulator's own debris rule one thing (issue 38).
- A coalition succeeds when its robots do the task in a simulated arena (`arena.py`:
  unicycle robots of the Robotarium's scale, speed and sensing drawn per trial).  What
  varies between trials is the execution, not the team, so a deterministic method sends
  one allocation to all its trials: its errors are one value repeated, and no test is made
  on them (`distinct_allocations` says how many each method had).  Success is compared
  paired by trial: it measures one allocation against another under execution noise.
- The capability check (the coalition meets a strategy of the paper's table) is set
  beside the simulation, with why they disagree (`arena.task_outcome`: late or short).

BC is left out, as in the paper (it cannot respect the team's counts)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coalition_fleet.allocation.documents import parse_demonstrations
from coalition_fleet.learning.learn import StrategyLearner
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
    learner = StrategyLearner().fit(demos, traits, tasks)
    learned = learner.strategies_.requirements()
    runs = 10 if quick else 100

    names = [s["name"] for s in mission["species"]]
    traits = {s["name"]: dict(zip(mission["traits"], s["traits"])) for s in mission["species"]}
    trial_seed = int(rng.integers(2**63))  # trial j of every method: the same robots
    judged: list[tuple[tuple[int, ...], list[str]]] = []  # per (method, trial), in call order

    def judge(X, Q_, N_, j):
        got = arena.outcomes(X, names, traits, tasks, seed=trial_seed + j)
        judged.append((tuple(int(v) for v in np.asarray(X).ravel()), got))
        return [o == arena.DONE for o in got]

    rows = run_methods(METHODS, [(Q, N)] * runs, tasks, table, learned, demonstrated, rng,
                       node_limit=20_000, judge=judge, label="robotarium")
    # run_methods judges (method, trial) in the order of METHODS × trials
    allocation = {m: [judged[i * runs + j][0] for j in range(runs)]
                  for i, m in enumerate(METHODS)}
    outcome = {(m, j, t): judged[i * runs + j][1][k] for i, m in enumerate(METHODS)
               for j in range(runs) for k, t in enumerate(tasks)}
    distinct = {m: sorted(set(a)) for m, a in allocation.items()}
    meta = {"runs_per_method": runs, "team": dict(zip([s["name"] for s in mission["species"]],
                                                      N.tolist())),
            "demonstrations": len(demos), "seed": seed, "quick": quick,
            "strategies": "ours and NC: learned from this seed's demonstrations; the "
                          "paper's table is the reference only",
            "learned_strategies": dict(learner.n_strategies_),
            "learned": {t: np.round(y, 2).tolist() for t, y in zip(tasks, learned)},
            "recovery": [{"planted": len(T), "learned": len(L),
                          "relative_distance": [round(float(
                              np.linalg.norm(L - y, axis=1).min() / np.linalg.norm(y)), 4)
                              for y in T]} for T, L in zip(table, learned)],
            "errors_tested": all(len(d) > 1 for d in distinct.values()),
            "distinct_allocations": {m: len(d) for m, d in distinct.items()},
            "allocations": {m: [list(a) for a in d] for m, d in distinct.items()
                            if len(d) <= 3},
            "success": "simulated execution in the arena (arena.py), per trial",
            "arena": {"deadline_s": arena.DEADLINE_S, "sweep_s": arena.SWEEP_S,
                      "speed_spread": arena.SPEED_SPREAD,
                      "sensing_spread": arena.SENSING_SPREAD}}
    meta["check_against_simulation"] = agreement(rows, outcome)
    summary = report.write(out, "robotarium", rows, METHODS, meta)
    per_task = {m: {t: 100.0 * np.mean([r.success for r in rows if r.method == m and r.task == t])
                    for t in tasks} for m in METHODS}
    summary["sr_per_task"] = per_task
    lines = ["", "## Success rate per task (%)", "", "| method | " + " | ".join(tasks) + " |",
             "|" + "---|" * (1 + len(tasks))]
    lines += [f"| {m} | " + " | ".join(f"{per_task[m][t]:.1f}" for t in tasks) + " |"
              for m in METHODS]
    lines += ["", "## Allocations", "",
              "Distinct allocations over the trials (task × species counts, tasks "
              f"{', '.join(tasks)}; species {', '.join(names)}): "
              + ", ".join(f"{m} {len(d)}" for m, d in distinct.items()) + ".", "",
              f"Learned from the demonstrations: {dict(learner.n_strategies_)} strategies.",
              "", "## The capability check against the simulation", "",
              "A (trial, task) row is *met* when its coalition meets a strategy of the "
              "paper's table, *done* when the simulation does the task in time; where they "
              "disagree, the simulation's outcome says why (late: the coalition has what "
              "the work needs but does not finish before the deadline; short: it lacks it).",
              "", "| | rows | agree | met, not done (late / short) | done, not met |",
              "|---|---|---|---|---|"]
    for key, c in meta["check_against_simulation"].items():
        lines.append(f"| {key} | {c['rows']} | {c['agree']} | {c['met_not_done']} "
                     f"({c['late']} / {c['short']}) | {c['done_not_met']} |")
    with open(out / "summary.md", "a") as f:
        f.write("\n".join(lines) + "\n")
    report.save_json(out, summary)
    return summary


def agreement(rows, outcome: dict) -> dict:
    """How often the capability check (`met`, against the paper's table) and the simulation
    (`success`) agree, over every row and per task, and the simulation's outcome where a
    coalition met the table but failed (late or short)."""
    def count(rs) -> dict:
        met_fail = [r for r in rs if r.met and not r.success]
        return {"rows": len(rs), "agree": sum(r.met == r.success for r in rs),
                "met_not_done": len(met_fail),
                "late": sum(outcome[r.method, r.team, r.task] == arena.LATE for r in met_fail),
                "short": sum(outcome[r.method, r.team, r.task] == arena.SHORT for r in met_fail),
                "done_not_met": sum(r.success and not r.met for r in rs)}
    out = {"all": count(rows)}
    for t in dict.fromkeys(r.task for r in rows):
        out[t] = count([r for r in rows if r.task == t])
    return out
