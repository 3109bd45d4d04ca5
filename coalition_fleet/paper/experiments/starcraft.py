"""The paper's "Evaluation on StarCraft II", with battles decided by `combat.py` (a model).

Species traits are the paper's table (Zealot, Stalker, Marine, Marauder, Roach) with the
cooldown inverted (attacks per second add up over a coalition) and speed thresholded at 4 to
a binary trait.  Nine demonstrations of three strategies for a battle against 10 Stalkers
and 15 Zealots are built so that their means are the paper's inferred-strategies table:
15 Stalkers with 13–14 Zealots; 44–45 Marines; 20–22 Zealots with 9 Marauders.  Ten target
teams each hold three to five of the five species, so Roach, never demonstrated, appears in
some.  Four concurrent battles share those strategies.  BC is left out, as in the paper (its
input cannot change species).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from coalition_fleet.paper.experiments import report
from coalition_fleet.paper.experiments.combat import Army, fight
from coalition_fleet.paper.experiments.common import Demonstrations, learned_strategies, run_methods
from coalition_fleet.paper.scenarios import load

METHODS = ("ours", "NH", "NC", "NA", "RA")
DEMO_SPECIES = ("zealot", "stalker", "marine", "marauder")
# The nine demonstrated coalitions, three per strategy (species -> count).
DEMONSTRATED = (
    [{"stalker": 15, "zealot": z} for z in (13, 14, 14)]
    + [{"marine": n} for n in (44, 45, 45)]
    + [{"zealot": z, "marauder": 9} for z in (20, 21, 22)]
)
BATTLES = 4


def model_traits(raw: np.ndarray) -> np.ndarray:
    """The paper's transform: cooldown inverted, speed thresholded at 4 (raw is species×11)."""
    t = np.array(raw, float)
    t[:, 7] = 1.0 / t[:, 7]
    t[:, 8] = (t[:, 8] > 4).astype(float)
    return t


def run(out: Path, seed: int = 0, quick: bool = False) -> dict:
    rng = np.random.default_rng([seed, 3])
    sc = load("starcraft")
    names = list(sc["species"])
    raw = np.array([sc["species"][s] for s in names], float)
    traits = tuple(f"{t}_per_s" if t == "cooldown_s" else ("fast" if t == "speed" else t)
                   for t in sc["traits"])
    enemy_counts = np.array([sc["enemy"].get(s, 0) for s in names])
    enemy = Army(enemy_counts, raw)
    table = np.array(sc["inferred_strategies"]["strategies"], float)

    # demonstrations: the expert's team holds the coalition plus a few spare units
    idx = [names.index(s) for s in DEMO_SPECIES]
    Qd = model_traits(raw[idx])
    teams, Xs = [], []
    for coalition in DEMONSTRATED:
        x = np.array([coalition.get(s, 0) for s in DEMO_SPECIES], np.int64)
        teams.append((Qd, x + rng.integers(0, 6, size=len(x))))
        Xs.append(x[None, :])
    demos = Demonstrations(DEMO_SPECIES, traits, ("battle",), teams, Xs, [])
    learned, k = learned_strategies(demos)
    demo_wins = [fight(Army(np.array([c.get(s, 0) for s in names]), raw), enemy).won
                 for c in DEMONSTRATED]

    tasks = [f"battle_{b + 1}" for b in range(BATTLES)]
    strategies = learned * BATTLES
    demonstrated = demos.demonstrated() * BATTLES
    reference = [table] * BATTLES
    n_teams = 4 if quick else 10
    targets, members = [], []
    for _ in range(n_teams):
        present = np.sort(rng.choice(len(names), size=int(rng.integers(3, 6)), replace=False))
        members.append(present)
        targets.append((model_traits(raw[present]),
                        rng.integers(10, 51, size=len(present)).astype(np.int64)))
    member_of = {id(Q): present for (Q, _), present in zip(targets, members)}

    def judge(X, Q, N, _team):
        present = member_of[id(Q)]
        wins = []
        for m in range(len(tasks)):
            counts = np.zeros(len(names), np.int64)
            counts[present] = X[m]
            wins.append(fight(Army(counts, raw), enemy).won)
        return wins

    rows = run_methods(METHODS, targets, tasks, reference, strategies, demonstrated, rng,
                       node_limit=2000 if quick else 20_000, judge=judge, label="starcraft")
    learned_vs_table = [float(np.min(np.linalg.norm(table - y, axis=1) / np.linalg.norm(y)))
                        for y in learned[0]]
    meta = {"battles": BATTLES, "target_teams": n_teams, "demonstrations": len(DEMONSTRATED),
            "learned_strategies": k["battle"],
            "learned_vs_paper_table_rel_error": learned_vs_table,
            "demonstrated_coalitions_winning_in_model": int(sum(demo_wins)),
            "teams": [{names[s]: int(n) for s, n in zip(p, N)} for p, (_, N) in
                      zip(members, targets)],
            "seed": seed, "quick": quick}
    return report.write(out, "starcraft", rows, METHODS, meta)
