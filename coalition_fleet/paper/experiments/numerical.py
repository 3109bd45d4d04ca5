"""The paper's "Numerical analyses": 4 species, 3 traits, 3 tasks, 3 strategies per task
(means of a 3-component Gaussian mixture), 6–33 robots per species, 240 expert
demonstrations, 60 unseen target teams from under- to over-resourced; all six methods."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from coalition_fleet.allocation.solver import allocate
from coalition_fleet.paper.baselines import BehaviouralCloning
from coalition_fleet.paper.experiments import report
from coalition_fleet.paper.experiments.common import (
    Demonstrations,
    expert_demonstrations,
    learned_strategies,
    run_methods,
)
from coalition_fleet.paper.instances import mixture_strategies, species_traits

METHODS = ("ours", "NH", "NC", "NA", "RA", "BC")


@dataclass(frozen=True)
class Regime:
    """How the world of the experiment is drawn (issue 17, item 4).

    The paper: "We generate teams and strategies such that our data contains a mix of
    under-, sufficiently-, and over-resourced teams", and its strategies are the means of a
    3-component Gaussian mixture, which clustering can only recover if the components are
    apart.  Our reading, the `paper` regime: a task's planted strategies differ pairwise by
    at least `separation` of the larger one's norm (several times the experts' relative aim
    noise of 5 %, and the spread that integer coalitions add), and a share `under` of the
    target teams (a third: one kind of three) cannot meet the planted strategies, the rest
    can.  `audit` is the setting before
    2026-12-18, kept to show how the verdict depends on the regime: strategies unchecked
    (two once 15 apart where demonstrations spread 16–21), and teams as drawn (70–80 %
    under-resourced).
    """

    name: str
    separation: float | None  # least relative distance between a task's strategies
    under: float | None  # share of under-resourced target teams (None: as drawn)


REGIMES = {"paper": Regime("paper", 0.5, 1 / 3), "audit": Regime("audit", None, None)}
MAX_DRAWS = 200  # per strategy or team wanted, before the regime is declared unreachable
CLASSIFY_NODES = 2000  # a target team is classified (under-resourced or not) within this


def separated(Ym: np.ndarray) -> float:
    """The least pairwise distance of a task's strategies, relative to the larger norm."""
    norms = np.linalg.norm(Ym, axis=1)
    best = np.inf
    for a in range(len(Ym)):
        for b in range(a + 1, len(Ym)):
            best = min(best, np.linalg.norm(Ym[a] - Ym[b]) / max(norms[a], norms[b], 1e-12))
    return float(best)


def design(rng: np.random.Generator, S: int = 4, U: int = 3, M: int = 3, P: int = 3,
           n_min: int = 6, n_max: int = 33, regime: Regime = REGIMES["audit"]):
    """Base traits, the true strategies, and a team generator around the base."""
    base = species_traits(rng, S, U)
    Y = mixture_strategies(rng, base, M, P, (n_min + n_max) / 2)

    def draw_team():
        Q = np.round(np.clip(base * rng.uniform(0.7, 1.3, size=base.shape), 0, None), 2)
        return Q, rng.integers(n_min, n_max + 1, size=S)

    if regime.separation is not None:  # redraw a task's strategies until they are apart
        for m in range(M):
            for _ in range(MAX_DRAWS):  # ... and each asks for something (no empty strategy)
                if separated(Y[m]) >= regime.separation and Y[m].any(axis=1).all():
                    break
                # one task's strategies, scaled as one of M tasks' (its share of the team)
                Y[m] = mixture_strategies(rng, base, 1, P, (n_min + n_max) / 2 / M)[0]
            else:
                raise RuntimeError(f"task {m}: no strategies {regime.separation} apart drawn")

    return base, Y, draw_team


def under_resourced(Q: np.ndarray, N: np.ndarray, Y: list[np.ndarray],
                    node_limit: int) -> bool | None:
    """True when the strict program is proved infeasible for the team (it cannot meet one
    strategy per task at once), False when a strict allocation exists, None when the search
    settles neither within `node_limit` nodes.

    The search stops at its first strict allocation: a verdict needs one, not the best.  So
    the verdicts are those of the full search within the same nodes (it has an allocation
    exactly when an incumbent came within them, and proves infeasibility only with none),
    for a fraction of its work: on the grid's 10-species cells the full searches ran to
    their limit on the feasible teams."""
    found: list = []
    a = allocate(Q, N, Y, "strict", None, node_limit, on_incumbent=found.append,
                 cancel=lambda: bool(found))
    if a.status == "infeasible":
        return True
    return False if a.X is not None else None


def target_teams(draw_team, Y, n: int, regime: Regime,
                 node_limit: int) -> tuple[list[tuple], int | None]:
    """n target teams, and how many of them are under-resourced (None: not counted).

    As drawn, or with round(regime.under × n) of them under-resourced (the strict program is
    infeasible for the planted strategies) and the rest not, in the order drawn.  A team the
    search cannot classify within `node_limit` nodes, or of a kind already complete, is
    passed over.  Where the mix cannot be drawn within MAX_DRAWS × n draws (grid cells of
    many species and few tasks, whose teams are almost never under-resourced), the teams
    are completed with the other kind's passed over, in the order drawn, and the count says
    how many are under-resourced.
    """
    if regime.under is None:
        return [draw_team() for _ in range(n)], None
    room = {True: round(regime.under * n), False: n - round(regime.under * n)}
    taken: list[tuple[int, tuple, bool]] = []  # (draw, team, under-resourced)
    spare: list[tuple[int, tuple, bool]] = []  # classified, of a kind already complete
    for i in range(MAX_DRAWS * n):
        if len(taken) == n:
            break
        Q, N = draw_team()
        kind = under_resourced(Q, N, Y, node_limit)
        if kind is None:
            continue
        if room[kind]:
            room[kind] -= 1
            taken.append((i, (Q, N), kind))
        elif len(spare) < n:
            spare.append((i, (Q, N), kind))
    if len(taken) < n:  # the mix is out of reach: complete it with what was passed over
        taken = sorted(taken + spare[:n - len(taken)], key=lambda t: t[0])
    if len(taken) < n:
        raise RuntimeError(f"{len(taken)} of {n} target teams drawn in the {regime.name} "
                           "regime")
    return [team for _, team, _ in taken], sum(kind for _, _, kind in taken)


def recovery(Y: list[np.ndarray], learned: list[np.ndarray],
             demos: Demonstrations | None = None) -> list[dict]:
    """How well learning found the planted strategies, per task: how many it found, and each
    planted strategy's distance to the nearest learned one (relative to its norm).

    With the demonstrations, also the floor no clustering can beat (issue 38, item 4): each
    planted strategy's distance to the mean of the demonstrations whose expert aimed at it
    (`demonstrated_distance`: the learned strategy a perfect clustering would give), and the
    adjusted Rand index of the learned clusters against the experts' aims (1: the aims'
    partition exactly).  A learned strategy far from its planted one with a floor as far is
    the demonstrations' doing (experts over-provision: species bundle traits), not the
    clustering's; a wrong count with a low index is clouds that overlap."""
    from sklearn.metrics import adjusted_rand_score

    out = []
    demonstrated = demos.demonstrated() if demos is not None and demos.intended else None
    for m, (Ym, Lm) in enumerate(zip(Y, learned)):
        d = [float(np.linalg.norm(Lm - y, axis=1).min() / max(np.linalg.norm(y), 1e-12))
             for y in Ym]
        entry = {"planted": len(Ym), "learned": len(Lm),
                 "relative_distance": [round(x, 4) for x in d],
                 "planted_separation": round(separated(Ym), 4)}
        if demonstrated is not None:
            aims = np.array([pick[m] for pick in demos.intended])
            Z = demonstrated[m]
            entry["demonstrated_distance"] = [
                round(float(np.linalg.norm(Z[aims == r].mean(axis=0) - y)
                            / max(np.linalg.norm(y), 1e-12)), 4) if (aims == r).any() else None
                for r, y in enumerate(Ym)]
            nearest = np.argmin(np.linalg.norm(Z[:, None, :] - Lm[None], axis=2), axis=1)
            entry["rand_index_to_aims"] = round(float(adjusted_rand_score(aims, nearest)), 3)
        out.append(entry)
    return out


def run_dataset(rng: np.random.Generator, out: Path | None, name: str, methods, *,
                S=4, U=3, M=3, P=3, n_demos=240, n_teams=60, node_limit=2000,
                meta: dict | None = None, regime: str = "paper") -> tuple[list, dict]:
    """One dataset: demonstrations, learning, every method on the target teams."""
    world = REGIMES[regime]
    base, Y, draw_team = design(rng, S, U, M, P, regime=world)
    species = tuple(f"species_{s}" for s in range(S))
    traits = tuple(f"trait_{u}" for u in range(U))
    tasks = tuple(f"task_{m}" for m in range(M))
    teams, Xs, intended = expert_demonstrations(rng, draw_team, Y, n_demos)
    demos = Demonstrations(species, traits, tasks, teams, Xs, intended)
    strategies, k = learned_strategies(demos)
    # classifying is not a method's search: a team unsettled within CLASSIFY_NODES is passed
    # over (a larger bound made one seed's classification take 7 minutes)
    classify = min(node_limit, CLASSIFY_NODES)
    targets, under = target_teams(draw_team, Y, n_teams, world, classify)
    if under is None:  # as drawn: teams without a strict allocation within the nodes
        under = sum(under_resourced(Q, N, Y, classify) is not False for Q, N in targets)
    bc = None
    if "BC" in methods:
        bc = BehaviouralCloning(random_state=int(rng.integers(2**31))).fit(teams, Xs)
    rows = run_methods(methods, targets, tasks, Y, strategies, demos.demonstrated(), rng,
                       node_limit, bc=bc, label=name)
    info = {"species": S, "traits": U, "tasks": M, "strategies_per_task": P,
            "demonstrations": n_demos, "target_teams": n_teams,
            "under_resourced_teams": int(under), "node_limit": node_limit,
            "learned_strategies": k, "regime": asdict(world),
            "recovery": recovery(Y, strategies, demos), **(meta or {})}
    summary = report.write(out, name, rows, methods, info) if out is not None else {}
    return rows, summary


def run(out: Path, seed: int = 0, quick: bool = False, regime: str = "paper") -> dict:
    rng = np.random.default_rng([seed, 1])
    # NA searches 240 strategies a task: at 2,000 nodes it stopped on 59 of 60 teams; at
    # 20,000 on about a quarter (reported apart), and 100,000 took 23 s a team
    sizes = dict(n_demos=30, n_teams=6, node_limit=2000) if quick else {"node_limit": 20_000}
    _, summary = run_dataset(rng, out, "numerical", METHODS, regime=regime,
                             meta={"seed": seed, "quick": quick}, **sizes)
    return summary
