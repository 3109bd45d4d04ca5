"""Why a plan is what it is, in words and data.

For each task: the strategy it got and what each alternative would have cost (the whole
program re-solved with the task held to that alternative), the requirements that bind
(provided exactly as required), and, when the plan is relaxed, the traits that fall short.
For the team: which robots stay idle.
"""

from __future__ import annotations

import numpy as np

from coalition_fleet.allocation.requirements import shortfall, tolerance
from coalition_fleet.allocation.solver import Allocation, allocate


def explain(Q: np.ndarray, N: np.ndarray, Y: list[np.ndarray], alloc: Allocation,
            task_names: list[str], trait_names: list[str], species: list[str],
            alternatives_time_s: float = 0.2,
            max_alternatives: int = 24) -> dict:
    """A JSON-ready explanation of `alloc` (see module docstring)."""
    tasks = []
    if alloc.X is None:
        return {"summary": "no allocation: " + "; ".join(alloc.notes or [alloc.status]),
                "tasks": [], "idle": {s: int(n) for s, n in zip(species, N)}}
    traits = alloc.X @ Q
    if not Y:
        return {"summary": "no tasks", "tasks": [], "idle": {s: int(n) for s, n in zip(species, N)}}
    n_alt = sum(len(Ym) - 1 for Ym in Y)
    tol = tolerance(Q, Y)  # the solver's own rule for "met"
    words = []
    for m, name in enumerate(task_names):
        r = int(alloc.strategy[m])
        req, got = Y[m][r], traits[m]
        binding = [trait_names[u] for u in range(len(req)) if req[u] > 0
                   and abs(got[u] - req[u]) <= max(tol, 1e-9 * abs(req[u]))]
        gap = shortfall(got, req, tol)
        short = {trait_names[u]: float(gap[u]) for u in range(len(req)) if gap[u] > 0}
        alts = []
        if n_alt <= max_alternatives:
            for k in range(len(Y[m])):
                if k == r:
                    continue
                held = [Ym if i != m else Ym[k:k + 1] for i, Ym in enumerate(Y)]
                # like with like: the program the plan was solved as (strict or relaxed)
                a = allocate(Q, N, held, "relaxed" if alloc.relaxed else "strict",
                             alternatives_time_s)
                alts.append({"strategy": k,
                             "objective": a.objective,
                             "extra_cost": None if a.objective is None or alloc.objective is None
                             else float(a.objective - alloc.objective),
                             "feasible": a.status != "infeasible",
                             "proved": a.status in ("optimal", "infeasible")})
        tasks.append({"task": name, "strategy": r, "binding": binding, "short": short,
                      "alternatives": alts})
        why = f"{name}: strategy {r}"
        lost = [a for a in alts if a["feasible"] and a["extra_cost"] is not None]
        infeasible = [a["strategy"] for a in alts if a["proved"] and not a["feasible"]]
        if lost:
            best = min(lost, key=lambda a: a["extra_cost"])
            found = "would cost" if best["proved"] else "found, within its time, costs"
            why += (f" (strategy {best['strategy']} {found} {best['extra_cost']:+.3g} "
                    f"in total mismatch)")
        elif n_alt > max_alternatives and len(Y[m]) > 1:
            why += f" (alternatives not weighed: {n_alt} in the plan)"
        if infeasible:
            why += f"; strategies {infeasible} cannot be staffed"
        if short:
            why += "; short of " + ", ".join(f"{k} by {v:.3g}" for k, v in short.items())
        elif binding:
            why += "; binding: " + ", ".join(binding)
        words.append(why)
    idle = {s: int(n - u) for s, n, u in zip(species, N, alloc.X.sum(axis=0))}
    if any(idle.values()):
        words.append("idle: " + ", ".join(f"{n} {s}" for s, n in idle.items() if n))
    head = "relaxed (requirements cannot all be met)" if alloc.relaxed else "all requirements met"
    return {"summary": f"{head}. " + ". ".join(words), "tasks": tasks, "idle": idle}
