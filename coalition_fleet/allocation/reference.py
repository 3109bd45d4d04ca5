"""The same program for general-purpose MIQP solvers (SCIP, Gurobi), to check and race `solve`.

Hull form (the disaggregation used by our relaxation, exact with binary z):
    x_m = Σ_r w_m^r,  0 ≤ w_m^r ≤ N z_m^r,  Σ_r z_m^r = 1,  Σ_m x_m ≤ N,
    (strict) Qᵀ w_m^r ≥ ŷ_m^(r) z_m^r,
    min Σ_m Σ_r ‖Qᵀ w_m^r − ŷ_m^(r) z_m^r‖².
Compact form (for size-limited licences): one quadratic epigraph per (task, strategy),
    t_m ≥ ‖Qᵀx_m − ŷ_m^(r)‖² − B (1 − z_m^r),  (strict) Qᵀx_m ≥ ŷ_m^(r) − B' (1 − z_m^r).
One-hot form (Gurobi only; the model of ../shared/instances/fleet-scale/README.md, which the
allocator issue measured against): the target is Σ_r ŷ_m^r z_m^r, exact for one-hot z,
    min Σ_m ‖Qᵀx_m − Σ_r ŷ_m^r z_m^r‖²,  (strict) Qᵀx_m ≥ Σ_r ŷ_m^r z_m^r,
a convex MIQP in (x, z) without big-M terms; it has the compact form's few variables and a far
stronger relaxation than its epigraphs.
Neither solver is a runtime dependency; both are imported on use.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np


@dataclass
class PeerResult:
    status: str  # "optimal" | "infeasible" | "time_limit" | "error: ..."
    objective: float | None
    X: np.ndarray | None
    seconds: float
    bound: float | None = None  # the solver's proven lower bound, where it reports one


def _big_m(Q: np.ndarray, N: np.ndarray, y: np.ndarray) -> float:
    top = N @ Q
    return float(np.sum(np.maximum(top, y) ** 2)) + 1.0


def solve_scip(Q, N, Y, strict: bool, time_limit_s: float = 60.0, form: str = "hull",
               node_limit: int | None = None, weights=None) -> PeerResult:
    """SCIP on the same program; `node_limit` (SCIP's limits/totalnodes) bounds it by work,
    so a test's verdict does not depend on the machine's load.  `weights` (one per task)
    weight each task's term."""
    wt = np.ones(len(Y)) if weights is None else np.asarray(weights, float)
    import pyscipopt

    S, U = Q.shape
    M = len(Y)
    model = pyscipopt.Model()
    model.hideOutput()
    model.setParam("limits/time", float(time_limit_s))
    if node_limit is not None:
        model.setParam("limits/totalnodes", int(node_limit))
    model.setParam("limits/gap", 1e-9)
    model.setParam("limits/absgap", 1e-9)
    x = [[model.addVar(vtype="I", lb=0, ub=int(N[s])) for s in range(S)] for m in range(M)]
    obj_terms = []
    for m, Ym in enumerate(Y):
        P = Ym.shape[0]
        z = [model.addVar(vtype="B") for _ in range(P)]
        model.addCons(pyscipopt.quicksum(z) == 1)
        if form == "hull":
            w = [[model.addVar(lb=0.0, ub=float(N[s])) for s in range(S)] for _ in range(P)]
            for s in range(S):
                model.addCons(x[m][s] == pyscipopt.quicksum(w[r][s] for r in range(P)))
                for r in range(P):
                    model.addCons(w[r][s] <= float(N[s]) * z[r])
            for r in range(P):
                for u in range(U):
                    expr = pyscipopt.quicksum(float(Q[s, u]) * w[r][s] for s in range(S))
                    if strict:
                        model.addCons(expr >= float(Ym[r, u]) * z[r])
                    e = model.addVar(lb=None)
                    model.addCons(e == expr - float(Ym[r, u]) * z[r])
                    obj_terms.append((float(wt[m]), e))
        else:
            t = model.addVar(lb=0.0)
            obj_terms.append(("t", float(wt[m]), t))
            for r in range(P):
                B = _big_m(Q, N, Ym[r])
                d = [pyscipopt.quicksum(float(Q[s, u]) * x[m][s] for s in range(S))
                     - float(Ym[r, u]) for u in range(U)]
                model.addCons(t >= pyscipopt.quicksum(di * di for di in d) - B * (1 - z[r]))
                if strict:
                    for u in range(U):
                        model.addCons(d[u] >= -float(Ym[r, u]) * (1 - z[r]))
    for s in range(S):
        model.addCons(pyscipopt.quicksum(x[m][s] for m in range(M)) <= int(N[s]))
    tot = model.addVar(lb=0.0)
    quad = [v for v in obj_terms if len(v) == 2]
    lin = [v[1:] for v in obj_terms if len(v) == 3]
    model.addCons(tot >= pyscipopt.quicksum(c * e * e for c, e in quad)
                  + pyscipopt.quicksum(c * t for c, t in lin))
    model.setObjective(tot, "minimize")
    t0 = time.perf_counter()
    model.optimize()
    seconds = time.perf_counter() - t0
    st = model.getStatus()
    if st == "infeasible":
        return PeerResult("infeasible", None, None, seconds)
    if model.getNSols() == 0:
        status = "time_limit" if st == "timelimit" else f"error: {st}"
        return PeerResult(status, None, None, seconds)
    X = np.array([[round(model.getVal(x[m][s])) for s in range(S)] for m in range(M)])
    status = "optimal" if st == "optimal" else "time_limit"
    return PeerResult(status, float(model.getObjVal()), X, seconds, float(model.getDualbound()))


def solve_scip_lexicographic(Q, N, Y, weights=None, must=None, objective="mismatch",
                             mode: str = "auto", time_limit_s: float = 60.0,
                             rel: float = 1e-7) -> tuple[str, list[float], np.ndarray | None]:
    """SCIP on lexicographic.py's program, level by level, each level a convex MIQP in the
    one-hot form (d = Σ_r z^r ŷ^(r) − Qᵀx, exact for binary z) with the levels before it as
    constraints: (status, per level its optimum, X).  In auto mode the strict program comes
    first; a shortfall level whose tasks can all be met (within the shared tolerance)
    becomes those rows, as there.  Independent of lexicographic.py (SCIP's own search)."""
    import pyscipopt

    from coalition_fleet.allocation.requirements import tolerance

    Q, N = np.asarray(Q, float), np.asarray(N, np.int64)
    Y = [np.atleast_2d(np.asarray(y, float)) for y in Y]
    S, U = Q.shape
    M = len(Y)
    wt = np.ones(M) if weights is None else np.asarray(weights, float)
    tol = tolerance(Q, Y)
    levels = []
    if must is not None and np.any(must):
        levels.append(("shortfall", np.asarray(must, bool)))
    if objective == "shortfall-first":
        levels.append(("shortfall", np.ones(M, bool)))
    levels.append(("mismatch", np.ones(M, bool)))
    fixed: list[tuple] = []  # ("met", tasks) or (kind, tasks, value)

    def model_with(goal):
        """A SCIP model with the constraints so far, minimising `goal` (None: feasibility)."""
        model = pyscipopt.Model()
        model.hideOutput()
        model.setParam("limits/time", float(time_limit_s))
        model.setParam("limits/gap", 1e-10)
        model.setParam("limits/absgap", 1e-12)
        x = [[model.addVar(vtype="I", lb=0, ub=int(N[s])) for s in range(S)] for m in range(M)]
        d = []
        for m, Ym in enumerate(Y):
            z = [model.addVar(vtype="B") for _ in range(Ym.shape[0])]
            model.addCons(pyscipopt.quicksum(z) == 1)
            d.append([pyscipopt.quicksum(float(Ym[r, u]) * z[r] for r in range(len(z)))
                      - pyscipopt.quicksum(float(Q[s, u]) * x[m][s] for s in range(S))
                      for u in range(U)])
        for s in range(S):
            model.addCons(pyscipopt.quicksum(x[m][s] for m in range(M)) <= int(N[s]))

        def value(kind, tasks):
            terms = []
            for m in np.flatnonzero(tasks):
                for u in range(U):
                    if kind == "shortfall":
                        v = model.addVar(lb=0.0)
                        model.addCons(v >= d[m][u])
                    else:
                        v = model.addVar(lb=None)
                        model.addCons(v == d[m][u])
                    terms.append((float(wt[m]), v))
            t = model.addVar(lb=0.0)
            model.addCons(t >= pyscipopt.quicksum(c * v * v for c, v in terms))
            return t

        for f in fixed:
            if f[0] == "met":
                for m in np.flatnonzero(f[1]):
                    for u in range(U):
                        model.addCons(d[m][u] <= tol)
            else:
                model.addCons(value(f[0], f[1]) <= f[2] * (1 + rel) + rel * 1e-3)
        if goal is not None:
            model.setObjective(value(*goal), "minimize")
        model.optimize()
        st = model.getStatus()
        if st == "infeasible" or model.getNSols() == 0:
            return st, None, None
        X = np.array([[round(model.getVal(x[m][s])) for s in range(S)] for m in range(M)])
        return st, (model.getObjVal() if goal is not None else 0.0), X

    if mode == "auto":
        fixed.append(("met", np.ones(M, bool)))
        st, v, X = model_with(("mismatch", np.ones(M, bool)))
        if X is not None:
            return ("optimal" if st == "optimal" else st,
                    [0.0 if k == "shortfall" else float(v) for k, _ in levels], X)
        fixed.clear()
    out, X, status = [], None, "optimal"
    for kind, tasks in levels:
        if kind == "shortfall":
            fixed.append(("met", tasks))
            st, _, Xm = model_with(None)
            if Xm is not None:
                out.append(0.0)
                X = Xm
                continue
            fixed.pop()
        st, v, Xm = model_with((kind, tasks))
        if Xm is None:
            return st, out, X
        if st != "optimal":
            status = st
        out.append(float(v))
        X = Xm
        fixed.append((kind, tasks, float(v)))
    return status, out, X


def solve_gurobi(Q, N, Y, strict: bool, time_limit_s: float = 60.0,
                 form: str = "hull", defaults: bool = False) -> PeerResult:
    """Gurobi single-threaded with the 1e-9 gaps `allocate` proves (like for like), or with
    its own default settings (`defaults`: every core, relative MIP gap 1e-4)."""
    import gurobipy as gp

    S, U = Q.shape
    M = len(Y)
    try:
        env = gp.Env(empty=True)
        env.setParam("OutputFlag", 0)
        env.start()
        model = gp.Model(env=env)
        model.Params.TimeLimit = float(time_limit_s)
        if not defaults:
            model.Params.MIPGap = 1e-9
            model.Params.MIPGapAbs = 1e-9
            model.Params.Threads = 1
        model.Params.DualReductions = 0  # so that infeasible is reported as INFEASIBLE
        x = model.addVars(M, S, vtype=gp.GRB.INTEGER, lb=0, ub={(m, s): int(N[s]) for m in range(M)
                                                                 for s in range(S)})
        obj = gp.QuadExpr()
        for m, Ym in enumerate(Y):
            P = Ym.shape[0]
            z = model.addVars(P, vtype=gp.GRB.BINARY)
            model.addConstr(z.sum() == 1)
            if form == "onehot":
                for u in range(U):
                    e = gp.quicksum(float(Q[s, u]) * x[m, s] for s in range(S)) \
                        - gp.quicksum(float(Ym[r, u]) * z[r] for r in range(P))
                    if strict:
                        model.addConstr(e >= 0)
                    obj += e * e
            elif form == "hull":
                w = model.addVars(P, S, lb=0.0)
                for s in range(S):
                    model.addConstr(x[m, s] == gp.quicksum(w[r, s] for r in range(P)))
                    for r in range(P):
                        model.addConstr(w[r, s] <= float(N[s]) * z[r])
                for r in range(P):
                    for u in range(U):
                        e = gp.quicksum(float(Q[s, u]) * w[r, s] for s in range(S)) \
                            - float(Ym[r, u]) * z[r]
                        if strict:
                            model.addConstr(e >= 0)
                        obj += e * e
            else:
                t = model.addVar(lb=0.0)
                obj += t
                for r in range(P):
                    B = _big_m(Q, N, Ym[r])
                    d = [gp.quicksum(float(Q[s, u]) * x[m, s] for s in range(S)) - float(Ym[r, u])
                         for u in range(U)]
                    model.addQConstr(t >= gp.quicksum(di * di for di in d) - B * (1 - z[r]))
                    if strict:
                        for u in range(U):
                            model.addConstr(d[u] >= -float(Ym[r, u]) * (1 - z[r]))
        for s in range(S):
            model.addConstr(gp.quicksum(x[m, s] for m in range(M)) <= int(N[s]))
        model.setObjective(obj, gp.GRB.MINIMIZE)
        t0 = time.perf_counter()
        model.optimize()
        seconds = time.perf_counter() - t0
    except gp.GurobiError as exc:
        return PeerResult(f"error: {exc}", None, None, 0.0)
    if model.Status in (gp.GRB.INFEASIBLE, gp.GRB.INF_OR_UNBD):  # objective ≥ 0: not unbounded
        return PeerResult("infeasible", None, None, seconds)
    if model.SolCount == 0:
        return PeerResult("time_limit", None, None, seconds)
    X = np.array([[round(x[m, s].X) for s in range(S)] for m in range(M)])
    status = "optimal" if model.Status == gp.GRB.OPTIMAL else "time_limit"
    return PeerResult(status, float(model.ObjVal), X, seconds, float(model.ObjBound))
