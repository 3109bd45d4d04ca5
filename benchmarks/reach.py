"""Are issue 13's unmet targets in reach of any solver?  Three measurements, with Gurobi.

    .venv/bin/python benchmarks/reach.py grid    [--species 10 8 6] [--seconds 20]
    .venv/bin/python benchmarks/reach.py learned [--demos 60] [--teams 10] [--seconds 20]
    .venv/bin/python benchmarks/reach.py priced  [--teams 2] [--steps 25]

- `grid`: the grid experiment's searches (seed 0, the many-species cells, the learned
  strategies the experiment gives ours) at the grid's 2,000 nodes; every search that stops
  there is given to Gurobi 1 thread (hull form, gaps 1e-9) for `--seconds`.  Prints each
  stopped search's mode, ours' allocation, bound and gap, and Gurobi's.
- `learned`: fleet-scale teams (8 tasks, 10 species, 6 traits, 5 planted strategies, 20–100
  robots) drawn through the experiments' own pipeline (expert demonstrations → learned
  strategies), a reading of the issue's "the paper's instance generator" other than the
  benchmark's `scale` family; ours, Gurobi 1 thread and Gurobi defaults side by side.
- `priced`: on the benchmark's `scale` teams, the Lagrangian bound of `lagrangian.py` (box
  QP pairs) against the same bound with every pair priced over the integer counts (each pair
  a small MIQP solved by Gurobi), beside ours' bound and allocation at 600 nodes: whether
  integer pricing, the issue's first idea, closes the fleet-scale gap.

Results are bounded by nodes and steps except Gurobi's, which is bounded by its seconds.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "benchmarks"):
    if str(p) not in sys.path:  # run as a script from anywhere, without installing
        sys.path.insert(0, str(p))

import solver as bench  # noqa: E402

from coalition_fleet import allocate  # noqa: E402
from coalition_fleet.allocation.lagrangian import CouplingDual  # noqa: E402
from coalition_fleet.allocation.reference import solve_gurobi  # noqa: E402
from coalition_fleet.paper.experiments.common import (  # noqa: E402
    Demonstrations,
    expert_demonstrations,
    learned_strategies,
)
from coalition_fleet.paper.experiments.numerical import (  # noqa: E402
    CLASSIFY_NODES,
    REGIMES,
    design,
    target_teams,
)

GRID_NODES = 2000  # the grid experiment's node limit per solve
GRID_TEAMS, GRID_DEMOS, GRID_TASKS = 12, 60, (2, 3, 4, 5)
FLEET = dict(S=10, U=6, M=8, P=5, n_min=20, n_max=100)


def _g(v: float | None) -> str:
    return "—" if v is None else f"{v:.6g}"


def grid(species: list[int], seconds: float) -> None:
    """Each stopped search of the grid's seed 0 in the given species' cells, with Gurobi."""
    print("| cell | team | mode | ours at 2,000 nodes | ours' bound | ours' gap "
          "| Gurobi | Gurobi's allocation | Gurobi's bound |")
    print("|---|---|---|---|---|---|---|---|---|")
    counts = {"stopped": 0, "searches": 0, "gurobi proved": 0, "gurobi better": 0}
    for S in species:
        for M in GRID_TASKS:
            rng = np.random.default_rng([0, 2, S, M])  # as grid.run(seed=0)
            world = REGIMES["paper"]
            _, Y, draw_team = design(rng, S, 3, M, 3, regime=world)
            teams, Xs, intended = expert_demonstrations(rng, draw_team, Y, GRID_DEMOS)
            demos = Demonstrations(tuple(f"species_{s}" for s in range(S)),
                                   tuple(f"trait_{u}" for u in range(3)),
                                   tuple(f"task_{m}" for m in range(M)), teams, Xs, intended)
            strategies, _ = learned_strategies(demos)
            targets, _ = target_teams(draw_team, Y, GRID_TEAMS, world,
                                      min(GRID_NODES, CLASSIFY_NODES))
            for j, (Q, N) in enumerate(targets):
                counts["searches"] += 1
                a = allocate(Q, N, strategies, "auto", None, GRID_NODES)
                if a.status == "optimal" or a.X is None:
                    continue
                counts["stopped"] += 1
                g = solve_gurobi(Q, N, strategies, not a.relaxed, seconds, form="hull")
                counts["gurobi proved"] += g.status == "optimal"
                better = g.objective is not None and g.objective < a.objective * (1 - 1e-9)
                counts["gurobi better"] += better
                print(f"| S{S}_M{M} | {j} | {'relaxed' if a.relaxed else 'strict'} "
                      f"| {_g(a.objective)} | {_g(a.bound)} | {a.gap:.2e} | {g.status} "
                      f"| {_g(g.objective)} | {_g(g.bound)} |", flush=True)
    print("\n" + ", ".join(f"{k}: {v}" for k, v in counts.items()))


def learned(n_demos: int, n_teams: int, seconds: float) -> None:
    """Fleet-scale teams whose strategies are learned from demonstrations, as the
    experiments' are; every solver with the same time limit."""
    rng = np.random.default_rng([0, 99])
    t0 = time.perf_counter()
    _, Y, draw_team = design(rng, **FLEET, regime=REGIMES["audit"])
    teams, Xs, intended = expert_demonstrations(rng, draw_team, Y, n_demos)
    S, U, M = FLEET["S"], FLEET["U"], FLEET["M"]
    demos = Demonstrations(tuple(f"species_{s}" for s in range(S)),
                           tuple(f"trait_{u}" for u in range(U)),
                           tuple(f"task_{m}" for m in range(M)), teams, Xs, intended)
    strategies, k = learned_strategies(demos)
    print(f"{n_demos} demonstrations and learning: {time.perf_counter() - t0:.0f} s; "
          f"strategies learned per task: {list(k.values())}\n")
    peers = ["gurobi", "gurobi-default"]
    available, _ = bench._versions(peers)
    bench.warm_up(peers, available)
    print("| team | ours | ours' allocation | " +
          " | ".join(f"{bench.PEER_NAMES[p]} | its allocation | verdict" for p in peers) + " |")
    print("|---|---|---|" + "---|---|---|" * len(peers))
    for i in range(n_teams):
        Q, N = draw_team()
        r = bench.run_case(bench.Case("learned", i, Q, N, strategies), seconds, peers, available)
        cells = [f"{r.peers[p].status} ({r.peers[p].seconds:.1f} s) | {_g(r.peers[p].value)} | "
                 f"{r.verdicts[p]}" for p in peers]
        print(f"| {i} | {r.ours.status}{' (relaxed)' if r.ours.relaxed else ''} "
              f"({r.ours.seconds:.1f} s) | {_g(r.ours.value)} | " + " | ".join(cells) + " |",
              flush=True)


def _integer_priced(Q: np.ndarray, N: np.ndarray, y: np.ndarray, mu: np.ndarray,
                    strict: bool, env) -> tuple[float, np.ndarray | None]:
    """min ‖Qᵀx − y‖² + μᵀx over the integer counts 0 ≤ x ≤ N (strict: Qᵀx ≥ y): Gurobi's
    proven bound on it (a valid term of the Lagrangian bound whatever its gap)."""
    import gurobipy as gp

    S, U = Q.shape
    m = gp.Model(env=env)
    x = m.addMVar(S, lb=0, ub=N.astype(float), vtype="I")
    e = m.addMVar(U, lb=-gp.GRB.INFINITY)
    m.addConstr(e == Q.T @ x - y)
    if strict:
        m.addConstr(Q.T @ x >= y - 1e-9)
    m.setObjective(e @ e + mu @ x)
    m.Params.MIPGap, m.Params.TimeLimit = 1e-6, 5.0
    m.optimize()
    if m.Status == gp.GRB.INFEASIBLE:
        return np.inf, None
    return float(m.ObjBound), (x.X if m.SolCount else None)


def priced(n_teams: int, steps: int) -> None:
    """The box-QP Lagrangian bound against the integer-priced one, at fleet scale."""
    import gurobipy as gp

    env = gp.Env(empty=True)
    env.setParam("OutputFlag", 0)
    env.setParam("Threads", 1)
    env.start()
    print("| team | ours at 600 nodes | ours' bound | box-QP Lagrangian | integer-priced, "
          "same μ | integer-priced after its own steps |")
    print("|---|---|---|---|---|---|")
    for case in bench.build_family("scale", 0, False)[:n_teams]:
        a = allocate(case.Q, case.N, case.Y, "auto", None, 600)
        strict = not a.relaxed
        scale = max(float(case.Q.max()), max(float(y.max()) for y in case.Y))
        Q, Y = case.Q / scale, [y / scale for y in case.Y]  # as the solver scales
        target = a.objective / scale**2
        dual = CouplingDual(Q, case.N, Y, strict, 1e-9, [np.ones(len(y), bool) for y in Y])
        dual.ascend(target)
        mu, best, first, length, quiet = dual.mu.copy(), -np.inf, None, 2.0, 0
        for _ in range(steps):  # projected subgradient, as lagrangian.CouplingDual.ascend
            value, used = -float(mu @ case.N), np.zeros(len(case.N))
            for Ym in Y:
                pairs = [_integer_priced(Q, case.N, y, mu, strict, env) for y in Ym]
                r = int(np.argmin([v for v, _ in pairs]))
                value += pairs[r][0]
                used += pairs[r][1] if pairs[r][1] is not None else 0.0
            first = value if first is None else first
            if value > best:
                best, quiet = value, 0
            else:
                quiet += 1
                if quiet >= 3:
                    length, quiet = length * 0.6, 0
            sub = used - case.N
            if float(sub @ sub) < 1e-12:
                break
            mu = np.maximum(mu + length * (target - value) / float(sub @ sub) * sub, 0.0)
        s2 = scale**2
        print(f"| {case.index} | {_g(a.objective)} | {_g(a.bound)} | {_g(dual.best * s2)} "
              f"| {_g(first * s2)} | {_g(best * s2)} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    g = sub.add_parser("grid")
    g.add_argument("--species", type=int, nargs="+", default=[10, 8, 6])
    g.add_argument("--seconds", type=float, default=20.0)
    lf = sub.add_parser("learned")
    lf.add_argument("--demos", type=int, default=60)
    lf.add_argument("--teams", type=int, default=10)
    lf.add_argument("--seconds", type=float, default=20.0)
    pr = sub.add_parser("priced")
    pr.add_argument("--teams", type=int, default=2)
    pr.add_argument("--steps", type=int, default=25)
    args = ap.parse_args(argv)
    if args.what == "grid":
        grid(args.species, args.seconds)
    elif args.what == "learned":
        learned(args.demos, args.teams, args.seconds)
    else:
        priced(args.teams, args.steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
