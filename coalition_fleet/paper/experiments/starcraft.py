"""The paper's "Evaluation on StarCraft II", with battles fought in a unit-level simulator
(`skirmish.py`: a simulator of units with the paper's traits, not the game).

- **Species** are the paper's table (Zealot, Stalker, Marine, Marauder, Roach).  The
  methods see the paper's transform of it: cooldown inverted (attacks per second add up
  over a coalition), speed thresholded at 4 to a binary trait.  The simulator uses the raw
  table.
- **Demonstrations are searched for, not derived from the paper's table.**  For each
  species mix the paper demonstrated (Stalkers with Zealots; Marines; Zealots with
  Marauders), three experts each find the smallest coalition of that mix that wins
  `DEMO_WINS` of their own `DEMO_BATTLES` seeded battles against the enemy (10 Stalkers and
  15 Zealots): the paper's demonstrations are expert plays that win, and the smallest
  coalition winning a majority won only 8–24 of 25 fresh battles (issue 38).  Each one's
  wins on `FRESH_BATTLES` battles no expert saw are reported.  An expert of a two-species
  mix first draws the share of the first species (uniform in `SHARE`); the count is found
  by doubling, then bisection (`smallest_winning`).  The expert's
  team holds the coalition plus a few spare units.  Learning is then judged on how close
  it comes to the paper's inferred-strategies table, which it never sees.
- **Ten target teams** each hold three to five of the five species (10–50 units each in the
  paper's sizes; `SIZES` has the team-size regimes), so Roach, never demonstrated, appears
  in some.  Each team's coalitions fight four battles,
  each from its own seed: the enemy's placement and everything else that is drawn differs
  from battle to battle, and every method meets the same four battles of a team.
- **Success** of a (team, battle) pair: the coalition a method sent to that battle wipes
  the enemy out within `skirmish.MAX_S` and keeps at least one unit, in the simulator.  A
  method that sends nobody loses.  Every team counts: a search stopped at its node limit
  plays the best allocation it found (issue 38: leaving those out dropped the largest
  teams), and the summary says how many stopped.
- The pooled Lanchester model (`combat.py`) judges the same coalitions alongside, as a
  fast check: the summary gives how often it agrees with the simulator.

BC is left out, as in the paper (its input cannot change species).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from coalition_fleet.paper.experiments import combat, report, skirmish
from coalition_fleet.paper.experiments.common import Demonstrations, learned_strategies, run_methods
from coalition_fleet.paper.scenarios import load

METHODS = ("ours", "NH", "NC", "NA", "RA")
DEMO_SPECIES = ("zealot", "stalker", "marine", "marauder")
MIXES = (("stalker", "zealot"), ("marine",), ("zealot", "marauder"))  # the paper's mixes
EXPERTS = 3  # demonstrations per mix, as in the paper
DEMO_BATTLES = 20  # an expert's own battles
DEMO_WINS = 20  # of them, a coalition must win this many to be the expert's: all (reliable)
FRESH_BATTLES = 25  # battles no expert saw, on which each demonstration's win rate is reported
RELIABLE = 0.9  # the win rate on fresh battles a demonstration is meant to reach
PAPER_BATTLES = 5  # battles each of the paper's own nine coalitions fights
SHARE = (0.25, 0.75)  # the first species' share of a two-species coalition
MAX_UNITS = 256  # the largest coalition the search considers
BATTLES = 4
# The paper's nine demonstrations (species -> count); their means are its inferred table.
# Not used to learn: the simulator's verdict on them is reported, and the bundled demo log
# (examples/make_demo_logs.py) carries them.
PAPER_COALITIONS = (
    [{"stalker": 15, "zealot": z} for z in (13, 14, 14)]
    + [{"marine": n} for n in (44, 45, 45)]
    + [{"zealot": z, "marauder": 9} for z in (20, 21, 22)]
)


def model_traits(raw: np.ndarray) -> np.ndarray:
    """The paper's transform: cooldown inverted, speed thresholded at 4 (raw is species×11)."""
    t = np.array(raw, float)
    t[:, 7] = 1.0 / t[:, 7]
    t[:, 8] = (t[:, 8] > 4).astype(float)
    return t


@dataclass(frozen=True)
class Expert:
    """One demonstration's search: a species mix, the first species' share, the battles."""

    mix: tuple[str, ...]
    share: float
    seeds: tuple[int, ...]

    def coalition(self, n: int) -> dict[str, int]:
        """n units of the mix: the first species' share of them (at least one of each)."""
        if len(self.mix) == 1 or n < 2:
            return {self.mix[0]: n}
        first = int(np.clip(round(self.share * n), 1, n - 1))
        return {self.mix[0]: first, self.mix[1]: n - first}


def counts(coalition: dict[str, int], names: list[str]) -> np.ndarray:
    return np.array([coalition.get(s, 0) for s in names], np.int64)


def smallest_winning(experts: list[Expert], species: list[skirmish.Species],
                     enemy: np.ndarray, wins: int | None = None) -> list[int]:
    """Per expert, the size n at which its coalition wins at least `wins` of its battles
    (default: a majority) while n − 1 does not: doubling from 8 units until it wins (at
    most MAX_UNITS), then bisection (the smallest such size if winning is monotone in
    size).  All experts search in lockstep, so each round's battles run as one batch."""
    names = [s.name for s in species]
    k = len(experts[0].seeds)
    need = k // 2 + 1 if wins is None else wins

    def winners(sizes: list[int]) -> np.ndarray:
        ours = np.array([counts(e.coalition(n), names) for e, n in zip(experts, sizes)
                         for _ in range(k)])
        seeds = [s for e in experts for s in e.seeds]
        won = skirmish.fight(species, ours, enemy, seeds).won.reshape(len(experts), k)
        return won.sum(axis=1) >= need

    lo, hi = np.zeros(len(experts), int), np.full(len(experts), 8)
    won = winners(hi.tolist())
    while not won.all():  # double the sizes that do not win yet
        if (hi[~won] >= MAX_UNITS).any():
            raise RuntimeError(f"a mix does not win with {MAX_UNITS} units")
        lo = np.where(won, lo, hi)
        hi = np.where(won, hi, np.minimum(2 * hi, MAX_UNITS))
        won = winners(hi.tolist())
    while (hi - lo > 1).any():
        mid = (lo + hi) // 2
        won = winners(mid.tolist())
        open_ = hi - lo > 1
        hi = np.where(open_ & won, mid, hi)
        lo = np.where(open_ & ~won, mid, lo)
    return hi.tolist()


def distances(table: np.ndarray, learned: np.ndarray) -> list[float]:
    """Per strategy of the paper's table, its distance to the nearest learned strategy,
    relative to its norm: ‖ŷ^r − ŷ‖ / ‖ŷ^r‖."""
    return [float(np.min(np.linalg.norm(learned - y, axis=1)) / np.linalg.norm(y))
            for y in table]


SIZES = {"paper": (10, 50), "double": (20, 100), "large": (40, 100)}  # units per species


def run(out: Path, seed: int = 0, quick: bool = False, regime: str = "paper") -> dict:
    """One seed; `regime` names the target teams' units per species (`SIZES`)."""
    if regime not in SIZES:
        raise ValueError(f"regime {regime!r}: one of {', '.join(SIZES)}")
    rng = np.random.default_rng([seed, 3])
    sc = load("starcraft")
    names = list(sc["species"])
    species = skirmish.species_of(sc)
    raw = np.array([sc["species"][s] for s in names], float)
    traits = tuple(f"{t}_per_s" if t == "cooldown_s" else ("fast" if t == "speed" else t)
                   for t in sc["traits"])
    enemy = counts(sc["enemy"], names)
    table = np.array(sc["inferred_strategies"]["strategies"], float)
    t_sim = time.perf_counter()

    # demonstrations: coalitions found to win in the simulator
    experts = [Expert(mix, float(rng.uniform(*SHARE)) if len(mix) > 1 else 1.0,
                      tuple(int(s) for s in rng.integers(2**62, size=DEMO_BATTLES)))
               for mix in MIXES for _ in range(EXPERTS)]
    sizes = smallest_winning(experts, species, enemy, DEMO_WINS)
    found = [e.coalition(n) for e, n in zip(experts, sizes)]
    # each demonstration on battles no expert saw: how reliably it wins
    fresh_seeds = [int(s) for s in rng.integers(2**62, size=FRESH_BATTLES)]
    fresh = skirmish.fight(species, np.repeat([counts(c, names) for c in found],
                                              FRESH_BATTLES, axis=0), enemy,
                           fresh_seeds * len(found)).won.reshape(len(found), -1)
    idx = [names.index(s) for s in DEMO_SPECIES]
    Qd = model_traits(raw[idx])
    teams, Xs = [], []
    for coalition in found:
        x = counts(coalition, list(DEMO_SPECIES))
        teams.append((Qd, x + rng.integers(0, 6, size=len(x))))
        Xs.append(x[None, :])
    demos = Demonstrations(DEMO_SPECIES, traits, ("battle",), teams, Xs, [])
    learned, k = learned_strategies(demos)
    paper_seeds = [int(s) for s in rng.integers(2**62, size=PAPER_BATTLES)]
    paper = skirmish.fight(species, np.repeat([counts(c, names) for c in PAPER_COALITIONS],
                                              PAPER_BATTLES, axis=0), enemy,
                           paper_seeds * len(PAPER_COALITIONS)).won.reshape(-1, PAPER_BATTLES)
    t_sim = time.perf_counter() - t_sim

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
                        rng.integers(SIZES[regime][0], SIZES[regime][1] + 1,
                                     size=len(present)).astype(np.int64)))
    # battle b of team j: one seed, the same for every method (the enemy is placed alike)
    battle_seeds = rng.integers(2**62, size=(n_teams, BATTLES))
    verdicts = {}

    def judge_all(cases: list[tuple[np.ndarray, int]]) -> list[list[bool]]:
        """Every (allocation, team) of every method, in one batch of battles."""
        nonlocal t_sim
        t0 = time.perf_counter()
        ours = np.zeros((len(cases) * BATTLES, len(names)), np.int64)
        for c, (X, j) in enumerate(cases):
            ours[c * BATTLES:(c + 1) * BATTLES][:, members[j]] = X
        seeds = [int(battle_seeds[j, b]) for _, j in cases for b in range(BATTLES)]
        won = skirmish.fight(species, ours, enemy, seeds).won
        model = np.array([combat.fight(combat.Army(o, raw), combat.Army(enemy, raw)).won
                          for o in ours])
        verdicts["simulator"], verdicts["model"] = won, model
        t_sim += time.perf_counter() - t0
        return won.reshape(len(cases), BATTLES).tolist()

    rows = run_methods(METHODS, targets, tasks, reference, strategies, demonstrated, rng,
                       node_limit=2000 if quick else 20_000, judge_all=judge_all,
                       interchangeable=True, label="starcraft")
    sim, model = verdicts["simulator"], verdicts["model"]
    model_demo = [combat.fight(combat.Army(counts(c, names), raw),
                               combat.Army(enemy, raw)).won for c in found]
    meta = {"battles": BATTLES, "target_teams": n_teams,
            "success": "the coalition wipes out the enemy (10 Stalkers, 15 Zealots) within "
                       f"{skirmish.MAX_S:.0f} s of simulated battle and keeps a unit, in the "
                       "unit-level simulator (skirmish.py); each (team, battle) its own seed",
            "demonstrations": len(found),
            "demonstration_search": {
                "experts": [{**asdict(e), "seeds": len(e.seeds), "coalition": c,
                             "fresh_wins": int(w.sum())}
                            for e, c, w in zip(experts, found, fresh)],
                "battles_per_expert": DEMO_BATTLES, "wins_needed": DEMO_WINS,
                "fresh_battles": FRESH_BATTLES, "max_units": MAX_UNITS},
            "demonstrations_reliable": int(sum(w.mean() >= RELIABLE for w in fresh)),
            "learned_strategies": k["battle"],
            "learned": [[round(float(v), 2) for v in y] for y in learned[0]],
            "paper_table_to_learned": distances(table, learned[0]),
            "paper_coalitions_wins_of_5": [int(w.sum()) for w in paper],
            "model_agreement_pct": float(100.0 * np.mean(sim == model)),
            "model_wins_demonstrations": int(sum(model_demo)),
            "simulator_battles": int(len(sim)),
            "simulator_wins": int(sim.sum()), "model_wins": int(model.sum()),
            "battle_seeds": battle_seeds.tolist(),
            "teams": [{names[s]: int(n) for s, n in zip(p, N)} for p, (_, N) in
                      zip(members, targets)],
            "regime": regime, "units_per_species": list(SIZES[regime]),
            "stopped_counted": True,
            "seed": seed, "quick": quick}
    summary = report.write(out, "starcraft", rows, METHODS, meta)
    summary["simulator_seconds"] = t_sim  # machine-dependent: summary.json only
    lines = ["", "## Demonstrations found in the simulator", "",
             f"Each expert's coalition is the smallest of its mix (and share) that wins "
             f"{DEMO_WINS} of its {DEMO_BATTLES} battles; its wins on {FRESH_BATTLES} fresh "
             f"battles (no expert's) say how reliable it is ({RELIABLE:.0%} is the aim).", "",
             "| mix | first species' share | coalition | fresh wins |", "|---|---|---|---|"]
    lines += [f"| {' + '.join(e.mix)} | {e.share:.2f} | "
              + ", ".join(f"{n} {s}" for s, n in c.items()) + f" | {int(w.sum())} of "
              f"{FRESH_BATTLES} |" for e, c, w in zip(experts, found, fresh)]
    lines += ["", f"Learned {k['battle']} strategies.  Each strategy of the paper's table, "
              "distance to the nearest learned one relative to its norm: "
              + ", ".join(f"{v:.3f}" for v in meta["paper_table_to_learned"]) + ".",
              "", "The paper's nine demonstrated coalitions, wins of 5 in the simulator: "
              + ", ".join(f"{' + '.join(f'{n} {s}' for s, n in c.items())}: {w}"
                          for c, w in zip(PAPER_COALITIONS, meta["paper_coalitions_wins_of_5"]))
              + ".", "",
              f"The pooled Lanchester model (combat.py) agrees with the simulator on "
              f"{meta['model_agreement_pct']:.1f} % of the {len(sim)} judged battles "
              f"(simulator wins {int(sim.sum())}, model wins {int(model.sum())}); it calls "
              f"{sum(model_demo)} of the {len(found)} demonstrations wins."]
    with open(out / "summary.md", "a") as f:
        f.write("\n".join(lines) + "\n")
    report.save_json(out, summary)
    return summary
