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

With priorities (allocation/priorities.py): a task that went short while robots that would
cover its shortfall are on tasks of higher priority, none of them idle, says so
(`short_because`); and when the must tasks cannot all be met, the summary says so first,
with what they lack (`must_short`: per must task its shortfall, and the traits the whole
team has less of than the must tasks ask together).  The alternatives are re-solved as the
plan was: with its weights, must tasks and objective.
"""

from __future__ import annotations

import numpy as np

from coalition_fleet.allocation.requirements import shortfall, tolerance
from coalition_fleet.allocation.solver import Allocation, allocate

MAX_SUMMARY = 20_000  # explanation.schema.json's summary maxLength


def explain(Q: np.ndarray, N: np.ndarray, Y: list[np.ndarray], alloc: Allocation,
            task_names: list[str], trait_names: list[str], species: list[str],
            alternatives_time_s: float = 0.2,
            max_alternatives: int = 24, weights=None, must=None,
            objective: str = "mismatch", priorities: list[str] | None = None) -> dict:
    """A JSON-ready explanation of `alloc` (see module docstring).  `weights`, `must` and
    `objective` are the program's (`allocate`'s); `priorities` names each task's priority
    for the words (default: from `must` and `weights`)."""
    tasks = []
    M = len(task_names)
    w = np.ones(M) if weights is None else np.asarray(weights, float)
    must_a = np.zeros(M, bool) if must is None else np.asarray(must, bool)
    if priorities is None:
        priorities = ["must" if must_a[m] else f"weight {w[m]:g}" for m in range(M)]
    program = {"weights": weights, "must": must, "objective": objective}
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
                             alternatives_time_s, **program)
                alts.append({"strategy": k,
                             "objective": a.objective,
                             "extra_cost": None if a.objective is None or alloc.objective is None
                             else float(a.objective - alloc.objective),
                             "feasible": a.status != "infeasible",
                             "proved": a.status in ("optimal", "infeasible")})
        because = _short_because(m, gap, Q, alloc.X, N, w, must_a, task_names, priorities,
                                 species) if short else []
        tasks.append({"task": name, "strategy": r, "binding": binding, "short": short,
                      "alternatives": alts, "priority": priorities[m]}
                     | ({"short_because": because} if because else {}))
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
            if because:
                why += "; the robots that would cover it are on higher-priority " + \
                    ", ".join(f"{b['task']} ({b['priority']}: " + ", ".join(
                        f"{c} {sp}" for sp, c in b["species"].items()) + ")"
                        for b in because)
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
    must_short = _must_short(Q, N, Y, alloc, must_a, task_names, trait_names, tol)
    if must_short:
        head = "must tasks cannot all be met: " + "; ".join(
            [f"{t} short of " + ", ".join(f"{k} by {v:.3g}" for k, v in g.items())
             for t, g in must_short["tasks"].items()] +
            ([f"the team has less {', '.join(must_short['team'])} than they ask together"]
             if must_short["team"] else [])) + ". " + head
    elif must_a.any():
        head += f"; must tasks met ({', '.join(task_names[m] for m in np.flatnonzero(must_a))})"
    summary = f"{head}. " + ". ".join(words)
    if len(summary) > MAX_SUMMARY:  # explanation/1 refuses more (its schema): the rest is data
        summary = summary[:MAX_SUMMARY - 1] + "…"
    out = {"summary": summary, "tasks": tasks, "idle": idle, "idle_why": reasons}
    if must_short:
        out["must_short"] = must_short
    if alloc.levels:
        out["levels"] = [{"name": n, "value": float(v), "bound": float(b)}
                         for n, v, b in alloc.levels]
    return out


def _higher(k: int, m: int, w: np.ndarray, must: np.ndarray) -> bool:
    """Task k ranks above task m: must above the rest, then by weight."""
    return (bool(must[k]), float(w[k])) > (bool(must[m]), float(w[m]))


def _short_because(m: int, gap: np.ndarray, Q: np.ndarray, X: np.ndarray, N: np.ndarray,
                   w: np.ndarray, must: np.ndarray, task_names: list[str],
                   priorities: list[str], species: list[str]) -> list[dict]:
    """The higher-priority tasks holding robots that would cover some of task m's shortfall
    `gap` (per trait), where no robot of their species is idle: per such task, its name,
    priority and those robots by species."""
    idle = N - X.sum(axis=0)
    covers = (Q[:, gap > 0] > 0).any(axis=1) & (idle <= 0)  # species that would help
    out = []
    for k in range(len(task_names)):
        if k == m or not _higher(k, m, w, must):
            continue
        held = {species[j]: int(X[k, j]) for j in np.flatnonzero(covers & (X[k] > 0))}
        if held:
            out.append({"task": task_names[k], "priority": priorities[k], "species": held})
    return out


def _must_short(Q, N, Y, alloc: Allocation, must: np.ndarray, task_names, trait_names,
                tol: float) -> dict | None:
    """When some must task is not met: each such task's shortfall, and the traits of which
    the whole team has less than the must tasks ask together (each under its strategy)."""
    if not must.any():
        return None
    got = alloc.X @ Q
    tasks = {}
    for m in np.flatnonzero(must):
        req = Y[m][int(alloc.strategy[m])]
        gap = shortfall(got[m], req, tol)
        if (gap > 0).any():
            tasks[task_names[m]] = {trait_names[u]: float(gap[u]) for u in np.flatnonzero(gap)}
    if not tasks:
        return None
    need = sum(Y[m][int(alloc.strategy[m])] for m in np.flatnonzero(must))
    have = N @ Q
    team = {trait_names[u]: float(need[u] - have[u]) for u in range(len(have))
            if need[u] - have[u] > tol}
    return {"tasks": tasks, "team": team}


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
