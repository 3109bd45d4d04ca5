"""Must tasks and the shortfall-first objective: the program made lexicographic, solved exactly.

With task weights w_m, the shortfall of task m at x_m under its strategy r is
σ_m = ‖max(0, ŷ_m^(r) − Qᵀx_m)‖² and its mismatch is the paper's e_m = ‖ŷ_m^(r) − Qᵀx_m‖².
The program is a list of levels, each minimised among the optima of the ones before it:

    1. (any must task)     Σ_{m must} w_m σ_m: every must task met (`requirements.met`) when
                           the team can meet them all together, else their least shortfall;
    2. (shortfall-first)   Σ_m w_m σ_m: every shortfall the team can close, closed;
    3.                     Σ_m w_m e_m: the paper's objective, among those optima.

Algorithm 1 comes first: when the team can meet every requirement (the strict program,
solved by `solver.allocate`), every level before the last is 0 at its optimum and the strict
program's optimum is the lexicographic one, so it is returned.  Otherwise (proved
infeasible, or no strict point within half the budget in auto mode) the levels are solved
here in turn.

Each level is a convex integer program: every σ_m and e_m is a sum of convex functions of
d_mu = Σ_r z_m^r ŷ_mu^(r) − (Qᵀx_m)_u, linear in the counts x and the one-hot strategy
choice z.  It is solved by outer approximation (Duran & Grossmann): a MILP (highspy's HiGHS,
silent; scipy's copy prints debugging lines on these models) over
(x, z) whose epigraph variables t_mu ≥ φ(d_mu) carry tangents of φ; at each MILP optimum the
tangents are made exact there, and the search ends when the MILP's bound reaches the best
point's true value.  Every (x, z) is integer, so a point the MILP returns a second time is
optimal: the search is finite and exact, to the relative tolerance `LEX_GAP`.  An earlier
level's optimum v enters as the constraint Σ w t ≤ v (1 + LEX_GAP) over its own tangents,
made exact in the same way at any point that would break it.  A level whose tasks can all be
met enters as the linear rows "met" (within `requirements.tolerance`) instead.

Measured in docs/solver.md ("Weights, must and shortfall-first").  Pure: no Zenoh here.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass

import highspy
import numpy as np
from scipy.sparse import csc_matrix

from coalition_fleet.allocation.incumbent import _Rows
from coalition_fleet.allocation.node_lp import highs_model
from coalition_fleet.allocation.requirements import FEAS_TOL, met, unit

_OPTIMAL = highspy.HighsModelStatus.kOptimal
_INFEASIBLE = highspy.HighsModelStatus.kInfeasible
_CUT_OFF = highspy.HighsModelStatus.kObjectiveBound
LEX_GAP = 1e-7  # a level is optimal when its bound is within this (relative) of its best value
GRID = 7  # first tangents per epigraph, spread over d's range
MAX_ROUNDS = 5000  # outer-approximation rounds in all (each is one MILP and counts one node)


@dataclass(frozen=True)
class Level:
    """One objective of the lexicographic program: `kind` is "shortfall" or "mismatch" over
    the tasks of `tasks` (bool, M)."""

    name: str
    kind: str
    tasks: np.ndarray


def levels_of(M: int, must: np.ndarray | None, objective: str) -> list[Level]:
    """The levels of the program (module docstring) for these must flags and objective."""
    out = []
    if must is not None and must.any():
        out.append(Level("must shortfall", "shortfall", must.copy()))
    if objective == "shortfall-first":
        out.append(Level("shortfall", "shortfall", np.ones(M, bool)))
    out.append(Level("mismatch", "mismatch", np.ones(M, bool)))
    return out


def level_value(level: Level, X: np.ndarray, strategy: np.ndarray, Q: np.ndarray,
                Y: list[np.ndarray], w: np.ndarray) -> float:
    """The level's objective at the allocation (X, strategy)."""
    D = np.array([Y[m][int(strategy[m])] for m in range(len(Y))]) - X @ Q
    if level.kind == "shortfall":
        D = np.maximum(D, 0.0)
    return float(((D * D).sum(axis=1) * w * level.tasks).sum())


class _Master:
    """The outer-approximation MILP over (x, z, t): rows kept, re-solved with each new cut."""

    def __init__(self, Q, N, Y, w, levels: list[Level], tol: float) -> None:
        self.Q, self.N, self.Y, self.w, self.levels, self.tol = Q, N, Y, w, levels, tol
        M, (S, U) = len(Y), Q.shape
        self.M, self.S, self.U = M, S, U
        self.nx = M * S
        self.z0 = np.cumsum([0] + [Ym.shape[0] for Ym in Y])[:-1] + self.nx
        self.nz = sum(Ym.shape[0] for Ym in Y)
        self.t0 = self.nx + self.nz  # level k's t_mu at t0 + k·M·U + m·U + u
        self.n = self.t0 + len(levels) * M * U
        self.rows = _Rows()
        for s in range(S):  # Σ_m x_m ≤ N
            self.rows.add([m * S + s for m in range(M)], [1.0] * M, -np.inf, float(N[s]))
        for m, Ym in enumerate(Y):  # one strategy per task
            self.rows.add(list(range(self.z0[m], self.z0[m] + Ym.shape[0])),
                          [1.0] * Ym.shape[0], 1.0, 1.0)
        self.reach = N @ Q
        self.cuts: set[tuple] = set()
        for k, level in enumerate(levels):
            for m in np.flatnonzero(level.tasks):
                for u in range(U):
                    hi = float(Y[m][:, u].max())
                    lo = float(Y[m][:, u].min()) - float(self.reach[u])
                    grid = np.linspace(lo, hi, GRID) if level.kind == "mismatch" else \
                        np.linspace(0.0, max(hi, 0.0), GRID)[1:]
                    for a in grid:
                        self.cut(k, m, u, float(a))

    def _d(self, m: int, u: int) -> tuple[list[int], list[float]]:
        """d_mu = Σ_r z_m^r ŷ_mu^(r) − Σ_s Q_su x_ms, as (columns, coefficients)."""
        P = self.Y[m].shape[0]
        cols = list(range(self.z0[m], self.z0[m] + P)) + [m * self.S + s for s in range(self.S)]
        vals = list(self.Y[m][:, u]) + list(-self.Q[:, u])
        return cols, vals

    def cut(self, k: int, m: int, u: int, a: float) -> None:
        """t_mu ≥ φ(a) + φ'(a)(d − a) for level k's φ (d² or max(0, d)²)."""
        if self.levels[k].kind == "shortfall":
            a = max(a, 0.0)
            if a == 0.0:
                return  # t ≥ 0 is its bound
        key = (k, m, u, round(a, 12))
        if key in self.cuts:
            return
        self.cuts.add(key)
        cols, vals = self._d(m, u)
        t = self.t0 + (k * self.M + m) * self.U + u
        self.rows.add([t] + cols, [1.0] + [-2.0 * a * v for v in vals], -a * a, np.inf)

    def met(self, tasks: np.ndarray) -> None:
        """Rows: each task of `tasks` meets its strategy within the tolerance."""
        for m in np.flatnonzero(tasks):
            for u in range(self.U):
                cols, vals = self._d(m, u)
                self.rows.add(cols, vals, -np.inf, self.tol)

    def at_most(self, k: int, value: float) -> None:
        """Level k's weighted sum of epigraphs at most `value`."""
        cols, vals = self._objective(k)
        self.rows.add(cols, vals, -np.inf, value)

    def _objective(self, k: int) -> tuple[list[int], list[float]]:
        cols, vals = [], []
        for m in np.flatnonzero(self.levels[k].tasks):
            base = self.t0 + (k * self.M + m) * self.U
            cols += list(range(base, base + self.U))
            vals += [float(self.w[m])] * self.U
        return cols, vals

    def solve(self, k: int | None, node_limit: float, seconds: float,
              cutoff: float = np.inf):
        """Minimise level k (None: any point meeting the rows), among points whose MILP value
        is below `cutoff` (the best point's true value, less the tolerance: HiGHS prunes by
        it).  Returns (status, X, strategy, bound, HiGHS nodes); status "optimal",
        "infeasible" (no point below the cutoff either) or "stopped"."""
        c = np.zeros(self.n)
        if k is not None:
            cols, vals = self._objective(k)
            c[cols] = vals
        integer = np.r_[np.ones(self.nx + self.nz, bool), np.zeros(self.n - self.t0, bool)]
        upper = np.r_[np.tile(self.N.astype(float), self.M), np.ones(self.nz),
                      np.full(self.n - self.t0, highspy.kHighsInf)]
        rows = self.rows.constraint(self.n)
        A = csc_matrix(rows.A)
        inf = highspy.kHighsInf
        h = highs_model(c, A, np.where(np.isfinite(rows.lb), rows.lb, -inf),
                        np.where(np.isfinite(rows.ub), rows.ub, inf), np.zeros(self.n), upper,
                        max(seconds, 1e-3), integer)
        h.setOptionValue("mip_rel_gap", 0.0)
        h.setOptionValue("mip_abs_gap", 0.0)
        if np.isfinite(node_limit):
            h.setOptionValue("mip_max_nodes", int(max(node_limit, 1)))
        if np.isfinite(cutoff):
            h.setOptionValue("objective_bound", float(cutoff))
        h.run()
        status, info = h.getModelStatus(), h.getInfo()
        nodes = int(max(info.mip_node_count, 0))
        if status in (_INFEASIBLE, _CUT_OFF):
            return "infeasible", None, None, np.inf, nodes
        if info.primal_solution_status != 2:  # no feasible point (stopped)
            return "stopped", None, None, 0.0, nodes
        x = np.asarray(h.getSolution().col_value)
        X = np.rint(x[:self.nx]).reshape(self.M, self.S).astype(np.int64)
        strategy = np.array([int(np.argmax(x[self.z0[m]:self.z0[m] + Ym.shape[0]]))
                             for m, Ym in enumerate(self.Y)], np.int64)
        optimal = status == _OPTIMAL
        dual = float(info.mip_dual_bound)
        bound = dual if np.isfinite(dual) else \
            float(info.objective_function_value) if optimal else 0.0
        return ("optimal" if optimal else "stopped"), X, strategy, bound, nodes

    def tighten(self, X: np.ndarray, strategy: np.ndarray, upto: int) -> None:
        """Tangents exact at (X, strategy) for levels 0..upto."""
        D = np.array([self.Y[m][int(strategy[m])] for m in range(self.M)]) - X @ self.Q
        for k in range(upto + 1):
            for m in np.flatnonzero(self.levels[k].tasks):
                for u in range(self.U):
                    self.cut(k, m, u, float(D[m, u]))


@dataclass
class LexResult:
    """The lexicographic search's answer, in scaled units."""

    status: str  # "optimal" | "node_limit" | "time_limit" | "cancelled"
    X: np.ndarray
    strategy: np.ndarray
    values: list[float]  # per level, its value at X
    bounds: list[float]  # per level, a lower bound on its optimum (given the levels before)
    met_levels: list[bool]  # per level: its tasks all met (entered as rows)
    nodes: int


def solve_levels(Q: np.ndarray, N: np.ndarray, Y: list[np.ndarray], w: np.ndarray,
                 levels: list[Level], deadline: float, node_limit: float,
                 cancel=None, on_point=None, unmet: bool = False) -> LexResult:
    """The levels, in turn, by outer approximation (module docstring), on scaled data.
    `unmet`: the strict program is known infeasible, so a level over every task need not
    ask whether they can all be met."""
    tol = FEAS_TOL  # scaled data: the unit is 1
    master = _Master(Q, N, Y, w, levels, tol)
    M, S = len(Y), Q.shape[0]
    X, strategy = np.zeros((M, S), np.int64), np.zeros(M, np.int64)  # feasible for level 0
    values, bounds, met_levels = [], [], []
    nodes = rounds = 0

    def stopped() -> str | None:
        if cancel is not None and cancel():
            return "cancelled"
        if nodes >= node_limit or rounds >= MAX_ROUNDS:
            return "node_limit"
        if time.perf_counter() > deadline:
            return "time_limit"
        return None

    def finish(status: str) -> LexResult:
        vals = [level_value(lv, X, strategy, Q, Y, w) for lv in levels]
        full = bounds + [0.0] * (len(levels) - len(bounds))
        return LexResult(status, X, strategy, vals, full, met_levels, nodes)

    for k, level in enumerate(levels):
        if level.kind == "shortfall" and not (unmet and level.tasks.all()):
            # can every task of the level be met?  Rows, if so
            trial = copy.copy(master)  # the rows so far, and the level's own "met" rows
            trial.rows, trial.cuts = _copy_rows(master.rows), set(master.cuts)
            trial.met(level.tasks)
            status, Xm, sm, _, used = trial.solve(None, node_limit - nodes,
                                                  deadline - time.perf_counter())
            nodes += used + 1
            if status == "optimal" and _meets(Xm, sm, Q, Y, level.tasks, tol):
                master.met(level.tasks)
                X, strategy = Xm, sm
                values.append(0.0)
                bounds.append(0.0)
                met_levels.append(True)
                if on_point is not None:
                    on_point(X, strategy)
                continue
            if status == "stopped":
                return finish(stopped() or "node_limit")
        met_levels.append(False)
        best = level_value(level, X, strategy, Q, Y, w)  # the level before's point is feasible
        bound = 0.0
        seen: set[bytes] = set()
        while True:
            why = stopped()
            if why is not None:
                bounds.append(bound)
                return finish(why)
            rounds += 1
            cutoff = best - LEX_GAP * max(1.0, abs(best))
            status, Xm, sm, lb, used = master.solve(k, node_limit - nodes,
                                                    deadline - time.perf_counter(), cutoff)
            nodes += used + 1
            if status == "infeasible":  # nothing below the cutoff: the best point is optimal
                bound = best
                break
            if Xm is None:
                continue
            bound = max(bound, lb)
            key = Xm.tobytes() + sm.tobytes()
            # the rows the MILP kept hold here by the shared rule, not only to HiGHS's
            # feasibility tolerance
            ok = all(_meets(Xm, sm, Q, Y, levels[j].tasks, tol) if met_levels[j] else
                     level_value(levels[j], Xm, sm, Q, Y, w) <= values[j] * (1 + LEX_GAP)
                     + LEX_GAP * 1e-3 for j in range(k))
            v = level_value(level, Xm, sm, Q, Y, w)
            if ok and v < best:
                best, X, strategy = v, Xm, sm
                if on_point is not None:
                    on_point(X, strategy)
            if status == "optimal" and (best - bound <= LEX_GAP * max(1.0, abs(best))
                                        or key in seen):
                bound = min(max(bound, best if key in seen else bound), best)
                break
            seen.add(key)
            master.tighten(Xm, sm, k)
        values.append(best)
        bounds.append(bound)
        master.at_most(k, best * (1 + LEX_GAP) + LEX_GAP * 1e-3)
    return finish("optimal")


def _meets(X: np.ndarray, strategy: np.ndarray, Q: np.ndarray, Y: list[np.ndarray],
           tasks: np.ndarray, tol: float) -> bool:
    """Every task of `tasks` meets its strategy at X (`requirements.met`)."""
    return all(met(X[m] @ Q, Y[m][int(strategy[m])], tol) for m in np.flatnonzero(tasks))


def lex_key(a) -> tuple[float, ...]:
    """What ranks two allocations or incumbents of one program: their level values in order
    (a lexicographic program's), else their objective alone."""
    levels = getattr(a, "levels", ())
    values = tuple(v[1] if isinstance(v, tuple) else v for v in levels)
    return values or (a.objective,)


def better(new, old, threshold: float = 0.0) -> bool:
    """Whether `new` (an Allocation or Incumbent) ranks before `old` by more than
    `threshold` (relative) at the first level where they differ beyond LEX_GAP."""
    kn, ko = lex_key(new), lex_key(old)
    if len(kn) != len(ko):  # one from the strict program (no levels): by objective
        kn, ko = (new.objective,), (old.objective,)
    for n, o in zip(kn, ko):
        if abs(n - o) <= LEX_GAP * max(1.0, abs(o)):
            continue
        return o - n > threshold * max(abs(o), 1e-12)
    return False


def _copy_rows(rows: _Rows) -> _Rows:
    out = _Rows()
    out.rows, out.cols, out.vals = list(rows.rows), list(rows.cols), list(rows.vals)
    out.lo, out.hi = list(rows.lo), list(rows.hi)
    return out


def allocate_lexicographic(Q, N, Y, mode, time_limit_s, node_limit, on_incumbent, cancel,
                           weights, must, objective):
    """`solver.allocate` for must tasks or the shortfall-first objective (module docstring).

    Inputs are checked by the caller.  Returns an `Allocation` whose `objective` is the
    weighted mismatch (the last level) and whose `levels` has each level's value and bound
    in original units.
    """
    from coalition_fleet.allocation.solver import Allocation, Incumbent, allocate

    t0 = time.perf_counter()
    Q = np.asarray(Q, float)
    N = np.asarray(N, np.int64)
    Y = [np.atleast_2d(np.asarray(Ym, float)) for Ym in Y]
    M = len(Y)
    w = np.ones(M) if weights is None else np.asarray(weights, float)
    seconds = np.inf if time_limit_s is None else float(time_limit_s)
    limit = np.inf if node_limit is None else float(node_limit)
    levels = levels_of(M, must, objective)
    notes: list[str] = []
    nodes = qps = 0
    proved_unmet = False  # the strict program proved infeasible
    if mode in ("auto", "strict"):
        # Algorithm 1's strict program first: if the team can meet every requirement, its
        # optimum is the lexicographic one (every level before the last is 0 there)
        share = 0.5 if mode == "auto" else 1.0
        first = allocate(Q, N, Y, "strict",
                         None if time_limit_s is None else seconds * share,
                         None if node_limit is None else max(1, int(limit * share)),
                         on_incumbent, cancel, weights=weights)
        if first.X is not None or mode == "strict" or first.status == "cancelled":
            first.levels = [(lv.name, 0.0 if lv.kind == "shortfall" else first.objective,
                             0.0 if lv.kind == "shortfall" else first.bound) for lv in levels]
            first.solve_time_s = time.perf_counter() - t0
            return first
        nodes, qps = first.nodes, first.qp_solves
        if first.status == "infeasible":
            proved_unmet = True
            notes.append("requirements cannot all be met by this team: solved level by level "
                         f"({', '.join(lv.name for lv in levels)})")
        else:
            notes.append("no allocation meeting every requirement found within half the "
                         "limit: solved level by level")
    sigma = unit(Q, Y)
    Qs, Ys = Q / sigma, [Ym / sigma for Ym in Y]

    def report(X: np.ndarray, strategy: np.ndarray) -> None:
        if on_incumbent is not None:
            values = tuple(level_value(lv, X, strategy, Q, Y, w) for lv in levels)
            on_incumbent(Incumbent(X.astype(np.int64), strategy, values[-1], True,
                                   nodes, time.perf_counter() - t0, values))

    res = solve_levels(Qs, N, Ys, w, levels, t0 + seconds, limit - nodes, cancel, report,
                       unmet=proved_unmet)
    nodes += res.nodes
    values = [level_value(lv, res.X, res.strategy, Q, Y, w) for lv in levels]
    bounds = [min(b * sigma ** 2, v) for b, v in zip(res.bounds, values)]
    if must is not None and not res.met_levels[0]:
        notes.append("the must tasks cannot all be met by this team: their shortfall is "
                     "least")
    alloc = Allocation(res.status, True, res.X, res.strategy, values[-1], bounds[-1], nodes,
                       qps, time.perf_counter() - t0, notes)
    alloc.levels = [(lv.name, v, b) for lv, v, b in zip(levels, values, bounds)]
    return alloc
