"""Why a plan is what it is, in words and data.

For each task: the strategy it got and what each alternative would have cost (the whole
program re-solved with the task held to that alternative), the requirements that bind
(provided exactly as required), and, when the plan is relaxed, the traits that fall short.
For the team: which robots stay idle, and why, in the operator's terms (`idle_reasons`):
for each idle species, the task where one more of its robots would do the least harm, what
it would add that the task's strategy does not ask for and what it would cover, and what
that does to the mismatch.  The objective counts surplus as it counts shortfall, so a robot
whose traits a coalition does not need costs more than the little it brings: an operator saw
"idle: 3 aerial" under a relaxed plan and took it for a bug.
"""

from __future__ import annotations

import numpy as np

from coalition_fleet.allocation.requirements import shortfall, tolerance
from coalition_fleet.allocation.solver import Allocation, allocate

MAX_SUMMARY = 20_000  # explanation.schema.json's summary maxLength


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
    reasons = idle_reasons(Q, [Y[m][int(alloc.strategy[m])] for m in range(len(Y))],
                           alloc.X, idle, task_names, trait_names, species,
                           [int(r) for r in alloc.strategy])
    if any(idle.values()):
        words.append("idle: " + "; ".join(r["words"] for r in reasons.values()))
    head = "relaxed (requirements cannot all be met)" if alloc.relaxed else "all requirements met"
    summary = f"{head}. " + ". ".join(words)
    if len(summary) > MAX_SUMMARY:  # explanation/1 refuses more (its schema): the rest is data
        summary = summary[:MAX_SUMMARY - 1] + "…"
    return {"summary": summary, "tasks": tasks, "idle": idle, "idle_why": reasons}


def idle_reasons(Q: np.ndarray, required: list[np.ndarray], X: np.ndarray,
                 idle: dict[str, int], task_names: list[str], trait_names: list[str],
                 species: list[str], strategies: list[int]) -> dict[str, dict]:
    """For each species with idle robots: the task where one more of them would cost the
    least (each task under its strategy, `required[m]`, with coalition X[m]), and why it
    stays idle: the traits it would add beyond what the strategy asks (`adds`), the shortfall
    it would cover (`covers`), the mismatch that adds (`cost`) and removes (`saves`), and
    `words` saying so.  The objective is Σ_m ‖required_m − Qᵀx_m‖², trait by trait."""
    out: dict[str, dict] = {}
    got = X @ Q
    for j, sp in enumerate(species):
        n = idle.get(sp, 0)
        if not n:
            continue
        q, best = Q[j], None
        for m, task in enumerate(task_names):
            req, have = np.asarray(required[m], float), got[m]
            delta = (have + q - req) ** 2 - (have - req) ** 2
            cost, saves = float(delta[delta > 0].sum()), float(-delta[delta < 0].sum())
            if best is None or cost - saves < best["cost"] - best["saves"]:
                surplus = np.maximum(have + q - req, 0) - np.maximum(have - req, 0)
                cover = np.minimum(q, np.maximum(req - have, 0))
                best = {"task": task, "strategy": strategies[m],
                        "adds": {trait_names[u]: float(surplus[u])
                                 for u in range(len(q)) if surplus[u] > 0},
                        "covers": {trait_names[u]: float(cover[u])
                                   for u in range(len(q)) if cover[u] > 0},
                        "cost": cost, "saves": saves}
        if best is None:  # no tasks
            out[sp] = {"words": f"{n} {sp}", "cost": 0.0, "saves": 0.0}
            continue
        one = f"one more on {best['task']}"
        adds = ", ".join(f"{t} {v:g}" for t, v in best["adds"].items())
        covers = ", ".join(f"{t} {v:g}" for t, v in best["covers"].items())
        if best["cost"] > best["saves"]:
            what = f"would add {adds} beyond what its strategy {best['strategy']} asks" \
                if adds else "would change nothing it needs"
            gain = f"more than the {best['saves']:.3g} it saves (covering {covers})" \
                if covers else "and covers nothing it lacks"
            words = f"{n} {sp}: {one} {what}: +{best['cost']:.3g} mismatch, {gain}"
        else:
            words = f"{n} {sp}: {one} would lower the mismatch by " \
                    f"{best['saves'] - best['cost']:.3g}, a plan the search did not reach"
        out[sp] = {**best, "words": words}
    return out
