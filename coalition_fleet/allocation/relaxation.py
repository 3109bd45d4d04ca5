"""Node relaxation of the allocation program: a convex QP solved by ProxSuite.

For task m with candidate strategies r ∈ A_m the disjunction "x_m serves exactly one ŷ_m^(r)"
is relaxed by its disaggregated (hull) form

    x_m = Σ_r w_m^r,   Σ_r z_m^r = 1,   lo_m z_m^r ≤ w_m^r ≤ hi_m z_m^r,
    objective Σ_r ‖Qᵀ w_m^r − ŷ_m^(r) z_m^r‖²,

which equals the paper's E_m = z_mᵀ e_m (eq. cost) at every integer point and is jointly
convex in (w, z).  A task with a single candidate keeps only x_m and ‖Qᵀx_m − ŷ_m‖².
Tasks couple only through Σ_m x_m ≤ N (eq. num_agent_consv).

In strict mode the requirement rows Qᵀ w_m^r ≥ ŷ_m^(r) z_m^r (eq. desired-task-req) are first
imposed as they are.  ProxSuite does not certify infeasibility (it runs to its iteration
limit), so when that solve fails the node is re-solved in elastic form: non-negative slacks
on the requirement rows with a linear penalty, a QP that is always feasible and whose value
is still a lower bound.  If that bound does not prune the node, an LP (HiGHS) decides whether
the node is infeasible.

The bound returned is not ProxSuite's objective but a Lagrangian bound evaluated at its
primal-dual point, which is valid whatever the QP tolerance ("safeguarded bound").
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import highspy
import numpy as np
import proxsuite
from scipy.sparse import csc_matrix

from coalition_fleet.allocation.node_lp import NodeLP, highs_model

INF = 1e20  # ProxSuite's notion of an absent bound
PRECONDITION = True  # Ruiz equilibration: the traits of a team can differ by orders of magnitude
EPS = 1e-9  # ProxSuite's absolute tolerance (the bound is safeguarded, so this is about speed)
MAX_ITER, MAX_ITER_IN = 200, 100  # TraitRelaxation: ProxSuite's outer and inner iteration caps
_WARM_START = proxsuite.proxqp.InitialGuess.WARM_START
_EQUALITY_GUESS = proxsuite.proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
_SOLVED = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
_OPTIMAL = highspy.HighsModelStatus.kOptimal
# the hull LP is bounded, so "unbounded or infeasible" (presolve's verdict) means infeasible
_NO_POINT = (highspy.HighsModelStatus.kInfeasible,
             highspy.HighsModelStatus.kUnboundedOrInfeasible)
LP_FIRST_ABOVE = 0.3  # strict nodes: the LP goes first once this share of the verdicts so
                      # far were "infeasible"


@dataclass
class NodeSolution:
    bound: float  # safeguarded lower bound on the node's integer optimum (scaled units)
    x: np.ndarray  # M×S relaxed counts
    infeasible: bool  # certified: no point of the node satisfies the constraints
    warm: tuple[np.ndarray, np.ndarray] | None  # (primal, equality dual) for the children
    # the duals of Σ_m x_m ≤ N (S, or None): prices for `PairEnumerator.pattern`
    coupling: np.ndarray | None = None


@dataclass
class _TaskLayout:
    x: np.ndarray  # S indices
    w: np.ndarray | None  # p×S indices (hull tasks)
    z: np.ndarray | None  # p indices (hull tasks)
    s: np.ndarray | None  # p×U slack indices (strict mode)
    lower_rows: np.ndarray | None  # p×S rows of w − lo z ≥ 0
    upper_rows: np.ndarray | None  # p×S rows of w − hi z ≤ 0
    req_rows: np.ndarray | None = None  # U requirement rows (single strategy, strict mode)


class HullRelaxation:
    """The QP relaxation of one branch-and-bound tree; nodes differ only in bounds.

    Q (S×U) and the candidate requirement matrices (each p_m×U) are in scaled units.
    """

    def __init__(self, Q: np.ndarray, N: np.ndarray, candidates: list[np.ndarray], strict: bool,
                 ftol: float = 0.0, elastic: bool = False, penalty: float = 1e3,
                 eps: float | None = None, weights: np.ndarray | None = None) -> None:
        self.Q, self.N, self.Y, self.strict = Q, N, candidates, strict
        # per task the w_m of its objective term (None: all 1, the paper's program)
        self.weights = weights
        self.elastic = elastic
        self._twin: HullRelaxation | None = None  # the elastic form, built on first need
        self._lp: NodeLP | None = None  # the node LP (node_lp.py), built on first need
        self._decided = self._infeasible = 0  # hard strict form: nodes settled, infeasible
        self._args = (Q, N, candidates, strict, ftol, True, penalty, eps, weights)
        # Requirement rows are loosened by the feasibility tolerance used at integer points,
        # so the relaxation contains every point the search accepts as feasible.
        Yreq = [np.maximum(Ym - ftol, 0.0) for Ym in candidates]
        S, U = Q.shape
        self.M = M = len(candidates)
        layouts: list[_TaskLayout] = []
        n = 0
        for Ym in candidates:
            p = Ym.shape[0]
            x = np.arange(n, n + S)
            n += S
            w = z = s = None
            if p > 1:
                w = np.arange(n, n + p * S).reshape(p, S)
                n += p * S
                z = np.arange(n, n + p)
                n += p
            if strict and elastic:
                s = np.arange(n, n + p * U).reshape(p, U)
                n += p * U
            layouts.append(_TaskLayout(x, w, z, s, None, None))
        self.n = n
        H = np.zeros((n, n))
        g = np.zeros(n)
        const = 0.0
        QQt = Q @ Q.T
        A_rows: list[np.ndarray] = []
        b: list[float] = []
        C_rows: list[np.ndarray] = []
        lo_c: list[float] = []
        up_c: list[float] = []

        def c_row() -> np.ndarray:
            C_rows.append(np.zeros(n))
            return C_rows[-1]

        if M > 1:  # Σ_m x_m ≤ N
            for s_ in range(S):
                row = c_row()
                for L in layouts:
                    row[L.x[s_]] = 1.0
                lo_c.append(-INF)
                up_c.append(float(N[s_]))
        for m, (L, Ym, Yr) in enumerate(zip(layouts, candidates, Yreq)):
            p = Ym.shape[0]
            wm = 1.0 if weights is None else float(weights[m])
            if L.w is None:  # single strategy: w‖Qᵀx − ŷ‖²
                y = Ym[0]
                if weights is None:
                    H[np.ix_(L.x, L.x)] += 2 * QQt
                    g[L.x] += -2 * Q @ y
                    const += float(y @ y)
                else:
                    H[np.ix_(L.x, L.x)] += 2 * wm * QQt
                    g[L.x] += wm * (-2 * Q @ y)
                    const += wm * float(y @ y)
                if strict:  # Qᵀx + s ≥ ŷ
                    L.req_rows = np.arange(len(C_rows), len(C_rows) + U)
                    for u in range(U):
                        row = c_row()
                        row[L.x] = Q[:, u]
                        if L.s is not None:
                            row[L.s[0, u]] = 1.0
                        lo_c.append(float(Yr[0, u]))
                        up_c.append(INF)
                continue
            for s_ in range(S):  # x_m − Σ_r w_m^r = 0
                row = np.zeros(n)
                row[L.x[s_]] = 1.0
                row[L.w[:, s_]] = -1.0
                A_rows.append(row)
                b.append(0.0)
            row = np.zeros(n)
            row[L.z] = 1.0
            A_rows.append(row)
            b.append(1.0)
            lower, upper = np.zeros((p, S), int), np.zeros((p, S), int)
            for r in range(p):
                y = Ym[r]
                idx = np.r_[L.w[r], L.z[r]]
                block = np.zeros((S + 1, S + 1))
                block[:S, :S] = QQt
                block[:S, S] = block[S, :S] = -Q @ y
                block[S, S] = y @ y
                H[np.ix_(idx, idx)] += 2 * block if weights is None else 2 * wm * block
                for s_ in range(S):
                    lower[r, s_] = len(C_rows)
                    c_row()[L.w[r, s_]] = 1.0
                    lo_c.append(0.0)
                    up_c.append(INF)
                    upper[r, s_] = len(C_rows)
                    c_row()[L.w[r, s_]] = 1.0
                    lo_c.append(-INF)
                    up_c.append(0.0)
                if strict:  # Qᵀw^r − ŷ^r z^r + s^r ≥ 0
                    for u in range(U):
                        row = c_row()
                        row[L.w[r]] = Q[:, u]
                        row[L.z[r]] = -Yr[r, u]
                        if L.s is not None:
                            row[L.s[r, u]] = 1.0
                        lo_c.append(0.0)
                        up_c.append(INF)
            L.lower_rows, L.upper_rows = lower, upper
        for L in layouts:
            if L.s is not None:
                g[L.s] = penalty
        self.layouts = layouts
        self.H, self.g, self.const = H, g, const
        self.A = np.array(A_rows) if A_rows else np.zeros((0, n))
        self.b = np.array(b)
        self.C = np.array(C_rows) if C_rows else np.zeros((0, n))
        self.l_in, self.u_in = np.array(lo_c), np.array(up_c)
        # for the safeguarded bound: which inequality sides exist, and their finite values
        self._has_u, self._has_l = self.u_in < INF, self.l_in > -INF
        self._u_fin = np.where(self._has_u, self.u_in, 0.0)
        self._l_fin = np.where(self._has_l, self.l_in, 0.0)
        self.eps = EPS if eps is None else eps
        self.solves = 0
        self._qp: proxsuite.proxqp.dense.QP | None = None  # built on the first node
        self._hull = any(L.w is not None for L in layouts)  # rows of C depend on the box
        self._retargeted = False  # g and l changed since the model last saw them
        self._x_all = np.concatenate([L.x for L in layouts])  # every x_m, task by task
        self._s_all = np.concatenate([L.s.ravel() for L in layouts if L.s is not None]
                                     or [np.zeros(0, int)])
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # the last node's solution
        # Per-node work is a few small array operations, so their Python overhead counts
        # (about half of a node's time on the paper's design): what does not change between
        # nodes is prepared once.
        self._plain = not self._hull and not elastic  # the box is x's box and nothing else
        self._x_identity = self._plain and n == M * S  # x_m are the only variables, in order
        self._A_arg = self.A if self.A.shape[0] else None
        self._b_arg = self.b if self.A.shape[0] else None
        self._AT = np.ascontiguousarray(self.A.T)
        self._CT = np.ascontiguousarray(self.C.T)
        self._hu, self._hl = self._has_u.astype(float), self._has_l.astype(float)

    def retarget(self, targets: list[np.ndarray]) -> None:
        """Give each task (all with a single strategy) a new requirement vector.

        Only the linear term, the constant and the requirement rows' bounds depend on it, so
        one relaxation, and one ProxSuite model, serves every pattern over the same tasks.
        """
        if all(t is y for t, y in zip(targets, self.Y)):
            return
        targets = [np.atleast_2d(t) for t in targets]
        # byte equality: np.array_equal costs several times more, once per pair and pattern
        if all(t.shape == y.shape and t.tobytes() == y.tobytes()
               for t, y in zip(targets, self.Y)):
            return
        assert all(L.w is None for L in self.layouts), "only single-strategy tasks retarget"
        self.Y = targets
        self._args = (self.Q, self.N, targets, *self._args[3:])
        self.g = np.zeros(self.n)
        self.const = 0.0
        ftol = self._args[4]
        for m, (L, t) in enumerate(zip(self.layouts, targets)):
            if self.weights is None:
                self.g[L.x] = -2 * self.Q @ t[0]
                self.const += float(t[0] @ t[0])
            else:
                wm = float(self.weights[m])
                self.g[L.x] = wm * (-2 * self.Q @ t[0])
                self.const += wm * float(t[0] @ t[0])
            if L.req_rows is not None:
                self.l_in[L.req_rows] = np.maximum(t[0] - ftol, 0.0)
            if L.s is not None:
                self.g[L.s] = self._args[6]  # the elastic penalty
        self._l_fin = np.where(self._has_l, self.l_in, 0.0)
        self._retargeted = True
        if self._twin is not None:
            self._twin.retarget(targets)

    # ------------------------------------------------------------------ bounds of a node
    def _node_bounds(self, lo: np.ndarray, hi: np.ndarray, enabled: list[np.ndarray]):
        if self._x_identity:
            return lo.astype(float).reshape(-1), hi.astype(float).reshape(-1), self.C
        n = self.n
        lb, ub = np.zeros(n), np.zeros(n)
        lb[self._x_all], ub[self._x_all] = lo.reshape(-1), hi.reshape(-1)
        if self._plain:
            return lb, ub, self.C
        C = self.C.copy() if self._hull else self.C
        for m, L in enumerate(self.layouts):
            en = enabled[m]
            if L.w is not None:
                for r in range(len(en)):
                    ub[L.w[r]] = hi[m] if en[r] else 0.0
                    C[L.lower_rows[r], L.z[r]] = -lo[m]
                    C[L.upper_rows[r], L.z[r]] = -hi[m]
                ub[L.z] = en.astype(float)
                if en.sum() == 1:
                    lb[L.z] = en.astype(float)
            if L.s is not None:
                ub[L.s] = np.where(en[:, None], self.Y[m], 0.0)
        return lb, ub, C

    def _new_qp(self) -> proxsuite.proxqp.dense.QP:
        qp = proxsuite.proxqp.dense.QP(self.n, self.A.shape[0], self.C.shape[0], True)
        qp.settings.eps_abs = self.eps
        qp.settings.eps_rel = 0.0
        # The hard strict form fails fast on infeasible nodes; the others always converge.
        qp.settings.max_iter = 40 if self.strict and not self.elastic else 5000
        if self.strict and not self.elastic:  # and each outer step gives up early too:
            qp.settings.max_iter_in = 50  # an infeasible node otherwise ran ~30k inner steps
        return qp

    def solve(self, lo: np.ndarray, hi: np.ndarray, enabled: list[np.ndarray],
              warm: tuple[np.ndarray, np.ndarray] | None = None,
              cutoff: float = np.inf, suspect: bool = False) -> NodeSolution:
        """Relax the node {lo ≤ x ≤ hi, z_m^r = 0 where not enabled} and bound it from below.

        `warm` is the parent's (primal, equality dual).  One ProxSuite model serves every node
        of this relaxation: a node changes its box (and, for hull tasks, the rows that depend
        on it) through `update`, keeping the factorised problem, and is warm-started with x
        and y.  ProxSuite 0.8's WARM_START_WITH_PREVIOUS_RESULT is not used: across box
        changes it stalled or reported false infeasibility; and passing inequality duals
        together with box constraints crashes it, so only x and y are carried over.
        """
        lb, ub, C = self._node_bounds(lo, hi, enabled)
        hard = self.strict and not self.elastic
        if hard:
            # Where most strict nodes have turned out infeasible (NA's strict teams: 240
            # strategies a task), HiGHS decides first, in 0.1–0.7 ms, where the hard form
            # would iterate to its cap and the elastic twin and the LP then run anyway.
            # A node the LP admits goes on to the QP as before, so no bound changes.
            share = self._infeasible / (self._decided + 2)  # QP first until told otherwise
            self._decided += 1
            if share > LP_FIRST_ABOVE and self._lp_infeasible(lb, ub, C):
                self._infeasible += 1
                return NodeSolution(np.inf, None, True, None)
        A, b = self._A_arg, self._b_arg
        Cn = C if C.shape[0] else None
        ln = self.l_in if Cn is not None else None
        un = self.u_in if Cn is not None else None
        qp = self._qp
        if qp is None:
            qp = self._qp = self._new_qp()
            qp.init(self.H, self.g, A, b, Cn, ln, un, lb, ub,
                    compute_preconditioner=PRECONDITION)
        else:
            qp.update(g=self.g if self._retargeted else None,
                      C=Cn if self._hull else None,
                      l=ln if self._retargeted and self.strict else None,
                      l_box=lb, u_box=ub, update_preconditioner=False)
        self._retargeted = False
        if warm is None:  # any point is a start; the last node's is usually close
            warm = self._last
        if warm is not None:
            qp.settings.initial_guess = _WARM_START
            qp.solve(np.minimum(np.maximum(warm[0], lb), ub), warm[1] if A is not None else None,
                     None)
        else:  # ProxSuite's own start, which converges more reliably than any fixed point
            qp.settings.initial_guess = _EQUALITY_GUESS
            qp.solve()
        self.solves += 1
        if hard and qp.results.info.status != _SOLVED:
            if self._twin is None:
                self._twin = HullRelaxation(*self._args)
            sol = self._twin.solve(lo, hi, enabled, None, cutoff, suspect=True)
            self.solves += self._twin.solves
            self._twin.solves = 0
            sol.warm = None
            self._infeasible += sol.infeasible
            return sol
        bound, xhat, objective = self._safeguarded_bound(qp.results, lb, ub, C)
        if not np.isfinite(bound) or objective - bound > 1e-7 * (1.0 + abs(objective)):
            qp = self._new_qp()  # an inaccurate warm-started solve: retry from scratch once
            qp.init(self.H, self.g, A, b, Cn, ln, un, lb, ub, compute_preconditioner=PRECONDITION)
            qp.solve()
            self.solves += 1
            bound2, xhat2, _ = self._safeguarded_bound(qp.results, lb, ub, C)
            if bound2 > bound:
                bound, xhat = bound2, xhat2
        X = xhat.reshape(self.M, -1) if self._x_identity else xhat[self._x_all].reshape(self.M, -1)
        violation = float(xhat[self._s_all].sum()) if len(self._s_all) else 0.0
        # The LP decides when slacks stay positive, or when the hard form already failed.
        infeasible = (violation > 1e-7 or suspect) and bound < cutoff and \
            self._lp_infeasible(lb, ub, C)
        self._last = (xhat, qp.results.y.copy())
        # Σ_m x_m ≤ N are the first S rows of C when there are several tasks
        coupling = qp.results.z[:self.Q.shape[0]].copy() if self.M > 1 else None
        return NodeSolution(max(bound, 0.0), X, infeasible, self._last, coupling)

    def _safeguarded_bound(self, res, lb: np.ndarray, ub: np.ndarray, C: np.ndarray):
        """min over the box of the Lagrangian linearised at ProxSuite's point: a valid bound.

        For convex f, f(x) ≥ f(x̂) + ∇f(x̂)ᵀ(x − x̂); adding y·(Ax − b) and the sign-correct
        multiples of the inequality rows can only lower the value on the feasible set, and the
        remaining linear function is minimised over the box in closed form.
        Returns (bound, x̂, f(x̂)).
        """
        xhat = np.minimum(np.maximum(res.x, lb), ub)  # np.clip, at a third of its overhead
        Hx = self.H @ xhat
        xHx = float(xhat @ Hx)
        c = Hx + self.g
        objective = float(c @ xhat) - 0.5 * xHx + self.const
        value = self.const - 0.5 * xHx  # f(x̂) − ∇f(x̂)ᵀx̂
        if self._A_arg is not None:
            y = res.y
            c += self._AT @ y
            value -= float(y @ self.b)
        if C.shape[0]:
            # z⁺ where the row has an upper bound, z⁻ where it has a lower one: the rows add
            # (z⁺ − z⁻)ᵀC x and subtract z⁺ᵀu − z⁻ᵀl
            zin = res.z[: C.shape[0]]
            zp = np.maximum(zin, 0.0) * self._hu
            zm = np.minimum(zin, 0.0) * self._hl
            c += (C.T if self._hull else self._CT) @ (zp + zm)
            value -= float(zp @ self._u_fin + zm @ self._l_fin)
        value += float(c @ np.where(c > 0, lb, ub))  # min over the box of cᵀx
        return value, xhat, objective

    def infeasible(self, lo: np.ndarray, hi: np.ndarray, enabled: list[np.ndarray]) -> bool:
        """Certify by LP that the node has no point meeting the constraints (strict mode)."""
        return self._lp_infeasible(*self._node_bounds(lo, hi, enabled))

    def _lp_infeasible(self, lb: np.ndarray, ub: np.ndarray, C: np.ndarray) -> bool:
        """Certify that the node's constraints (slacks fixed to zero) admit no point."""
        ub = ub.copy()
        for L in self.layouts:
            if L.s is not None:
                ub[L.s] = 0.0
        if self._lp is None:
            self._lp = NodeLP(self.A, self.b)
        return self._lp.infeasible(lb, ub, C, self.l_in, self.u_in)


def hull_lp_infeasible(Q: np.ndarray, N: np.ndarray, candidates: list[np.ndarray],
                       ftol: float = 0.0) -> bool:
    """True when even the LP of the whole strict program in hull form has no point."""
    return hull_lp(Q, N, candidates, ftol) is None


def hull_lp(Q: np.ndarray, N: np.ndarray, candidates: list[np.ndarray],
            ftol: float = 0.0, weights: bool = False, deadline: float | None = None):
    """The strict program's hull LP: None if it has no point, else its counts per task (M×S)
    at least total overshoot of the requirements, a start for rounding heuristics; with
    `weights`, (counts, per task the LP's weight z_m^r of each candidate).  HiGHS stops at
    `deadline` (time.perf_counter), so that a large LP cannot overrun the caller's limit; the
    answer is then undecided: (None, None) with `weights`, else a point of zeros (not "no
    point", which would be a claim).

    Variables w_m^r (S each) and z_m^r per (task, strategy): w_m^r ≤ N z_m^r,
    Qᵀw_m^r ≥ ŷ_m^(r) z_m^r, Σ_r z_m^r = 1, Σ_{m,r} w_m^r ≤ N.  Built sparse, so it stays
    cheap with hundreds of strategies per task.
    """
    S, U = Q.shape
    pairs = [(m, r) for m, Ym in enumerate(candidates) for r in range(Ym.shape[0])]
    K = len(pairs)
    M = len(candidates)
    n = K * (S + 1)  # w blocks first, then the z's
    w = np.arange(K * S).reshape(K, S)
    z = K * S + np.arange(K)
    y = np.array([np.maximum(candidates[m][r] - ftol, 0.0) for m, r in pairs])
    Nf = N.astype(float)
    # rows k·S + s: w_ks − N_s z_k ≤ 0
    cap = np.arange(K * S).reshape(K, S)
    # rows K·S + k·U + u: −Σ_s Q_su w_ks + ŷ_ku z_k ≤ 0
    req = K * S + np.arange(K * U).reshape(K, U)
    # rows K·S + K·U + s: Σ_k w_ks ≤ N_s
    team = K * S + K * U + np.arange(S)
    # rows K·S + K·U + S + m: Σ_r z_m^r = 1
    one = K * S + K * U + S + np.array([m for m, _ in pairs], np.int64)
    rows = np.concatenate([cap.ravel(), cap.ravel(),
                           np.repeat(req, S, axis=1).ravel(), req.ravel(),
                           np.broadcast_to(team, (K, S)).ravel(), one])
    cols = np.concatenate([w.ravel(), np.repeat(z, S),
                           np.repeat(w, U, axis=0).reshape(K, U, S).ravel(), np.repeat(z, U),
                           w.ravel(), z])
    vals = np.concatenate([np.ones(K * S), -np.tile(Nf, K),
                           np.broadcast_to(-Q.T, (K, U, S)).ravel(), y.ravel(),
                           np.ones(K * S), np.ones(K)])
    n_rows = K * S + K * U + S + M
    A = csc_matrix((vals, (rows, cols)), shape=(n_rows, n))
    A.eliminate_zeros()  # requirements of 0, traits a species lacks: not entries for HiGHS
    inf = highspy.kHighsInf
    row_lower = np.r_[np.full(n_rows - M, -inf), np.ones(M)]
    row_upper = np.r_[np.zeros(K * S + K * U), Nf, np.ones(M)]
    ub = np.r_[np.tile(Nf, K), np.ones(K)]
    # least total overshoot: a point near the requirements, for rounding heuristics
    c = np.r_[np.tile(Q.sum(axis=1), K), -y.sum(axis=1)]
    limit = None if deadline is None else max(deadline - time.perf_counter(), 1e-3)
    h = highs_model(c, A, row_lower, row_upper, np.zeros(n), ub, limit)
    h.run()
    status = h.getModelStatus()
    if status in _NO_POINT:
        return None
    if status != _OPTIMAL:  # the time limit (or a solver failure): feasibility undecided
        if weights:
            return None, None
        return np.zeros((M, S))  # not proved infeasible
    x = np.asarray(h.getSolution().col_value)
    X = np.zeros((M, S))
    Z = [np.zeros(Ym.shape[0]) for Ym in candidates]
    for k, (m, r) in enumerate(pairs):
        X[m] += x[w[k]]
        Z[m][r] = x[z[k]]
    return (X, Z) if weights else X


class TraitRelaxation:
    """The node QP of tasks that each have one strategy, in trait space.

    Variables x_m (counts) and y_m = Qᵀx_m (traits supplied) per task; the objective
    Σ_m ‖y_m − ŷ_m‖² is diagonal in y and free of x, the tasks couple through Σ_m x_m ≤ N,
    and the requirements (desired-task-req) become lower bounds on y, so the strict program
    needs no inequality rows of its own.  Since Q ≥ 0 the box of x gives y's box,
    Qᵀlo_m ≤ y_m ≤ Qᵀhi_m, which keeps the safeguarded bound finite and tight.

    Measured on fleet-scale teams (8 tasks, 10 species, 6 traits): the hard-constraint
    x-space form (`HullRelaxation`) needed its elastic fallback on most strict nodes, about
    60–250 ms each; this form converges directly (docs/solver.md).
    Same interface as `HullRelaxation` for single-strategy tasks: `retarget`, `solve`,
    `solves`.
    """

    def __init__(self, Q: np.ndarray, N: np.ndarray, candidates: list[np.ndarray], strict: bool,
                 ftol: float = 0.0, eps: float | None = None,
                 weights: np.ndarray | None = None) -> None:
        assert all(Ym.shape[0] == 1 for Ym in candidates), "one strategy per task"
        self.Q, self.N, self.strict, self.ftol = Q, N, strict, ftol
        S, U = Q.shape
        self.M = M = len(candidates)
        self.S, self.U = S, U
        self.nx, self.ny = M * S, M * U
        n = self.n = self.nx + self.ny
        # w_m per entry of y (task by task): the objective Σ_m w_m‖y_m − ŷ_m‖² (None: all 1)
        self._wy = None if weights is None else np.repeat(np.asarray(weights, float), U)
        self.H = np.zeros((n, n))
        self.H[self.nx:, self.nx:] = 2.0 * np.eye(self.ny) if self._wy is None else \
            np.diag(2.0 * self._wy)
        self.A = np.zeros((self.ny, n))  # Qᵀx_m − y_m = 0
        for m in range(M):
            self.A[m * U:(m + 1) * U, m * S:(m + 1) * S] = Q.T
        self.A[:, self.nx:] = -np.eye(self.ny)
        self.b = np.zeros(self.ny)
        self.C = np.zeros((S if M > 1 else 0, n))  # Σ_m x_m ≤ N
        for s in range(self.C.shape[0]):
            self.C[s, s:self.nx:S] = 1.0
        self.u_in = N.astype(float)[: self.C.shape[0]]
        self.l_in = np.full(self.C.shape[0], -INF)
        self.eps = EPS if eps is None else eps
        self.solves = 0
        self._qp: proxsuite.proxqp.dense.QP | None = None
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._decided = self._infeasible = 0  # LP verdicts so far, and how many infeasible
        self._lp: NodeLP | None = None  # the node LP (node_lp.py), built on first need
        self.Y: list[np.ndarray] = []
        self.retarget(candidates)

    def retarget(self, targets: list[np.ndarray]) -> None:
        """Give each task a new requirement vector: only g, the constant and y's box move."""
        Yt = np.vstack([np.atleast_2d(t)[0] for t in targets])
        if len(self.Y) and np.array_equal(Yt, self._yhat):
            return
        self.Y = [np.atleast_2d(t) for t in targets]
        self._yhat = Yt
        self.g = np.zeros(self.n)
        if self._wy is None:
            self.g[self.nx:] = -2.0 * Yt.ravel()
            self.const = float((Yt * Yt).sum())
        else:
            self.g[self.nx:] = -2.0 * self._wy * Yt.ravel()
            self.const = float((self._wy * (Yt * Yt).ravel()).sum())
        self._retargeted = True

    def _box(self, lo: np.ndarray, hi: np.ndarray):
        lb = np.r_[lo.reshape(-1).astype(float), (lo @ self.Q).reshape(-1)]
        ub = np.r_[hi.reshape(-1).astype(float), (hi @ self.Q).reshape(-1)]
        if self.strict:
            lb[self.nx:] = np.maximum(lb[self.nx:], self._yhat.ravel() - self.ftol)
        return lb, ub

    def solve(self, lo: np.ndarray, hi: np.ndarray, enabled=None,
              warm: tuple[np.ndarray, np.ndarray] | None = None,
              cutoff: float = np.inf) -> NodeSolution:
        """Relax the node {lo ≤ x ≤ hi} (M×S each) and bound it from below."""
        lb, ub = self._box(lo, hi)
        if (lb > ub + 1e-12).any():  # strict: even hi_m cannot meet some requirement
            return NodeSolution(np.inf, None, True, None)
        ub = np.maximum(ub, lb)
        coupled = self.strict and self.C.shape[0] > 0  # only then can a node be infeasible
        # Where most nodes turn out infeasible (strict patterns at fleet scale that cannot be
        # staffed together) HiGHS decides first, in ~5 ms where ProxSuite, which certifies no
        # infeasibility, iterated 30–250 ms; where few do, the QP goes first (1 ms or less on
        # the paper's design) and the LP only decides a QP that did not converge.
        lp_first = coupled and (self._infeasible + 1) / (self._decided + 2) > LP_FIRST_ABOVE
        if lp_first and self._certify(lb, ub):
            return NodeSolution(np.inf, None, True, None)
        C = self.C if self.C.shape[0] else None
        l_in = self.l_in if C is not None else None
        u_in = self.u_in if C is not None else None
        qp = self._qp
        if qp is None:
            qp = self._qp = proxsuite.proxqp.dense.QP(self.n, self.ny, self.C.shape[0], True)
            qp.settings.eps_abs = self.eps
            qp.settings.eps_rel = 0.0
            # an infeasible strict node otherwise iterates for minutes (seen: 215 s);
            # a node that stops here unsolved still has a valid bound, and the LP decides it
            qp.settings.max_iter = MAX_ITER
            qp.settings.max_iter_in = MAX_ITER_IN
            qp.init(self.H, self.g, self.A, self.b, C, l_in, u_in, lb, ub,
                    compute_preconditioner=PRECONDITION)
        else:
            qp.update(g=self.g if self._retargeted else None, l_box=lb, u_box=ub,
                      update_preconditioner=False)
        self._retargeted = False
        if warm is None:
            warm = self._last
        if warm is not None:
            qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
            qp.solve(np.clip(warm[0], lb, ub), warm[1], None)
        else:
            qp.settings.initial_guess = \
                proxsuite.proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
            qp.solve()
        self.solves += 1
        res = qp.results
        bound, xhat = self._safeguarded_bound(res, lb, ub)
        converged = res.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        if not converged and coupled and not lp_first and self._certify(lb, ub):
            return NodeSolution(np.inf, None, True, None)
        if not converged and not np.isfinite(bound):
            bound = 0.0  # nothing learnt; the node is branched on
        self._last = (xhat, res.y.copy())
        X = xhat[: self.nx].reshape(self.M, self.S)
        coupling = res.z[:self.C.shape[0]].copy() if self.C.shape[0] else None  # Σ_m x_m ≤ N
        return NodeSolution(max(bound, 0.0), X, False, self._last, coupling)

    def _safeguarded_bound(self, res, lb: np.ndarray, ub: np.ndarray):
        """The Lagrangian at ProxSuite's duals, minimised over the (finite) box in closed form.

        f is separable in y, so the linearisation of `HullRelaxation` is not needed: for
        multipliers ν (equalities) and μ ≥ 0 (Σ_m x_m ≤ N) the dual function is
        −μᵀN + Σ min over the box of (c_x)ᵀx + Σ min over y's box of ‖y‖² + (c_y)ᵀy,
        a valid bound for any ν and μ ≥ 0.
        """
        xhat = np.clip(res.x, lb, ub)
        nu = res.y
        c = self.g + self.A.T @ nu
        value = self.const
        if self.C.shape[0]:
            mu = np.maximum(res.z[: self.C.shape[0]], 0.0)
            c = c + self.C.T @ mu
            value -= float(mu @ self.u_in)
        cx, cy = c[: self.nx], c[self.nx:]
        value += float(np.minimum(cx * lb[: self.nx], cx * ub[: self.nx]).sum())
        if self._wy is None:
            ystar = np.clip(-cy / 2.0, lb[self.nx:], ub[self.nx:])
            value += float((ystar * ystar + cy * ystar).sum())
        else:  # min over y's box of w‖y‖² + cyᵀy, entry by entry
            ystar = np.clip(-cy / (2.0 * self._wy), lb[self.nx:], ub[self.nx:])
            value += float((self._wy * ystar * ystar + cy * ystar).sum())
        return value, xhat

    def _certify(self, lb: np.ndarray, ub: np.ndarray) -> bool:
        """The LP's verdict, counted so that the next nodes know which test to run first."""
        self._decided += 1
        if self._lp_infeasible(lb, ub):
            self._infeasible += 1
            return True
        return False

    def _lp_infeasible(self, lb: np.ndarray, ub: np.ndarray) -> bool:
        """Certify by LP (HiGHS) that no point of the box meets the coupling rows."""
        if self._lp is None:
            self._lp = NodeLP(self.A, self.b)
        return self._lp.infeasible(lb, ub, self.C, self.l_in, self.u_in)
