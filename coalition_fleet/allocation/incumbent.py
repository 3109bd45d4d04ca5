"""Integer solutions for the branch-and-bound: exact evaluation, rounding and local search.

Given integer counts X the best strategy of each task is a lookup, so the program's objective
(eq. opt) at X is Σ_m min_r ‖ŷ_m^(r) − Qᵀx_m‖², the minimum taken over the strategies whose
requirements Qᵀx_m meets (eq. desired-task-req) in strict mode.
"""

from __future__ import annotations

import heapq
import time

import numpy as np

SHORTFALL_PRICE = 1e4  # per squared unit of unmet requirement, in the solver's scaled units
CHUNK = 1 << 20  # numbers in one batch of differences (8 MiB): bounds the heuristics' memory


class Evaluator:
    """The objective at integer points, over every strategy of every task."""

    def __init__(self, Q: np.ndarray, Y: list[np.ndarray], strict: bool, ftol: float,
                 weights: np.ndarray | None = None) -> None:
        self.Q, self.Y, self.strict, self.ftol = Q, Y, strict, ftol
        # w_m of Σ_m w_m‖ŷ_m − Qᵀx_m‖² (docs/solver.md, "Weights, must and shortfall-first");
        # None is every weight 1, the paper's program, computed exactly as it always was
        self.weights = None if weights is None else np.asarray(weights, float)
        # Every task's strategies in one M×P×U block, short ones padded with rows at +inf
        # (never the best, never met), so that a whole allocation is scored in one batch:
        # the solver scores one or two points per node, and a loop over tasks was most of it.
        P = max((Ym.shape[0] for Ym in Y), default=0)
        self._Y = np.full((len(Y), P, Q.shape[1]), np.inf)
        for m, Ym in enumerate(Y):
            self._Y[m, :Ym.shape[0]] = Ym
        # one task with one strategy (a pair's tree, which scores a point or two a node)
        self._pair = Y[0][0] if len(Y) == 1 and Y[0].shape[0] == 1 else None

    def _rows(self, m: int, xs: np.ndarray):
        """xs (K×S) in chunks whose K×P×U differences stay within CHUNK numbers: a
        neighbourhood at 64 species and 256 strategies is otherwise a 277 MB temporary."""
        xs = np.atleast_2d(xs)
        step = max(1, CHUNK // max(1, self.Y[m].size))
        if len(xs) <= step:  # one batch (the usual case): no slicing
            yield self.Y[m][None, :, :] - (xs @ self.Q)[:, None, :]
            return
        for i in range(0, len(xs), step):
            traits = xs[i:i + step] @ self.Q  # K×U
            yield self.Y[m][None, :, :] - traits[:, None, :]  # K×P×U

    def costs(self, m: int, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cost and best strategy of task m for each row of xs (K×S); inf where none is met."""
        out = []
        for D in self._rows(m, xs):
            err = np.einsum("kpu,kpu->kp", D, D)
            if self.strict:
                err = np.where((D <= self.ftol).all(axis=2), err, np.inf)
            out.append(err)
        err = np.concatenate(out)
        r = err.argmin(axis=1)
        cost = err[np.arange(len(r)), r]
        return (cost if self.weights is None else cost * self.weights[m]), r

    def merit(self, m: int, xs: np.ndarray) -> np.ndarray:
        """What the heuristics descend on: the cost plus a heavy price on unmet requirements.

        Finite everywhere, so a search that starts from an allocation missing requirements
        (strict mode) is led towards one meeting them instead of being stuck at inf.
        """
        out = [self._merit(D) for D in self._rows(m, xs)]
        merit = out[0] if len(out) == 1 else np.concatenate(out)
        return merit if self.weights is None else merit * self.weights[m]

    def _merit(self, D: np.ndarray) -> np.ndarray:
        err = np.einsum("kpu,kpu->kp", D, D)
        if self.strict:
            short = np.maximum(D - self.ftol, 0.0)
            err = err + SHORTFALL_PRICE * np.einsum("kpu,kpu->kp", short, short)
        return err.min(axis=1)

    def total(self, X: np.ndarray) -> tuple[float, np.ndarray]:
        """The objective at X (M×S) and the best strategy of each task (inf if one has none)."""
        D = self._Y - (X @ self.Q)[:, None, :]  # M×P×U
        err = np.einsum("mpu,mpu->mp", D, D)
        if self.strict:
            err = np.where((D <= self.ftol).all(axis=2), err, np.inf)
        r = err.argmin(axis=1)
        cost = err[np.arange(len(r)), r]
        return float((cost if self.weights is None else cost * self.weights).sum()), r

    def score(self, X: np.ndarray) -> tuple[float, float]:
        """(objective, merit) of one allocation X (M×S), in one batch over the tasks."""
        if self.weights is not None:
            return self._weighted_score(X)
        if self._pair is not None:
            d = self._pair - X[0] @ self.Q
            err = float(d @ d)
            if not self.strict:
                return err, err
            short = np.maximum(d - self.ftol, 0.0)
            value = np.inf if (d > self.ftol).any() else err
            return value, err + SHORTFALL_PRICE * float(short @ short)
        D = self._Y - (X @ self.Q)[:, None, :]  # M×P×U
        err = np.einsum("mpu,mpu->mp", D, D)
        if not self.strict:
            value = float(err.min(axis=1).sum())
            return value, value
        short = np.maximum(D - self.ftol, 0.0)
        met = ~(short > 0).any(axis=2)
        value = float(np.where(met, err, np.inf).min(axis=1).sum())
        merit = float((err + SHORTFALL_PRICE * np.einsum("mpu,mpu->mp", short, short))
                      .min(axis=1).sum())
        return value, merit

    def _weighted_score(self, X: np.ndarray) -> tuple[float, float]:
        """`score` with task weights: each task's cost and merit times w_m."""
        D = self._Y - (X @ self.Q)[:, None, :]  # M×P×U
        err = np.einsum("mpu,mpu->mp", D, D)
        if not self.strict:
            value = float((err.min(axis=1) * self.weights).sum())
            return value, value
        short = np.maximum(D - self.ftol, 0.0)
        met = ~(short > 0).any(axis=2)
        value = float((np.where(met, err, np.inf).min(axis=1) * self.weights).sum())
        merit = float(((err + SHORTFALL_PRICE * np.einsum("mpu,mpu->mp", short, short))
                       .min(axis=1) * self.weights).sum())
        return value, merit


def repair(X: np.ndarray, N: np.ndarray, ev: Evaluator) -> np.ndarray:
    """Make Σ_m x_m ≤ N by removing, one at a time, the robot whose loss costs least.

    A task's merit after losing k robots of species s is computed for every k in one batch,
    so each over-used species costs one evaluation per task however many robots go.
    """
    X = np.clip(X, 0, N[None, :]).astype(np.int64)
    over = np.flatnonzero(X.sum(axis=0) > N)
    for s in over:
        excess = int(X[:, s].sum() - N[s])
        curves = []  # per task: merit after removing 0, 1, ... robots of species s
        for m in range(X.shape[0]):
            k = np.arange(min(int(X[m, s]), excess) + 1)
            rows = np.repeat(X[m][None, :], len(k), axis=0)
            rows[:, s] -= k
            curves.append(ev.merit(m, rows))
        curves = [c.tolist() for c in curves]
        taken = [0] * X.shape[0]
        heap = [(c[1] - c[0], m) for m, c in enumerate(curves) if len(c) > 1]
        heapq.heapify(heap)
        for _ in range(excess):  # the cheapest next removal, task by task
            _, m = heapq.heappop(heap)
            taken[m] += 1
            c, t = curves[m], taken[m]
            if t + 1 < len(c):
                heapq.heappush(heap, (c[t + 1] - c[t], m))
        X[:, s] -= np.array(taken, np.int64)
    return X


def local_search(X: np.ndarray, N: np.ndarray, ev: Evaluator, max_moves: int = 200,
                 tol: float = 1e-12, deadline: float = np.inf) -> tuple[np.ndarray, float]:
    """Best-improvement descent on the merit over add, remove, swap-species and
    move-between-tasks steps; returns the point and its exact objective.

    Each task's neighbourhood is evaluated in one batch and kept (as rows of arrays over all
    tasks) until the task changes, so a step costs one or two batches and a few array
    reductions whatever the number of tasks: a step of the earlier loop over tasks cost
    about 0.2 ms on the paper's design, most of it Python.
    """
    X = X.copy()
    if time.perf_counter() > deadline:  # even the first neighbourhoods cost: at 32 tasks ×
        return X, ev.total(X)[0]  # 64 species they are 135,000 evaluations
    # From a strict point, descend on the objective itself (inf where a requirement is
    # unmet), so that every step keeps every requirement met.  On the merit, whose price
    # of a small shortfall is small in scaled units, the descent from the feasibility MILP's
    # points of fleet-scale teams ended just short of a requirement every time, and the
    # caller then kept the unpolished point (ten times the optimum).
    keep_met = ev.strict and bool(np.isfinite(ev.total(X)[0]))
    merit = (lambda m, xs: ev.costs(m, xs)[0]) if keep_met else ev.merit
    M, S = X.shape
    eye = np.eye(S, dtype=np.int64)
    swap_shift = (eye[None, :, :] - eye[:, None, :]).reshape(S * S, S)  # row a·S+b: a → b
    # the neighbours of x are x + shifts: itself, one more, one less, one swapped; rows that
    # take a robot the task does not have are evaluated but never chosen (masked below)
    shifts = np.vstack([np.zeros((1, S), np.int64), eye, -eye, swap_shift])
    off_diagonal = ~np.eye(S, dtype=bool)
    cur = np.empty(M)
    add = np.empty((M, S))  # merit after adding one robot of species s to task m
    rem = np.empty((M, S))  # after removing one (inf where the task has none)
    swap = np.empty((M, S, S))  # after replacing one robot of species a by one of b

    def neighbourhood(m: int) -> None:
        x = X[m]
        v = merit(m, x + shifts)
        cur[m] = v[0]
        add[m] = v[1:1 + S]
        has = x > 0
        rem[m] = np.where(has, v[1 + S:1 + 2 * S], np.inf)
        swap[m] = np.where(has[:, None] & off_diagonal, v[1 + 2 * S:].reshape(S, S), np.inf)

    for m in range(M):
        neighbourhood(m)
    # Every candidate's gain in one vector, kinds in the order of preference: add (M·S),
    # remove (M·S), swap (M·S·S, row a·S+b: a → b), move (M·M·S, task a → task b); the first
    # smallest wins, so a later kind wins only when strictly better, as in a loop over the
    # moves.  One argmin instead of four, and no temporaries per kind: a step is a few array
    # operations on the paper's design, where they are most of the time.
    n_add, n_swap = M * S, M * S * S
    gains = np.empty(2 * n_add + n_swap + (M * M * S if M > 1 else 0))
    g_add = gains[:n_add].reshape(M, S)
    g_rem = gains[n_add:2 * n_add].reshape(M, S)
    g_swap = gains[2 * n_add:2 * n_add + n_swap].reshape(M, S, S)
    g_move = gains[2 * n_add + n_swap:].reshape(M, M, S) if M > 1 else None
    diagonal = np.arange(M)
    for _ in range(max_moves):
        if time.perf_counter() > deadline:
            break
        full = (N - X.sum(axis=0)) <= 0
        np.subtract(add, cur[:, None], out=g_add)
        np.subtract(rem, cur[:, None], out=g_rem)
        np.subtract(swap, cur[:, None, None], out=g_swap)
        if g_move is not None:  # from a: its removal's gain, to b: its addition's
            np.add(g_rem[:, None, :], g_add[None, :, :], out=g_move)
            g_move[diagonal, diagonal, :] = np.inf
        g_add[:, full] = np.inf  # no robot of that species left to add
        g_swap[:, :, full] = np.inf
        k = int(np.argmin(gains))
        if not gains[k] < -tol * (1.0 + float(np.abs(cur).sum())):
            break
        if k < n_add:
            step = [(k // S, eye[k % S])]
        elif k < 2 * n_add:
            k -= n_add
            step = [(k // S, -eye[k % S])]
        elif k < 2 * n_add + n_swap:
            m, a, b = np.unravel_index(k - 2 * n_add, (M, S, S))
            step = [(int(m), eye[b] - eye[a])]
        else:
            a, b, s = np.unravel_index(k - 2 * n_add - n_swap, (M, M, S))
            step = [(int(a), -eye[s]), (int(b), eye[s])]
        for m, d in step:
            X[m] += d
            neighbourhood(m)
    return X, ev.total(X)[0]


def greedy(N: np.ndarray, ev: Evaluator, order: list[int], deadline: float = np.inf
           ) -> np.ndarray:
    """Staff the tasks one after another from what is left, each by local search on its own.

    The union of the tasks' separate optima can ask for the team several times over; this
    builds an allocation that fits by construction, for the joint search to improve.
    """
    M, S = len(ev.Y), ev.Q.shape[0]
    X = np.zeros((M, S), np.int64)
    left = N.copy()
    for m in order:
        alone = Evaluator(ev.Q, [ev.Y[m]], ev.strict, ev.ftol)
        x, _ = local_search(np.zeros((1, S), np.int64), left, alone, max_moves=4 * int(N.sum()),
                            deadline=deadline)
        X[m] = x[0]
        left = left - x[0]
    return X


def pair_point(Q: np.ndarray, left: np.ndarray, y: np.ndarray, node_limit: int,
               time_limit_s: float = np.inf, cuts: int = 10) -> np.ndarray | None:
    """Counts x ≤ `left` meeting requirement y (Qᵀx ≥ y) with little overshoot, by MILP.

    The strict pair problem min ‖Qᵀx − y‖² has a continuous relaxation of value 0 whenever
    there are more species than traits, so neither QP bounds nor rounding see which integer
    points overshoot least: on the grid experiment's strict searches (8–10 species, 3 traits)
    the tree's allocations were 6–41 times worse than Gurobi's.  Each eᵤ² (e = Qᵀx − y ≥ 0)
    is replaced by the largest of `cuts` tangents, at 0 and geometrically spaced from a
    thousandth of the trait's largest species value to twice it (a good point overshoots by
    less than one robot's worth), and HiGHS searches the MILP for at most `node_limit` nodes.
    Returns None when HiGHS found no point.
    """
    from scipy.optimize import Bounds, LinearConstraint, milp

    S, U = Q.shape
    n = S + 2 * U  # x, then e, then t
    rows, lo, hi = [], [], []
    for u in range(U):  # Qᵀx − e = y
        row = np.zeros(n)
        row[:S], row[S + u] = Q[:, u], -1.0
        rows.append(row)
        lo.append(float(y[u]))
        hi.append(float(y[u]))
    for u in range(U):
        top = 2.0 * float(Q[:, u].max(initial=0.0))
        for a in ([0.0, *np.geomspace(top * 1e-3, top, cuts - 1)] if top > 0 else [0.0]):
            row = np.zeros(n)  # t ≥ 2a·e − a²
            row[S + U + u], row[S + u] = 1.0, -2.0 * a
            rows.append(row)
            lo.append(-a * a)
            hi.append(np.inf)
    c = np.r_[np.zeros(S + U), np.ones(U)]
    options = {"node_limit": int(node_limit), "disp": False}
    if np.isfinite(time_limit_s):
        options["time_limit"] = max(float(time_limit_s), 0.05)
    res = milp(c, constraints=LinearConstraint(np.array(rows), lo, hi),
               bounds=Bounds(np.zeros(n), np.r_[left.astype(float), np.full(2 * U, np.inf)]),
               integrality=np.r_[np.ones(S), np.zeros(2 * U)], options=options)
    if res.x is None:
        return None
    return np.rint(res.x[:S]).astype(np.int64)


def _remembered_point(Q: np.ndarray, left: np.ndarray, y: np.ndarray, node_limit: int,
                      deadline: float, memo: dict) -> np.ndarray | None:
    """`pair_point` within the robots `left`, kept in `memo` by (requirement, robots left): a
    node-bounded MILP gives the same point again, and the callers ask many of the same."""
    key = (y.tobytes(), left.tobytes())
    if key not in memo:
        remaining = deadline - time.perf_counter()
        if remaining <= 0:
            return None
        x = pair_point(Q, left, y, node_limit, remaining)
        memo[key] = None if x is None else np.minimum(np.maximum(x, 0), left)
    return memo[key]


def staffed_by_pairs(N: np.ndarray, ev: Evaluator, candidates: list[np.ndarray],
                     order: list[int], node_limit: int, deadline: float = np.inf,
                     memo: dict | None = None) -> np.ndarray | None:
    """Staff the tasks one after another (strict mode), each by `pair_point` over its
    candidate strategies from the robots the others left, keeping its cheapest strategy.

    Where robots are not scarce this lands close to the optimum; where they are, the order
    matters (the first tasks take what the later ones need), so callers try several.  A task
    that finds nothing left that meets it gets its best point from the whole team, and the
    result asks for more than the team has: the caller repairs it.  `memo`, shared between
    calls, keeps each (strategy, robots left) MILP's point: calls for several orders and
    patterns ask many of the same ones, and a node-bounded MILP gives the same point again.
    """
    memo = {} if memo is None else memo

    def point(y: np.ndarray, left: np.ndarray) -> np.ndarray | None:
        return _remembered_point(ev.Q, left, y, node_limit, deadline, memo)

    M, S = len(ev.Y), ev.Q.shape[0]
    X = np.zeros((M, S), np.int64)
    left = N.astype(np.int64).copy()
    for m in order:
        best, best_x = np.inf, None
        if time.perf_counter() > deadline:
            return None
        for y in candidates[m]:
            x = point(y, left)
            if x is None:
                continue
            cost = ev.costs(m, x[None, :])[0][0]
            if cost < best:
                best, best_x = cost, x
        if best_x is None:  # nothing left meets the task: its own best, for `repair` to fit
            for y in candidates[m]:
                x = point(y, N.astype(np.int64))
                cost = np.inf if x is None else ev.costs(m, x[None, :])[0][0]
                if cost < best:
                    best, best_x = cost, x
            if best_x is None:
                return None
            X[m] = best_x
            left = np.maximum(left - best_x, 0)
            continue
        X[m] = best_x
        left = left - best_x
    return X


def restaffed(X: np.ndarray, N: np.ndarray, ev: Evaluator, candidates: list[np.ndarray],
              node_limit: int, deadline: float = np.inf, memo: dict | None = None,
              sweeps: int = 8) -> tuple[np.ndarray, float]:
    """Block-coordinate descent over the tasks (strict mode): each task in turn is staffed
    again, by `pair_point` over its candidate strategies, from the robots the other tasks
    leave it, and the new coalition is kept when the whole allocation improves; local search
    follows each sweep; at most `sweeps` sweeps, until one changes nothing.  Returns the
    point and its exact objective.

    With more species than traits a better strict allocation often differs from a good one
    in many species of one task at once (the task's coalition chosen again whole), which one-
    and two-robot moves do not reach: on a stopped search of the grid experiment (10 species,
    3 tasks, 3 traits) the tree found its optimum at node 4,054 of 4,394, and this reached it
    from the search's first incumbent in 0.8 s.  `memo` is `staffed_by_pairs`'s.
    """
    memo = {} if memo is None else memo
    X = X.copy()
    value = ev.total(X)[0]
    for _ in range(sweeps):
        changed = False
        for m in range(len(X)):
            left = N - X.sum(axis=0) + X[m]
            for y in candidates[m]:
                if time.perf_counter() > deadline:
                    return X, value
                x = _remembered_point(ev.Q, left, y, node_limit, deadline, memo)
                if x is None or np.array_equal(x, X[m]):
                    continue
                trial = X.copy()
                trial[m] = x
                v = ev.total(trial)[0]
                if v < value * (1.0 - 1e-12):  # `left` is the others' leftover: unchanged
                    X, value, changed = trial, v, True
        Xd, v = local_search(X, N, ev, deadline=deadline)
        if v < value * (1.0 - 1e-12):
            X, value, changed = Xd, v, True
        if not changed:
            break
    return X, value


class _Rows:
    """The rows of a sparse linear constraint, one `add` a row (the MILPs below)."""

    def __init__(self) -> None:
        self.rows: list[int] = []
        self.cols: list[int] = []
        self.vals: list[float] = []
        self.lo: list[float] = []
        self.hi: list[float] = []

    def add(self, cs, vs, lower: float, upper: float) -> None:
        """The row lower ≤ Σ vs·x[cs] ≤ upper."""
        self.rows.extend([len(self.lo)] * len(cs))
        self.cols.extend(cs)
        self.vals.extend(vs)
        self.lo.append(lower)
        self.hi.append(upper)

    def constraint(self, n: int):
        """The rows over n variables, as scipy's LinearConstraint (CSR)."""
        from scipy.optimize import LinearConstraint
        from scipy.sparse import coo_matrix

        A = coo_matrix((self.vals, (self.rows, self.cols)), shape=(len(self.lo), n)).tocsr()
        return LinearConstraint(A, self.lo, self.hi)


def milp_point(Q: np.ndarray, N: np.ndarray, candidates: list[np.ndarray], strict: bool,
               node_limit: int, time_limit_s: float, cuts: int = 6) -> np.ndarray | None:
    """An allocation from a MILP (HiGHS) that approximates the program from below.

    With one-hot z_m over task m's candidate strategies, e_m = Qᵀx_m − Ŷ_mᵀz_m is exactly the
    mismatch of the strategy chosen, so Σ e² over linear constraints is the program itself;
    each e_mu² is replaced by the largest of `cuts` tangents (at 0 and at geometrically spaced
    points up to what the whole team could overshoot), which leaves a MILP.  Its best point
    within `node_limit` nodes is a start for local search, not a bound.  Candidates are
    typically the strategies the hull LP uses (`relaxation.hull_lp(weights=True)`): at fleet
    scale (8 tasks, 10 species) this found allocations 10–20 % better in 2 s than Gurobi's
    incumbents after 20 s (docs/solver.md).  Returns None when HiGHS found none.
    """
    from scipy.optimize import Bounds, milp

    S, U = Q.shape
    M = len(candidates)
    P = [Ym.shape[0] for Ym in candidates]
    nx, nz, ne = M * S, int(sum(P)), M * U
    zoff = np.cumsum([0, *P])
    x = np.arange(nx).reshape(M, S)
    z = [nx + zoff[m] + np.arange(P[m]) for m in range(M)]
    e = nx + nz + np.arange(ne).reshape(M, U)
    t = e + ne
    rows = _Rows()
    add = rows.add

    reach = N @ Q
    for m in range(M):
        for u in range(U):  # Qᵀx_m − Ŷ_mᵀz_m − e_m = 0
            add([*x[m], *z[m], e[m, u]], [*Q[:, u], *(-candidates[m][:, u]), -1.0], 0.0, 0.0)
        add(list(z[m]), [1.0] * P[m], 1.0, 1.0)  # one strategy
    for s in range(S):  # Σ_m x_m ≤ N
        add(list(x[:, s]), [1.0] * M, -np.inf, float(N[s]))
    for m in range(M):
        for u in range(U):
            top = max(float(reach[u]), 1e-6)
            points = [0.0, *np.geomspace(top * 1e-3, top, cuts - 1)]
            if not strict:
                low = max(float(candidates[m][:, u].max()), 1e-6)
                points += list(-np.geomspace(low * 1e-3, low, cuts - 1))
            for a in points:  # t ≥ 2a·e − a²
                add([t[m, u], e[m, u]], [1.0, -2.0 * a], -a * a, np.inf)
    n = nx + nz + 2 * ne
    c = np.zeros(n)
    c[t.ravel()] = 1.0
    e_lo = 0.0 if strict else -np.inf
    lb = np.r_[np.zeros(nx + nz), np.full(ne, e_lo), np.zeros(ne)]
    ub = np.r_[np.tile(N.astype(float), M), np.ones(nz), np.full(2 * ne, np.inf)]
    res = milp(c, constraints=rows.constraint(n), bounds=Bounds(lb, ub),
               integrality=np.r_[np.ones(nx + nz), np.zeros(2 * ne)],
               options={"node_limit": int(node_limit), "time_limit": max(time_limit_s, 0.1)})
    if res.x is None:
        return None
    return np.rint(res.x[:nx]).reshape(M, S).astype(np.int64)


def pattern_milp(Q: np.ndarray, N: np.ndarray, X: np.ndarray, targets: list[np.ndarray],
                 strict: bool, node_limit: int, time_limit_s: float,
                 cuts: int = 12) -> np.ndarray | None:
    """An allocation near-optimal for the strategies of an incumbent X, by MILP (HiGHS).

    With each task's strategy fixed (`targets[m]`, the requirement X's task m is scored by),
    e_m = Qᵀx_m − ŷ_m is linear in the counts and the program is Σ e², which is approximated
    from below by the largest of its tangents: at 0, geometrically spaced up to what the
    whole team supplies, and at 0.25–1.5 times X's own mismatches, so that the model is
    exact at X and close around it.  `milp_point` chooses strategies too, with six tangents
    spread over the whole range, and lands a few per cent above the optimum at fleet scale;
    from its point polished, this found allocations 1–8 % better in 1–2 s on the strict
    fleet-scale teams and the scale family (docs/solver.md).  Its point is a start for local
    search, never a bound.  Returns None when HiGHS found none.
    """
    from scipy.optimize import Bounds, milp

    M, S = X.shape
    U = Q.shape[1]
    nx, ne = M * S, M * U
    x = np.arange(nx).reshape(M, S)
    e = nx + np.arange(ne).reshape(M, U)
    t = e + ne
    rows = _Rows()
    add = rows.add

    Yt = np.array([np.asarray(y, float).reshape(-1) for y in targets])
    for m in range(M):
        for u in range(U):  # Qᵀx_m − e_m = ŷ_m
            add([*x[m], e[m, u]], [*Q[:, u], -1.0], float(Yt[m, u]), float(Yt[m, u]))
    for s in range(S):  # Σ_m x_m ≤ N
        add(list(x[:, s]), [1.0] * M, -np.inf, float(N[s]))
    E0 = X @ Q - Yt
    reach = N @ Q
    for m in range(M):
        for u in range(U):
            top = max(float(reach[u]), 1e-6)
            points = [0.0, *np.geomspace(top * 1e-4, top, cuts)]
            if not strict:
                low = max(float(Yt[m, u]), 1e-6)
                points += list(-np.geomspace(low * 1e-4, low, cuts))
            points += [float(E0[m, u]) * f for f in (0.25, 0.5, 0.75, 1.0, 1.25, 1.5)]
            for a in points:  # t ≥ 2a·e − a²
                add([t[m, u], e[m, u]], [1.0, -2.0 * a], -a * a, np.inf)
    n = nx + 2 * ne
    c = np.zeros(n)
    c[t.ravel()] = 1.0
    lb = np.r_[np.zeros(nx), np.full(ne, 0.0 if strict else -np.inf), np.zeros(ne)]
    ub = np.r_[np.tile(N.astype(float), M), np.full(2 * ne, np.inf)]
    res = milp(c, constraints=rows.constraint(n), bounds=Bounds(lb, ub),
               integrality=np.r_[np.ones(nx), np.zeros(2 * ne)],
               options={"node_limit": int(node_limit), "time_limit": max(time_limit_s, 0.1)})
    if res.x is None:
        return None
    return np.rint(res.x[:nx]).reshape(M, S).astype(np.int64)
