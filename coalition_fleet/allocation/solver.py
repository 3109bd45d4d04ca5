"""Exact resource-aware coalition formation: the program (opt)–(desired-task-req) and Algorithm 1.

    min_{x_m ∈ Z^S_+, z_m one-hot}  Σ_m ‖ŷ_m^(r_m) − Qᵀx_m‖²
    s.t.  Σ_m x_m ≤ N,   (strict) Ŷ_m z_m ≤ Qᵀx_m.

Solved by branch-and-bound whose node relaxations are the QPs of `relaxation.py` (ProxSuite).
Search order (docs/solver.md has the details and the measurements):
 0. strict mode: if the LP of the whole program in hull form is infeasible, so is the program;
    without a strict point after the first incumbents, a feasibility MILP decides whether
    there is one (`feasibility.py`).
 1. every (task, strategy) pair alone, an integer least-squares problem solved by the same
    search (or, refined pairs of small teams, by enumeration: `enumeration.py`): its optimum
    v_m^r bounds the pair in any allocation and Σ_m min_r v_m^r bounds the program; if the
    best pairs fit the team together they are optimal.  Pairs are searched only as far as
    the incumbent makes them matter, within a node budget.  Large teams then price the
    robots (`lagrangian.py`): a table of pair values under the best multipliers of
    Σ_m x_m ≤ N found bounds every pattern by a lookup.
 2. strategies whose v_m^r (or priced value) cannot beat the incumbent are dropped.
 3. the joint tree gives each task a strategy (one child per strategy), then branches on
    counts (pseudo-costs); on small teams a count node is settled at once by pricing the
    shared team with its QP's duals and enumerating each task (`PairEnumerator.pattern`).
The bound of a node is the largest of its parent's, its QP's safeguarded Lagrangian bound,
Σ_m v_m^r over its strategies, the priced pair values' sum (large teams) and the
shared-traits bound (`_Tree._shared_traits`).
Optimality is proved, not assumed.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from coalition_fleet.allocation.enumeration import PairEnumerator
from coalition_fleet.allocation.feasibility import least_shortfall, strict_feasibility
from coalition_fleet.allocation.incumbent import (
    Evaluator,
    greedy,
    local_search,
    milp_point,
    pattern_milp,
    repair,
    restaffed,
    staffed_by_pairs,
)
from coalition_fleet.allocation.lagrangian import CouplingDual
from coalition_fleet.allocation.limits import check_must, check_problem, check_weights
from coalition_fleet.allocation.relaxation import (
    HullRelaxation,
    NodeSolution,
    TraitRelaxation,
    hull_lp,
)
from coalition_fleet.allocation.requirements import FEAS_TOL, met, unit

MODES = ("auto", "strict", "relaxed")
OBJECTIVES = ("mismatch", "shortfall-first")  # the paper's, and lexicographic.py's
REL_GAP = 1e-9  # a node is pruned when its bound is within this (relative) of the incumbent
INT_TOL = 1e-6
# Pair bounds only need to be good enough to prune strategies; when species outnumber traits
# proving a pair's optimum can take thousands of nodes, which the joint tree does better.
PAIR_NODES = 64
SCREEN_FROM = 8  # pairs are refined only for tasks with at least this many strategies
# Refined pairs of teams whose mesh is small are solved exactly by enumeration
# (enumeration.py) instead of by a tree: na240's pair refinement cost 120–890 ms a team in
# trees, 20–160 ms so.  Their roots stay QPs: enumerating every pair cost more than its QP
# root and, on the paper's design, saved 4 % of the nodes at 11 % more time.
ENUMERATE = True
# Count nodes of such teams (every task with its strategy) are settled by pricing the shared
# team and enumerating each task (`PairEnumerator.pattern`), where their trees closed a gap
# of about 0.5 % in 30–100 nodes on the paper's design.  A tree stops trying after this many
# nodes the enumeration could not settle (too many counts within the gap).
PATTERN_ENUMERATE = True
PATTERN_MISSES = 64
# ... and their priced pairs (large teams' Lagrangian table, `lagrangian.py`) are solved
# exactly over the integer counts, not as box QPs
PRICE_ENUMERATE = True
POLISH_WITHIN = 1.0  # local search only from rounded points that already beat the incumbent
RELIABLE = 1  # pseudo-cost observations per direction before a variable is not strong-branched
LOOKAHEAD = 1  # strong branching stops after this many candidates without a better score
STRONG_MAX = 8  # and after this many candidates in any case
PAIR_STRONG = False  # pair trees are many and small: pseudo-costs alone
LEAF_PATTERNS = 27  # at most this many patterns left: enumerate them instead of branching
# Strict single-strategy nodes with at least this many counts are relaxed in trait space
# (TraitRelaxation): at fleet scale (80 counts) 7 ms a node instead of 60–250 ms; on the
# paper's design (12 counts) the x-space form converges in half the time with tighter bounds.
TRAIT_FROM = 30
# Strict teams with at least this many counts get an incumbent from a MILP over the hull LP's
# strategies, searched for at most MILP_NODES nodes (HiGHS): ~2 s at fleet scale, where it
# found allocations 10–20 % better than Gurobi's after 20 s.
MILP_FROM, MILP_NODES = 30, 200
# ... and then, from the best point so far, a MILP over its strategies whose tangents are exact
# at it (incumbent.pattern_milp), of at most PATTERN_MILP_NODES HiGHS nodes, PATTERN_MILP_ROUNDS
# times while it improves.  Three rounds gained more at a node budget and lost at 10 s on the
# scale family, where the tree then had less of the limit; from the tree's best point after
# 200 nodes it gained nothing measurable (2026-12-25, benchmarks/history).
PATTERN_MILP_NODES, PATTERN_MILP_ROUNDS = 300, 1
# Large strict teams (MILP_FROM) without a strict point ask the feasibility MILP (below) before
# milp_point.
FEASIBLE_FIRST = True
# A strict search with no point after its first incumbents asks a feasibility MILP
# (feasibility.py) for at most this many HiGHS nodes whether the team has one at all.
FEASIBILITY_NODES = 1000
# Undecided there, the least-shortfall MILP (feasibility.least_shortfall) looks for a strict
# point for at most this many HiGHS nodes: 2 of 5 teams of the big family (12 tasks × 16
# species) that can meet every requirement were reported relaxed, the strict half having
# found no point (docs/solver.md).
SHORTFALL_NODES = 5000
# Strict searches the pairs do not settle, on teams too large to enumerate pairs and with at
# most PAIRS_STAFF_MAX (task, strategy) pairs, that the tree has not closed in PAIRS_STAFF_AFTER
# nodes, get incumbents staffed pair by pair, each pair a MILP of at most PAIRS_STAFF_NODES
# HiGHS nodes, in as many task orders as fit in PAIRS_STAFF_MILPS pair MILPs
# (incumbent.staffed_by_pairs).  On the grid's stopped strict searches of its 8-species,
# 4-task cell, 24 MILPs gave the allocations of 48 on all 13, and staffing's CPU fell from
# 17–22 s to 8 s over them (docs/solver.md); 12 lost one.
PAIRS_STAFF_MAX, PAIRS_STAFF_NODES, PAIRS_STAFF_MILPS = 24, 500, 24
PAIRS_STAFF_AFTER = 200
# After staffing, the best allocation so far is staffed again task by task from what the
# others leave (incumbent.restaffed), with the same pair MILPs.
RESTAFF = True
# Each multiplier step of that bound offers its priced minimisers, rounded, and each new
# pattern of cheapest priced strategies relaxed and rounded as incumbents (a Lagrangian
# heuristic, `_solve_mode`).
LAGRANGIAN_HEURISTIC = True
# Teams with at least this many counts get the Lagrangian bound on Σ_m x_m ≤ N
# (lagrangian.py): every pattern bounded by priced pair values, a lookup.
LAGRANGE_FROM = 30
_PRUNED = NodeSolution(np.inf, None, True, None)  # a strong-branching child with no point


@dataclass
class Allocation:
    """What the solver found, in the problem's original units."""

    status: str  # "optimal" | "infeasible" | "time_limit" | "node_limit" | "cancelled"
    relaxed: bool  # requirements (desired-task-req) dropped, per Algorithm 1
    X: np.ndarray | None  # M×S robot counts
    strategy: np.ndarray | None  # chosen strategy index per task
    objective: float | None
    bound: float
    nodes: int
    qp_solves: int
    solve_time_s: float
    notes: list[str] = field(default_factory=list)
    # a lexicographic program's levels (lexicographic.py): (name, value, bound), original units
    levels: list[tuple[str, float, float]] = field(default_factory=list)

    @property
    def gap(self) -> float | None:
        if self.objective is None:
            return None
        return _gap(self.objective, self.bound)


def _gap(ub: float, lb: float) -> float:
    if ub <= lb:
        return 0.0
    return (ub - lb) / max(abs(ub), 1e-12)


@dataclass
class Incumbent:
    """An improving allocation, reported while the search goes on (`allocate(on_incumbent=)`).

    Not proven optimal: a later one may be better, and the final `Allocation` says what was
    proved.  `relaxed` says which program it is feasible for (Algorithm 1's relaxed one once
    the strict program is found infeasible or given up).
    """

    X: np.ndarray  # M×S robot counts
    strategy: np.ndarray  # chosen strategy per task
    objective: float  # original units
    relaxed: bool
    nodes: int  # branch-and-bound nodes expanded so far (all trees)
    elapsed_s: float
    # a lexicographic program's level values here (lexicographic.py), in order; () otherwise
    levels: tuple[float, ...] = ()


class _Work:
    """What one `allocate` call may spend: a wall-clock deadline and a budget of nodes.

    Nodes are counted over every tree of the call (pairs and the joint tree), so a node limit
    makes the result a function of the input alone, whatever the machine's load.
    """

    def __init__(self, deadline: float, node_limit: float,
                 cancel: Callable[[], bool] | None = None) -> None:
        self.deadline, self.node_limit = deadline, node_limit
        self.cancel = cancel
        self.nodes = 0

    def past(self, limit: tuple[float, float] | None = None) -> bool:
        """Past `limit` (seconds, nodes; default the whole budget), or cancelled."""
        seconds, nodes = limit or (self.deadline, self.node_limit)
        return self.nodes >= nodes or self.cancelled() or time.perf_counter() > seconds

    def cancelled(self) -> bool:
        return self.cancel is not None and self.cancel()

    @property
    def out_of_nodes(self) -> bool:
        return self.nodes >= self.node_limit


@dataclass(order=True)
class _Node:
    bound: float
    neg_depth: int
    tie: int
    fixed: tuple = field(compare=False)  # chosen strategy per task, -1 while free
    lo: np.ndarray = field(compare=False)
    hi: np.ndarray = field(compare=False)
    warm: tuple | None = field(compare=False, default=None)  # (pattern, primal, dual)
    branch: tuple | None = field(compare=False, default=None)  # (up, m, s, distance)
    solved: object = field(compare=False, default=None)  # its QP, solved by strong branching


@dataclass
class _TreeResult:
    X: np.ndarray | None
    value: float
    bound: float
    nodes: int
    qp_solves: int
    complete: bool  # False when stopped by the deadline


class _Tree:
    """One branch-and-bound over scaled data.

    `pair_bounds[m][r]` is v_m^r (0 when unknown); `enabled[m]` the strategies still in play.
    Tasks are first given a strategy each (P_m-way branching, children bounded by the v_m^r),
    then counts are branched.  The QP of a node covers the tasks whose strategy is fixed and,
    while small enough, the free tasks in hull form over their enabled strategies.
    """

    HULL_LIMIT = 40  # largest QP (variables) for which free tasks enter in hull form

    def __init__(self, Q, N, Y, strict, ftol, work: _Work, stop=None, pair_bounds=None,
                 pair_x=None, enabled=None, incumbent=None, shared=None, strong=True,
                 on_improve=None, root_solution: NodeSolution | None = None,
                 enumerator: Callable[[], PairEnumerator] | None = None, weights=None):
        self.Q, self.N, self.Y, self.strict, self.ftol = Q, N, Y, strict, ftol
        # w_m per task (None: all 1).  Every bound below is of the weighted objective: the
        # pair bounds come in weighted, the shared-traits bound shares each shortfall in
        # proportion to 1/w_m, and the relaxations weight each task's term.
        self.weights = weights
        # Σ_m 1/w_m: the shared-traits bound's divisor (M when unweighted, exactly)
        self._share = float(len(Y)) if weights is None else float(np.sum(1.0 / weights))
        # the team's mesh (built on first use), for count nodes settled by enumeration
        self.enumerator = enumerator
        self._enum_misses = 0
        self.work = work
        self.deadline = work.deadline  # local search stops here too
        # (seconds, nodes) at which the search stops; `give_up` is where it stops while it
        # has no feasible point (auto mode: earlier, so that the relaxed program gets its turn)
        self.stop = stop if stop is not None else (work.deadline, work.node_limit)
        self.give_up = self.stop
        self.on_improve = on_improve  # called with (X, value) for every better incumbent
        self.M, self.S = len(Y), Q.shape[0]
        self.ev = Evaluator(Q, Y, strict, ftol, weights)
        self.pair = pair_bounds or [np.zeros(Ym.shape[0]) for Ym in Y]
        self.pair_x = pair_x or [np.zeros((Ym.shape[0], self.S), np.int64) for Ym in Y]
        self.enabled = enabled or [np.ones(Ym.shape[0], bool) for Ym in Y]
        self.best_X, self.best = None, np.inf
        self.cut = np.inf  # best − tolerance: a node whose bound reaches it is pruned
        self._by_pattern: dict = {}  # `_pattern_bounds`
        self._requirements: dict = {}  # `_fixed_requirements`
        self._relaxations: dict = {}
        self._reach = N @ Q  # the whole team's traits
        self._reach_bound = bool((Q >= 0).all())  # _shared_traits needs Q ≥ 0
        # covered tasks → the single-strategy relaxation over them (trees may share these)
        self._shared: dict = {} if shared is None else shared
        self.strong = strong  # strong branching while pseudo-costs are unreliable
        self.dual: CouplingDual | None = None  # priced pair values (large teams)
        self._root_solution = root_solution  # the root's QP, when already solved (a pair's)
        self._tried: set[bytes] = set()
        self._heap: list[_Node] | None = None
        self._counter = itertools.count()
        self.nodes = 0
        # pseudo-costs: bound gain per unit of rounding distance, per direction and count
        self._pc = np.zeros((2, self.M, self.S))
        self._pc_n = np.zeros((2, self.M, self.S))
        self.qp_solves = 0
        if incumbent is not None:
            self.offer(incumbent, polish=False)

    def offer(self, X: np.ndarray, polish: bool = True) -> None:
        """Try an integer point (repaired to fit the team, then locally improved) as incumbent."""
        key = X.tobytes()
        if key in self._tried:
            return
        self._tried.add(key)
        X = repair(X, self.N, self.ev)
        value, merit = self.ev.score(X)
        # Descent pays off only from points near the incumbent; far ones are left as they are.
        if polish and (not np.isfinite(self.best) or merit < self.best * POLISH_WITHIN):
            # the descent's merit prices unmet requirements, so it can end just short of one
            Xp, vp = local_search(X, self.N, self.ev, deadline=self.deadline)
            if vp <= value:
                X, value = Xp, vp
        if value < self.best:
            self._improve(X, value)

    def pattern_point(self, fixed: tuple) -> np.ndarray | None:
        """The relaxation of a pattern (every task with its strategy) over the whole box,
        rounded: a start for local search that already shares the team out between the tasks.

        Relaxed, the pair optima together ask for more than an under-resourced team has;
        repaired and descended from, they took about 25 moves (2 ms on the paper's design,
        a tenth of a search) where the rounded relaxation takes one or two.  None when the
        pattern's QP has no point (strict: the pattern is infeasible, or its bound is past
        the incumbent's cut).
        """
        tasks, _, relax, ones = self._relaxation(fixed)
        lo = np.zeros((self.M, self.S), np.int64)
        hi = np.repeat(self.N[None, :], self.M, axis=0).astype(np.int64)
        sol = self._solve(relax, tasks, ones, lo, hi, None)
        if sol.infeasible or sol.x is None:
            return None
        return np.rint(sol.x).astype(np.int64)

    def _improve(self, X: np.ndarray, value: float) -> None:
        self.best_X, self.best = X.copy(), value
        self.cut = value - self._tol()
        if self.on_improve is not None:
            self.on_improve(self.best_X, value)

    def _tol(self) -> float:
        return REL_GAP * max(1.0, abs(self.best)) if np.isfinite(self.best) else 0.0

    def _sep(self, fixed) -> float:
        """Σ_m v_m^(r_m) over fixed tasks plus Σ_m min_r v_m^r over free ones."""
        return float(sum(self.pair[m][r] if r >= 0 else self.pair[m][self.enabled[m]].min()
                         for m, r in enumerate(fixed)))

    def _shared_traits(self, fixed) -> float:
        """A bound from the team's total traits, without a QP.

        Since Q ≥ 0, the tasks' traits y_m = Qᵀx_m add up to at most R = QᵀN, so
        Σ_m ‖y_m − ŷ_m‖² ≥ Σ_u max(Σ_m ŷ_mu − R_u, 0)² / M (the best the tasks can do is to
        share each trait's shortfall equally).  Free tasks count with their smallest
        requirement per trait, which keeps the bound valid for every strategy they may get.
        Weighted, min Σ_m w_m d_m² subject to Σ_m d_m ≥ δ is δ² / Σ_m (1/w_m): the divisor
        `_share` (M when every weight is 1).
        """
        if not self._reach_bound:
            return 0.0
        total = np.zeros(self.Q.shape[1])
        for m, r in enumerate(fixed):
            total += self.Y[m][r] if r >= 0 else self.Y[m][self.enabled[m]].min(axis=0)
        short = np.maximum(total - self._reach, 0.0)
        return float(short @ short) / self._share

    def _pattern_bounds(self, fixed) -> tuple[float, float]:
        """(`_sep`, `_shared_traits`) of a pattern, computed once per `run`: every count node
        of a pattern asks again, and pair bounds and enabled strategies only change between
        runs."""
        got = self._by_pattern.get(fixed)
        if got is None:
            sep = self._sep(fixed)
            if self.dual is not None:
                sep = max(sep, self.dual.pattern(fixed, self.enabled))
            got = self._by_pattern[fixed] = (sep, self._shared_traits(fixed))
        return got

    def _children_bounds(self, fixed, m: int, rs: np.ndarray) -> np.ndarray:
        """`_cheap_bound` of the patterns `fixed` with task m given each strategy in `rs`, in
        one pass over the strategies (and kept as `_pattern_bounds` for their children).

        A strategy branch at 240 strategies a task has 240 children: bounded one by one,
        they took a third of an NA search's time.
        """
        sep = 0.0
        total = np.zeros(self.Q.shape[1])
        for k, r in enumerate(fixed):
            if k == m:
                sep = sep + self.pair[m][rs]
                total = total + self.Y[m][rs]
            else:
                sep = sep + (self.pair[k][r] if r >= 0 else self.pair[k][self.enabled[k]].min())
                total = total + (self.Y[k][r] if r >= 0 else
                                 self.Y[k][self.enabled[k]].min(axis=0))
        if self.dual is not None:
            a = self.dual.table
            priced = self.dual.offset + a[m][rs] + sum(
                float(a[k][r]) if r >= 0 else float(a[k][self.enabled[k]].min(initial=np.inf))
                for k, r in enumerate(fixed) if k != m)
            sep = np.maximum(sep, priced)
        if self._reach_bound:
            short = np.maximum(total - self._reach, 0.0)
            shared = np.einsum("ru,ru->r", short, short) / self._share
        else:
            shared = np.zeros(len(rs))
        bounds = np.maximum(sep, shared)
        keep = np.flatnonzero(bounds < self.cut)  # the others are pruned: nothing to keep
        for r, a, b in zip(rs[keep].tolist(), sep[keep].tolist(), shared[keep].tolist()):
            self._by_pattern.setdefault(fixed[:m] + (r,) + fixed[m + 1:], (a, b))
        return bounds

    def _fixed_requirements(self, fixed) -> tuple[np.ndarray, np.ndarray]:
        """The tasks of a pattern that have a strategy, and their requirements (rows)."""
        got = self._requirements.get(fixed)
        if got is None:
            rows = np.array([m for m, r in enumerate(fixed) if r >= 0], np.int64)
            req = np.array([self.Y[m][fixed[m]] for m in rows]).reshape(len(rows),
                                                                        self.Q.shape[1])
            got = self._requirements[fixed] = (rows, req)
        return got

    def _cheap_bound(self, fixed) -> float:
        return max(self._pattern_bounds(fixed))

    def _relaxation(self, fixed):
        """The QP of a pattern of fixed strategies, built once: (tasks covered, candidates, QP).

        Patterns that cover the same tasks, each with its single strategy, share one QP that
        is retargeted to the pattern's requirements.
        """
        if fixed in self._relaxations:
            tasks, cands, relax, targets, ones = self._relaxations[fixed]
            if targets is not None:
                relax.retarget(targets)
            return tasks, cands, relax, ones
        tasks = [m for m, r in enumerate(fixed) if r >= 0]
        cands = {m: np.array([fixed[m]]) for m in tasks}
        size = len(tasks) * self.S
        for m, r in enumerate(fixed):  # free tasks join in hull form while the QP stays small
            if r < 0:
                idx = np.flatnonzero(self.enabled[m])
                extra = (len(idx) + 1) * self.S + len(idx)
                if size + extra <= self.HULL_LIMIT:
                    cands[m] = idx
                    size += extra
        tasks = sorted(cands)
        relax = targets = None
        if tasks:
            Yc = [self.Y[m][cands[m]] for m in tasks]
            if all(len(cands[m]) == 1 for m in tasks):  # shared, retargeted per pattern
                targets = Yc
                relax = self._shared.get(tuple(tasks))
                if relax is None:
                    trait_space = self.strict and len(tasks) * self.S >= TRAIT_FROM
                    kind = TraitRelaxation if trait_space else HullRelaxation
                    relax = self._shared[tuple(tasks)] = kind(
                        self.Q, self.N, Yc, self.strict, self.ftol, **self._weighted(tasks))
                relax.retarget(targets)
            else:
                relax = HullRelaxation(self.Q, self.N, Yc, self.strict, self.ftol,
                                       **self._weighted(tasks))
        ones = [np.ones(len(cands[m]), bool) for m in tasks]  # every candidate enabled
        self._relaxations[fixed] = (tasks, cands, relax, targets, ones)
        return tasks, cands, relax, ones

    def _weighted(self, tasks: list[int]) -> dict:
        """The relaxation's `weights` argument for these tasks (none when unweighted)."""
        return {} if self.weights is None else {"weights": self.weights[tasks]}

    def run(self, stop_at: float = np.inf, max_nodes: float = np.inf,
            force_root: bool = False) -> _TreeResult:
        """Search until proved, or until every open node's bound reaches `stop_at`, or
        `max_nodes` more nodes, or the deadline; a later call resumes where this one stopped.

        `complete` says the tree is closed: `value` is then its optimum; otherwise `bound`
        is a valid lower bound on it.  `force_root` expands the root even when late, so that
        there is always a rounded, locally improved point to build an allocation from.
        """
        self._by_pattern = {}
        if self._heap is None:
            if not all(en.any() for en in self.enabled):
                self._heap = []
            else:
                fixed = tuple(int(np.flatnonzero(en)[0]) if en.sum() == 1 else -1
                              for en in self.enabled)
                lo = np.zeros((self.M, self.S), np.int64)
                hi = np.repeat(self.N[None, :], self.M, axis=0).astype(np.int64)
                self._heap = [_Node(self._cheap_bound(fixed), 0, next(self._counter), fixed,
                                    lo, hi, solved=self._root_solution)]
        heap = self._heap
        nodes = 0
        while heap:
            node = heap[0]
            if node.bound >= self.cut:
                heapq.heappop(heap)
                continue
            work = self.work
            late = work.past(self.stop) or (self.best_X is None and work.past(self.give_up))
            if node.bound >= stop_at or nodes >= max_nodes or (late and not
                                                                 (force_root and self.nodes == 0)):
                break
            heapq.heappop(heap)
            nodes += 1
            self.work.nodes += 1
            for child in self._expand(node, self._counter):
                heapq.heappush(heap, child)
        self.nodes += nodes
        complete = not heap
        bound = self.best if complete else min(self.best, heap[0].bound)
        return _TreeResult(self.best_X, self.best, bound, self.nodes, self.qp_solves, complete)

    def _expand(self, node: _Node, counter):
        lo, hi, fixed = node.lo, node.hi, node.fixed
        if (lo.sum(axis=0) > self.N).any():
            return []
        if self.strict:  # Q ≥ 0: a fixed requirement beyond the node's upper counts is out
            rows, req = self._fixed_requirements(fixed)
            if len(rows) and not (req <= hi[rows] @ self.Q + self.ftol).all():
                return []
        sep, shared = self._pattern_bounds(fixed)
        bound = max(node.bound, sep, shared)
        all_fixed = min(fixed) >= 0
        if all_fixed and (lo == hi).all():  # a single point: evaluate exactly
            value = self.ev.total(lo)[0]
            if value < self.best:
                self._improve(lo, value)
            return []
        free = [m for m, r in enumerate(fixed) if r < 0]
        if free and np.prod([self.enabled[m].sum() for m in free]) <= LEAF_PATTERNS:
            # few patterns left: give every free task its strategy at once, each pattern
            # bounded by its pairs, rather than a QP per partial pattern
            depth = -node.neg_depth + 1
            children = []
            for combo in itertools.product(*[np.flatnonzero(self.enabled[m]) for m in free]):
                f = list(fixed)
                for m, r in zip(free, combo):
                    f[m] = int(r)
                b = max(bound, self._cheap_bound(tuple(f)))
                if b < self.cut:
                    children.append(_Node(b, -depth, next(counter), tuple(f), lo, hi))
            return children
        tasks, cands, relax, ones = self._relaxation(fixed)
        sol = None
        if relax is not None:
            sol = node.solved
            if sol is None:
                warm = node.warm[1:] if node.warm is not None and node.warm[0] == fixed else None
                sol = self._solve(relax, tasks, ones, lo, hi, warm)
            if sol.infeasible:
                return []
            uncovered = sum(self.pair[m][self.enabled[m]].min() for m, r in enumerate(fixed)
                            if r < 0 and m not in cands)
            bound = max(bound, sol.bound + uncovered)
            if node.branch is not None and node.solved is None:
                up, bm, bs, dist = node.branch
                self._pc[up, bm, bs] += max(bound - node.bound, 0.0) / max(dist, 1e-6)
                self._pc_n[up, bm, bs] += 1
        if bound >= self.cut:
            return []
        if all_fixed and sol is not None and sol.coupling is not None and \
                self.enumerator is not None and np.isfinite(self.cut) and \
                self._enum_misses < PATTERN_MISSES:
            verdict = self.enumerator().pattern(
                np.array([self.Y[m][r] for m, r in enumerate(fixed)]), sol.coupling, lo, hi,
                self.cut, self.weights)
            if verdict.complete:  # the box's best allocation is known: nothing to branch on
                if verdict.X is not None:
                    self.offer(verdict.X)
                return []
            self._enum_misses += 1
            bound = max(bound, verdict.bound)
            if bound >= self.cut:
                return []
        # an integer point to try: rounded QP counts, pair optima for tasks it does not cover
        if sol is not None:  # round the relaxation, and in strict mode also round it up
            covered = len(tasks) == self.M  # then no pair optimum is needed
            pair_X = None if covered else np.array([self.pair_x[m][r if r >= 0 else int(
                np.argmin(np.where(self.enabled[m], self.pair[m], np.inf)))]
                for m, r in enumerate(fixed)])
            for rounding in (np.rint, np.ceil) if self.strict else (np.rint,):
                point = rounding(sol.x - (INT_TOL if rounding is np.ceil else 0.0))
                if covered:
                    X = point.astype(np.int64)
                else:
                    X = pair_X.copy()
                    X[tasks] = point
                self.offer(X)
            if bound >= self.cut:
                return []
        depth = -node.neg_depth + 1
        warm = (fixed, *sol.warm) if sol is not None and sol.warm is not None else None
        if not all_fixed:
            # give a strategy to the free task whose cheapest strategy costs most
            m = max(free, key=lambda k: self.pair[k][self.enabled[k]].min())
            rs = np.flatnonzero(self.enabled[m])
            bounds = np.maximum(self._children_bounds(fixed, m, rs), bound)
            keep = bounds < self.cut
            return [_Node(b, -depth, next(counter), fixed[:m] + (r,) + fixed[m + 1:], lo, hi,
                          warm) for r, b in zip(rs[keep].tolist(), bounds[keep].tolist())]
        x = sol.x
        frac = np.abs(x - np.rint(x))
        frac[lo == hi] = -1.0
        solved: tuple = (None, None)
        if frac.max() > INT_TOL:
            m, s, solved = self._branching_variable(x, frac, node, bound, relax, tasks, ones,
                                                    warm)
            if m < 0:  # strong branching proved both children of some variable useless
                return []
            v = x[m, s]
        else:
            # Integral relaxation whose bound is not yet tight (QP tolerance): split the
            # widest box so the search still terminates.
            width = hi - lo
            m, s = np.unravel_index(np.argmax(width), width.shape)
            v = (lo[m, s] + hi[m, s]) / 2.0
        down_hi = hi.copy()
        down_hi[m, s] = int(np.floor(v))
        up_lo = lo.copy()
        up_lo[m, s] = int(np.floor(v)) + 1
        f = v - np.floor(v)
        children = []
        for up, box, dist, pre in ((0, (lo, down_hi), f, solved[0]),
                                   (1, (up_lo, hi), 1 - f, solved[1])):
            b = bound if pre is None else max(bound, pre.bound)
            if pre is not None and (pre.infeasible or b >= self.cut):
                continue
            children.append(_Node(b, -depth, next(counter), fixed, *box, warm, (up, m, s, dist),
                                  pre))
        return children

    def _solve(self, relax, tasks, ones, lo, hi, warm):
        sol = relax.solve(lo[tasks], hi[tasks], ones,
                          warm, cutoff=self.cut)
        self.qp_solves += relax.solves
        relax.solves = 0
        return sol

    def _branching_variable(self, x, frac, node, bound, relax, tasks, ones, warm):
        """Reliability branching: pseudo-costs (product rule) where they rest on `RELIABLE`
        observations per direction; otherwise both children's QPs are solved (strong
        branching), which teaches the pseudo-costs and whose solutions the children keep.

        Returns (m, s, (down solution, up solution)); m = -1 when strong branching found a
        variable both of whose children can be pruned, so the node itself can.
        """
        seen = self._pc_n > 0
        mean = self._pc[seen].sum() / self._pc_n[seen].sum() if seen.any() else 1.0
        pc = np.where(seen, self._pc / np.maximum(self._pc_n, 1), mean)
        f = x - np.floor(x)
        score = np.maximum(pc[0] * f, 1e-12) * np.maximum(pc[1] * (1 - f), 1e-12)
        score[frac <= INT_TOL] = -1.0
        unreliable = (self._pc_n.min(axis=0) < RELIABLE) & (frac > INT_TOL)
        if not self.strong:
            unreliable[:] = False
        best_ms = np.unravel_index(np.argmax(score), score.shape)
        best, best_sols, quiet = -1.0, (None, None), 0
        cut = self.cut
        for tried, k in enumerate(np.argsort(-np.where(unreliable, score, -1.0), axis=None)):
            m, s = np.unravel_index(k, score.shape)
            if not unreliable[m, s] or quiet >= LOOKAHEAD or tried >= STRONG_MAX:
                break
            v = np.floor(x[m, s])
            gains, sols = [], []
            for up in (0, 1):
                lo, hi = node.lo, node.hi
                if up:
                    lo = lo.copy()
                    lo[m, s] = v + 1
                else:
                    hi = hi.copy()
                    hi[m, s] = v
                if (lo.sum(axis=0) > self.N).any():
                    sol, b = None, np.inf
                else:
                    sol = self._solve(relax, tasks, ones, lo, hi, warm[1:] if warm else None)
                    b = np.inf if sol.infeasible else max(bound, sol.bound)
                    if np.isfinite(min(b, cut)):
                        dist = f[m, s] if not up else 1 - f[m, s]
                        self._pc[up, m, s] += (min(b, cut) - bound) / max(dist, 1e-6)
                        self._pc_n[up, m, s] += 1
                gains.append(min(b, cut) - bound)
                sols.append(sol if sol is not None else _PRUNED)
            if min(gains) >= cut - bound:  # both children pruned: so is this node
                return -1, -1, (None, None)
            sc = max(gains[0], 1e-12) * max(gains[1], 1e-12)
            if sc > best:
                best, best_ms, best_sols, quiet = sc, (m, s), tuple(sols), 0
            else:
                quiet += 1
        m, s = best_ms
        if best < 0:
            best_sols = (None, None)
        return int(m), int(s), best_sols


class _PairRoot:
    """The root node of one (task, strategy) pair, without a tree.

    Every pair gets its root (step 1 of the module docstring), and most are never refined (a
    task with fewer than `SCREEN_FROM` strategies never is; at 240 strategies about a tenth
    are), so a tree's branching, children and heap were mostly built for nothing: a pair
    root in a tree cost 0.5 ms on the paper's design, a third of it the QP.  This is the same
    computation as `_Tree.run(max_nodes=1)` on the pair: the QP bound (with the shared-traits
    bound), the rounded QP point (and, strict, the point rounded up) against the start point,
    the pair closed when the bound meets the best point.  A pair that is refined gets a tree
    seeded with `best_X` and `solution`.  Same interface as the part of `_Tree` that
    `_solve_mode` uses for pairs: `run`, `best`, `best_X`, `nodes`, `qp_solves`.
    """

    def __init__(self, Q, N, y: np.ndarray, strict: bool, ftol: float, work: _Work, stop,
                 start: np.ndarray, shared: dict) -> None:
        self.Q, self.N, self.y, self.strict, self.ftol = Q, N, y, strict, ftol
        self.work, self.stop, self.shared = work, stop, shared
        self.best_X = start.copy()
        self.best = self._value(start)
        short = np.maximum(y[0] - N @ Q, 0.0) if (Q >= 0).all() else np.zeros(len(y[0]))
        self.cheap = float(short @ short)  # `_Tree._shared_traits` with one task
        self.nodes = self.qp_solves = 0
        self.solution: NodeSolution | None = None  # the root's QP, for a tree that refines it

    def _value(self, X: np.ndarray) -> float:
        """The pair's objective at X (1×S): `Evaluator.score` for one strategy, without
        building an evaluator (720 pairs at 240 strategies a task)."""
        d = self.y[0] - X[0] @ self.Q
        if self.strict and (d > self.ftol).any():
            return np.inf
        return float(d @ d)

    def _tol(self) -> float:
        return REL_GAP * max(1.0, abs(self.best)) if np.isfinite(self.best) else 0.0

    def run(self, max_nodes: float = 1, force_root: bool = False) -> _TreeResult:
        if self.nodes or (self.work.past(self.stop) and not force_root):
            return _TreeResult(self.best_X, self.best, min(self.best, self.cheap), self.nodes,
                               self.qp_solves, False)
        self.nodes = 1
        self.work.nodes += 1
        bound = self.cheap
        relax = self.shared.get((0,))
        if relax is None:
            kind = TraitRelaxation if self.strict and self.Q.shape[0] >= TRAIT_FROM \
                else HullRelaxation
            relax = self.shared[(0,)] = kind(self.Q, self.N, [self.y], self.strict, self.ftol)
        relax.retarget([self.y])
        lo = np.zeros((1, self.Q.shape[0]), np.int64)
        sol = relax.solve(lo, self.N[None, :], [np.ones(1, bool)], None,
                          cutoff=self.best - self._tol())
        self.qp_solves += relax.solves
        relax.solves = 0
        self.solution = sol
        complete = sol.infeasible
        if not complete:
            bound = max(bound, sol.bound)
            complete = bound >= self.best - self._tol()
        if not complete:
            for up in (False, True) if self.strict else (False,):
                X = np.ceil(sol.x - INT_TOL) if up else np.rint(sol.x)
                X = np.clip(X, 0, self.N[None, :]).astype(np.int64)
                value = self._value(X)
                if value < self.best:
                    self.best_X, self.best = X, value
            complete = bound >= self.best - self._tol()
        bound = self.best if complete else min(self.best, bound)
        return _TreeResult(self.best_X, self.best, bound, 1, self.qp_solves, complete)


class _PairExact:
    """A (task, strategy) pair solved to optimality by enumeration (`enumeration.py`).

    Where the team's mesh is small this replaces a refined pair's tree: one enumeration
    costs about as much as one or two of the tree's nodes and proves the optimum, where the
    tree, flat along Qᵀ's kernel, took tens of nodes and often stopped at `PAIR_NODES` with
    a bound only.  Counted as one node.  Same interface as `_PairRoot`; `ub` is the value of
    the root's point, which limits the points the enumeration scores.
    """

    def __init__(self, enum: PairEnumerator, y: np.ndarray, work: _Work, stop,
                 ub: float = np.inf) -> None:
        self.enum, self.y, self.work, self.stop = enum, y, work, stop
        self.ub = ub  # the value of a point the pair already has (its root's), if any
        self.best_X: np.ndarray | None = None
        self.best = np.inf
        self.nodes = self.qp_solves = 0
        self.solution = None

    def run(self, max_nodes: float = 1, force_root: bool = False, **_) -> _TreeResult:
        if not self.nodes:
            if self.work.past(self.stop) and not force_root:
                return _TreeResult(None, np.inf, 0.0, 0, 0, False)
            self.nodes = 1
            self.work.nodes += 1
            self.best, self.best_X = self.enum.solve(self.y[0], self.ub)
        return _TreeResult(self.best_X, self.best, self.best, self.nodes, 0, True)


def _fits_together(Y: list[np.ndarray], reach: np.ndarray, ftol: float,
                   limit: int = 1000, expand: int = 50_000) -> bool:
    """False when no choice of one strategy per task has Σ_m ŷ_m ≤ Qᵀ N (within ftol): since
    Σ_m Qᵀx_m ≤ QᵀN, the strict program is then infeasible.  A necessary condition only, and
    cheap: as tasks are added, partial sums that exceed the team's reach are dropped, and so
    are those another partial sum undercuts in every trait; past `limit` partial sums, or
    when the next task would make more than `expand` (memory: the Pareto filter holds
    limit² × traits booleans), it answers True and leaves the question to the hull LP.
    """
    sums = np.zeros((1, len(reach)))
    for Ym in Y:
        if len(sums) * len(Ym) > expand:
            return True
        sums = (sums[:, None, :] + np.maximum(Ym - ftol, 0.0)[None, :, :]).reshape(-1, len(reach))
        sums = sums[(sums <= reach + ftol).all(axis=1)]
        if not len(sums):
            return False
        if len(sums) > limit:
            return True
        sums = _pareto_minimal(sums)
    return True


def _pareto_minimal(P: np.ndarray) -> np.ndarray:
    """The rows of P that no other row is ≤ in every column (duplicates kept once)."""
    P = np.unique(P, axis=0)
    if len(P) < 2:
        return P
    le = (P[:, None, :] <= P[None, :, :]).all(axis=2)  # le[i, j]: row i ≤ row j everywhere
    np.fill_diagonal(le, False)
    return P[~le.any(axis=0)]


def _solve_mode(Q, N, Y, strict, work: _Work, give_up=None, last=True,
                on_improve=None, weights=None) -> _TreeResult:
    """Steps 1–3 of the module docstring for one mode, on scaled data.

    `give_up` is (seconds, nodes): without a feasible point by then, the mode stops.
    `weights` (None: all 1) weight each task's term.  A pair alone is the same integer
    program times w_m, so pairs are searched unweighted and their values and bounds enter
    the joint tree times w_m; the Lagrangian table (lagrangian.py) and the count nodes
    settled by enumeration (`PairEnumerator.pattern`) price each task at μ / w_m and take
    its value times w_m (docs/solver.md).
    """
    w = np.ones(len(Y)) if weights is None else weights
    ftol = FEAS_TOL
    S = Q.shape[0]
    reach = N @ Q  # Q ≥ 0: what the whole team can supply
    lp_point = None
    if strict:
        cands = [Ym[(Ym <= reach + ftol).all(axis=1)] for Ym in Y]
        if not all(len(c) for c in cands) or not _fits_together(cands, reach, ftol):
            return _TreeResult(None, np.inf, np.inf, 0, 0, True)
        # at most half of strict's share of the time: HiGHS can overrun its limit by a second
        # on the largest LPs, and the search still needs the rest
        now = time.perf_counter()
        until = now + ((give_up or (work.deadline,))[0] - now) / 2
        # Whether the LP has a point does not change when a strategy that asks for at least
        # as much as another of its task, in every trait, is left out (the other serves in its
        # place): at 240 strategies a task 6-16 remain and the LP took 11 ms instead of 95.
        # Large teams keep every strategy: the MILP below searches those the LP uses.
        milp = len(Y) * S >= MILP_FROM
        minimal = [_pareto_minimal(c) for c in cands]  # also what feasibility.py needs
        lp = hull_lp(Q, N, cands if milp else minimal, ftol,
                     weights=True, deadline=until if np.isfinite(until) else None)
        if lp is None:
            return _TreeResult(None, np.inf, np.inf, 0, 0, True)
        lp_point, lp_weights = lp
    # 1. every (task, strategy) pair alone: a lower bound on v_m^r, exact where it matters.
    #    Each pair gets its root node first; then pairs are searched only until their bound
    #    reaches what could still beat the incumbent built from the best pairs so far.
    # Every pair's root is a _PairRoot; a pair gets a tree (`trees`) only when it is refined,
    # which starts from the root's solution: at 240 strategies a task most pairs never are.
    pairs: dict[tuple[int, int], _PairRoot] = {}
    trees: dict[tuple[int, int], _Tree] = {}
    exact: dict[tuple[int, int], _PairExact] = {}  # refined pairs solved by enumeration
    pair_relaxations: dict = {}  # one retargeted relaxation serves every pair
    full = (work.deadline, work.node_limit)
    stop = full if give_up is None else give_up  # pairs refine no later than this
    # Small teams: a pair that is refined is solved exactly by enumeration, in place of a tree
    # (the enumerator is built on the first refinement: most teams of few strategies have none)
    enumerate_pairs = ENUMERATE and PairEnumerator.fits(N)
    enum: PairEnumerator | None = None
    for m, Ym in enumerate(Y):
        for r in range(Ym.shape[0]):
            if strict and not (Ym[r] <= reach + ftol).all():
                continue  # not even the whole team meets it
            start = N[None, :] if strict else np.zeros((1, S), np.int64)
            pairs[m, r] = _PairRoot(Q, N, Ym[r:r + 1], strict, ftol, work, stop, start,
                                    pair_relaxations)
    lb = [np.full(Ym.shape[0], np.inf) for Ym in Y]
    pair_x = [np.zeros((Ym.shape[0], S), np.int64) for Ym in Y]
    done = [np.ones(Ym.shape[0], bool) for Ym in Y]  # pairs not in `pairs` are settled

    def advance(key, **limits) -> None:
        res = (trees[key] if key in trees else exact[key] if key in exact
               else pairs[key]).run(**limits)
        refined = key in trees or key in exact
        bound = res.bound if weights is None else res.bound * w[key[0]]
        lb[key[0]][key[1]] = max(bound, lb[key[0]][key[1]]) if refined else bound
        done[key[0]][key[1]] = res.complete
        if res.X is not None:
            pair_x[key[0]][key[1]] = res.X[0]

    for key in pairs:
        if work.past():  # out of time or nodes: the trivial bound, no point
            lb[key[0]][key[1]] = 0.0
            done[key[0]][key[1]] = False
            continue
        advance(key, max_nodes=1, force_root=last)
    if not all(np.isfinite(p).any() for p in lb):
        return _TreeResult(None, np.inf, np.inf, sum(t.nodes for t in pairs.values()),
                           sum(t.qp_solves for t in pairs.values()), True)

    def pair_tree(key) -> _Tree:
        """The pair's tree, built on its first refinement from its root's point and QP."""
        if key not in trees:
            root = pairs[key]
            trees[key] = _Tree(Q, N, [Y[key[0]][key[1]:key[1] + 1]], strict, ftol, work, stop,
                               incumbent=root.best_X, shared=pair_relaxations,
                               strong=PAIR_STRONG, root_solution=root.solution)
        return trees[key]

    heads = [int(np.argmin([pairs[m, r].best if (m, r) in pairs else np.inf
                            for r in range(Ym.shape[0])])) for m, Ym in enumerate(Y)]

    def enumerator() -> PairEnumerator:
        """The team's mesh, built once on first need (pairs refined, or count nodes)."""
        nonlocal enum
        if enum is None:
            enum = PairEnumerator(Q, N, strict, ftol)
        return enum

    tree = _Tree(Q, N, Y, strict, ftol, work, pair_bounds=lb, pair_x=pair_x,
                 on_improve=on_improve, weights=weights,
                 enumerator=enumerator if enumerate_pairs and PATTERN_ENUMERATE else None)
    if strict:
        tree.offer(np.array([pair_x[m][r] for m, r in enumerate(heads)]))
    else:
        X = tree.pattern_point(tuple(heads))
        if X is not None:
            tree.offer(X)
    if strict:  # relaxed, any point is feasible, and the pair heads' one does this job
        # the most demanding tasks first, staffed from what the others leave
        order = sorted(range(len(Y)), key=lambda m: -float(np.min(lb[m])))
        tree.offer(greedy(N, tree.ev, order, work.deadline if last else stop[0]))
    asked = None  # the feasibility MILP's answer, once asked (it is asked once)

    def refine_pattern(rounds: int) -> None:
        """The incumbent's strategies kept and its counts searched again by a MILP whose
        tangents are exact at the incumbent (incumbent.pattern_milp), while that improves,
        at most `rounds` times: milp_point's tangents are spread over the whole range, and
        its polished point stayed 1–8 % above Gurobi's at fleet scale."""
        for _ in range(rounds):
            if tree.best_X is None or work.past(stop):
                return
            before = tree.best
            _, strategy = tree.ev.total(tree.best_X)
            X = pattern_milp(Q, N, tree.best_X, [Y[m][r] for m, r in enumerate(strategy)],
                             strict, PATTERN_MILP_NODES, stop[0] - time.perf_counter())
            if X is None:
                return
            tree.offer(X)
            if tree.best >= before - tree._tol():
                return
    if lp_point is not None:  # strict: round the hull LP's point, to nearest and up
        tree.offer(np.rint(lp_point).astype(np.int64))
        tree.offer(np.ceil(lp_point - INT_TOL).astype(np.int64))
        if milp and FEASIBLE_FIRST and tree.best_X is None and not work.past(stop):
            # large teams without a strict point yet: the feasibility MILP first, which
            # stops at HiGHS's first point (0.01-0.4 s at fleet scale, where the MILP below
            # spends about a second at its root), so that a short limit still ends with an
            # allocation meeting every requirement; its "infeasible" is a proof
            verdict = asked = strict_feasibility(Q, N, minimal, ftol, FEASIBILITY_NODES,
                                                 stop[0] - time.perf_counter())
            if verdict.infeasible:
                return _TreeResult(None, np.inf, np.inf, sum(t.nodes for t in pairs.values()),
                                   sum(t.qp_solves for t in pairs.values()), True)
            if verdict.X is not None:
                tree.offer(verdict.X)
        if milp and not work.past(stop):
            # large teams: a MILP over the strategies the LP uses (incumbent.milp_point)
            support = [c[w > 1e-6] if (w > 1e-6).any() else c for c, w in zip(cands, lp_weights)]
            X = milp_point(Q, N, support, True, MILP_NODES, stop[0] - time.perf_counter())
            if X is None and not work.past(stop):  # the LP's strategies do not fit: all
                X = milp_point(Q, N, cands, True, MILP_NODES, stop[0] - time.perf_counter())
            if X is not None:
                tree.offer(X)
            refine_pattern(PATTERN_MILP_ROUNDS)
    if strict and tree.best_X is None and not work.past(stop):
        # no strict point yet: the integer question on its own (feasibility.py), whose
        # "infeasible" spares the strict tree from proving it node by node
        verdict = asked or strict_feasibility(Q, N, minimal, ftol,
                                              FEASIBILITY_NODES, stop[0] - time.perf_counter())
        if verdict.infeasible:
            return _TreeResult(None, np.inf, np.inf, sum(t.nodes for t in pairs.values()),
                               sum(t.qp_solves for t in pairs.values()), True)
        if verdict.X is not None:
            tree.offer(verdict.X)
        elif not work.past(stop):  # undecided: a point that leads towards one (large teams)
            X = least_shortfall(Q, N, minimal, ftol, SHORTFALL_NODES,
                                stop[0] - time.perf_counter())
            if X is not None:
                tree.offer(X)

    spent = [np.zeros(Ym.shape[0], bool) for Ym in Y]  # pairs that used their node budget

    def unsettled() -> list[np.ndarray]:
        """Per task, the pairs worth refining: not proved, within budget, and with a bound
        that could still beat the incumbent."""
        mins = np.array([p.min() for p in lb])
        cut = tree.best - tree._tol()
        return [~d & ~b & (p + mins.sum() - mins[m] < cut) & (len(p) >= SCREEN_FROM)
                for m, (p, d, b) in enumerate(zip(lb, done, spent))]

    while not work.past(full if tree.best_X is not None else stop):
        todo = unsettled()
        if not any(t.any() for t in todo):
            break
        # the unsettled pair with the lowest bound, searched until it could no longer matter
        m = min((k for k in range(len(Y)) if todo[k].any()),
                key=lambda k: lb[k][todo[k]].min())
        r = int(np.flatnonzero(todo[m])[np.argmin(lb[m][todo[m]])])
        mins = np.array([p.min() for p in lb])
        if enumerate_pairs:  # solved outright, in place of a tree
            exact[m, r] = _PairExact(enumerator(), Y[m][r:r + 1], work, stop, pairs[m, r].best)
            advance((m, r), force_root=True)
            if exact[m, r].best < np.inf:
                best_r = [int(np.argmin(p)) for p in lb]
                tree.offer(np.array([pair_x[k][b] for k, b in enumerate(best_r)]))
            continue
        refined = pair_tree((m, r))
        before = refined.nodes
        advance((m, r), stop_at=(tree.best - tree._tol() - (mins.sum() - mins[m])) / w[m],
                max_nodes=PAIR_NODES)
        # a pair that expanded nothing (past its own budget, which in auto mode ends at the
        # give-up point) cannot move now: without this the loop spun until the deadline
        spent[m][r] = refined.nodes >= PAIR_NODES or refined.nodes == before
        if done[m][r] or refined.best < np.inf:
            best_r = [int(np.argmin(p)) for p in lb]
            tree.offer(np.array([pair_x[k][b] for k, b in enumerate(best_r)]))
    nodes = sum(t.nodes for t in [*pairs.values(), *trees.values(), *exact.values()])
    qps = sum(t.qp_solves for t in [*pairs.values(), *trees.values()])
    pair = lb
    root_bound = float(sum(p.min() for p in pair))
    tol = tree._tol()
    dual = None
    if len(Y) > 1 and len(Y) * S >= LAGRANGE_FROM and tree.best > root_bound + tol \
            and not work.past(stop):
        # large teams: price the robots (lagrangian.py); each multiplier step is a node
        def halt() -> bool:
            if work.past(stop):
                return True
            work.nodes += 1
            return False

        priced_exactly = enumerate_pairs and PRICE_ENUMERATE
        dual = CouplingDual(Q, N, Y, strict, ftol, [np.isfinite(p) for p in pair],
                            enum=enumerator() if priced_exactly else None, weights=weights)
        priced_patterns: set[tuple] = set()

        def lagrangian_heuristic(pattern: tuple, points: list) -> float:
            """Incumbents from each multiplier step (`CouplingDual.ascend`): the priced
            minimisers rounded, and each new pattern of cheapest priced strategies relaxed
            over the whole box and rounded (`pattern_point`).  Without them an
            under-resourced fleet kept the heads pattern's point (+72 % on fleet team 0)
            through the 60 steps, which take most of the first second."""
            if LAGRANGIAN_HEURISTIC and not work.past(stop):
                if all(x is not None for x in points):
                    X = np.array(points)
                    tree.offer(np.rint(X).astype(np.int64))
                    if strict:
                        tree.offer(np.ceil(X - INT_TOL).astype(np.int64))
                if pattern not in priced_patterns:
                    priced_patterns.add(pattern)
                    X = tree.pattern_point(pattern)
                    if X is not None:
                        tree.offer(X)
            return tree.best

        root_bound = max(root_bound, dual.ascend(tree.best, stop=halt,
                                                 on_step=lagrangian_heuristic))
        nodes += dual.steps
        if not priced_exactly:  # each step solved every pair's box QP once
            # an int, not numpy's: the count reaches the result document (JSON)
            qps += dual.steps * sum(int(np.isfinite(p).sum()) for p in pair)
    if tree.best <= root_bound + tol:  # the pairs' bounds prove the incumbent
        return _TreeResult(tree.best_X, tree.best, root_bound, nodes, qps, True)
    # 2. strategies that cannot be part of anything better than the incumbent are dropped
    mins = np.array([p.min() for p in pair])
    tree.enabled = [p + (mins.sum() - mins[m]) < tree.best - tol for m, p in enumerate(pair)]
    if dual is not None:  # and those whose priced value cannot either
        amin = np.array([a.min() for a in dual.table])
        tree.enabled = [en & (a + dual.offset + (amin.sum() - amin[m]) < tree.best - tol)
                        for m, (en, a) in enumerate(zip(tree.enabled, dual.table))]
        tree.dual = dual

    def staff(limit: tuple[float, float]) -> None:
        """Incumbents staffed pair by pair (incumbent.staffed_by_pairs): with more species than
        traits the strict QPs are 0 near every point, so the tree's rounded points overshoot
        far more than the best ones.  The first tasks staffed take what later ones need, so
        each task in turn goes first (the order's rotations); and the strategy each task picks
        alone may not leave the others what they need, so where every pattern in every
        rotation fits in PAIRS_STAFF_MILPS pair MILPs, each pattern is staffed on its own."""
        M = len(Y)
        order = sorted(range(M), key=lambda m: -float(np.min(pair[m])))
        enabled = [Ym[en] for Ym, en in zip(Y, tree.enabled)]
        n_patterns = int(np.prod([len(c) for c in enabled]))
        if n_patterns * M * M <= PAIRS_STAFF_MILPS:
            choices = [[c[r:r + 1] for c, r in zip(enabled, rs)]
                       for rs in itertools.product(*[range(len(c)) for c in enabled])]
            rotations = M
        else:
            choices = [enabled]
            rotations = min(M, max(1, PAIRS_STAFF_MILPS // sum(len(c) for c in enabled)))
        memo: dict = {}  # the orders and patterns share many pair MILPs
        for cands_m, k in itertools.product(choices, range(rotations)):
            if work.past(limit):
                break
            X = staffed_by_pairs(N, tree.ev, cands_m, order[k:] + order[:k], PAIRS_STAFF_NODES,
                                 limit[0], memo)
            if X is not None:
                tree.offer(X)
        if RESTAFF and tree.best_X is not None and not work.past(limit):
            # then the best so far, one task's coalition at a time (incumbent.restaffed)
            X, _ = restaffed(tree.best_X, N, tree.ev, enabled, PAIRS_STAFF_NODES, limit[0], memo)
            tree.offer(X, polish=False)

    if give_up is not None:
        tree.give_up = give_up
    # Searches the tree closes within PAIRS_STAFF_AFTER nodes do not pay for staffing.
    staffed = strict and not enumerate_pairs and \
        sum(int(en.sum()) for en in tree.enabled) <= PAIRS_STAFF_MAX
    res = tree.run(max_nodes=PAIRS_STAFF_AFTER if staffed else np.inf)  # 3.
    # With a strict point the search has the whole budget, as the tree itself has; auto
    # mode's give-up point is for searches without one.  Gated by `stop`, a strict search
    # that reached this checkpoint after half the budget ended there, unstaffed (fleet-scale
    # team 1 at a 10 s limit stopped at 8.6 s).
    until = full if tree.best_X is not None else stop
    if staffed and not res.complete and not work.past(until):
        staff(until)
        res = tree.run()
    res.nodes += nodes
    res.qp_solves += qps
    res.bound = min(max(res.bound, root_bound), res.value)
    return res


def allocate(Q: np.ndarray, N: np.ndarray, Y: list[np.ndarray], mode: str = "auto",
             time_limit_s: float | None = 10.0, node_limit: int | None = None,
             on_incumbent: Callable[[Incumbent], None] | None = None,
             cancel: Callable[[], bool] | None = None, weights=None, must=None,
             objective: str = "mismatch") -> Allocation:
    """Algorithm 1 with an exact solver: strict program first, requirements dropped if infeasible.

    Q: S×U species-trait matrix (≥ 0); N: robots per species; Y: per task its P_m×U strategies.
    `time_limit_s` (None: no limit) and `node_limit` (branch-and-bound nodes over all trees;
    None: no limit) bound the search; a search bounded by nodes alone gives the same result
    on any machine under any load.  At least one of them must be set.  `on_incumbent` is
    called, on this thread, with every improving allocation as the search finds it; `cancel`
    is polled between nodes, and once it returns True the search stops as at a time limit
    (status "cancelled").

    `weights` (one per task, within limits.MIN_WEIGHT..MAX_WEIGHT; None: all 1) make the
    objective Σ_m w_m‖ŷ_m − Qᵀx_m‖²; `must` (one bool per task) and `objective`
    ("mismatch", the paper's, or "shortfall-first") make it lexicographic
    (`lexicographic.py`; docs/solver.md, "Weights, must and shortfall-first").  With every
    weight 1, no must task and "mismatch" this is the paper's program exactly.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    if time_limit_s is None and node_limit is None:
        raise ValueError("allocate needs a time limit or a node limit (or both)")
    check_problem(Q, N, Y)  # sizes and ranges, before any work
    weights = check_weights(weights, len(Y))
    must = check_must(must, len(Y))
    if objective != "mismatch" or must is not None:
        from coalition_fleet.allocation.lexicographic import allocate_lexicographic

        return allocate_lexicographic(Q, N, Y, mode, time_limit_s, node_limit, on_incumbent,
                                      cancel, weights, must, objective)
    t0 = time.perf_counter()
    seconds = np.inf if time_limit_s is None else float(time_limit_s)
    limit = np.inf if node_limit is None else int(node_limit)
    work = _Work(t0 + seconds, limit, cancel)
    Q = np.asarray(Q, float)
    N = np.asarray(N, np.int64)
    Y = [np.atleast_2d(np.asarray(Ym, float)) for Ym in Y]
    sigma = unit(Q, Y)
    Qs, Ys = Q / sigma, [Ym / sigma for Ym in Y]
    notes: list[str] = []
    nodes = qps = 0
    relaxed = mode == "relaxed"
    reporters = {False: None, True: None}
    if on_incumbent is not None:
        def reporter(strict: bool):
            ev = Evaluator(Q, Y, strict, FEAS_TOL * sigma, weights)

            def report(X: np.ndarray, _value: float) -> None:
                objective, strategy = ev.total(X)
                on_incumbent(Incumbent(X.astype(np.int64), strategy, objective, not strict,
                                       work.nodes, time.perf_counter() - t0))
            return report
        reporters = {s: reporter(s) for s in (False, True)}
    res = None
    if mode in ("auto", "strict"):
        # In auto mode a strict search that has found nothing by half its time or nodes
        # yields to the relaxed program, which then has the rest.
        give_up = (t0 + seconds / 2, limit / 2) if mode == "auto" else None
        res = _solve_mode(Qs, N, Ys, True, work, give_up, last=mode == "strict",
                          on_improve=reporters[True], weights=weights)
        nodes, qps = nodes + res.nodes, qps + res.qp_solves
        if res.X is None and mode == "auto":
            if res.complete:
                notes.append("requirements cannot all be met by this team: solved without them")
            else:
                what = "node" if work.nodes >= limit / 2 else "time"
                notes.append(f"no allocation meeting every requirement found within the {what} "
                             "limit: solved without them")
            relaxed = True
            res = None
    if res is None:
        res = _solve_mode(Qs, N, Ys, False, work, on_improve=reporters[False], weights=weights)
        nodes, qps = nodes + res.nodes, qps + res.qp_solves
    elapsed = time.perf_counter() - t0
    stopped = "cancelled" if work.cancelled() else \
        "node_limit" if work.out_of_nodes else "time_limit"
    if res.X is None:
        status = "infeasible" if res.complete else stopped
        return Allocation(status, relaxed, None, None, None, res.bound * sigma**2, nodes, qps,
                          elapsed, notes)
    X = res.X.astype(np.int64)
    ev = Evaluator(Q, Y, not relaxed, FEAS_TOL * sigma, weights)
    value, strategy = ev.total(X)
    bound = min(res.bound * sigma**2, value)
    status = "optimal" if res.complete or _gap(value, bound) <= REL_GAP else stopped
    return Allocation(status, relaxed, X, strategy, value, bound, nodes, qps, elapsed, notes)


def solve(problem: dict) -> dict:
    """Solve a problem document (schemas/problem.schema.json) into a result document.

    Raises ValueError with a one-line message for any invalid input.
    """
    from coalition_fleet.allocation.documents import parse_priorities, parse_problem

    team, library, mode, time_limit_s = parse_problem(problem)
    weights, must, objective = parse_priorities(problem)
    if mode not in MODES:
        raise ValueError(f"problem: mode must be one of {', '.join(MODES)}")
    alloc = allocate(team.Q, team.N, library.requirements(), mode, time_limit_s,
                     weights=weights, must=must, objective=objective)
    return result_document(team, library, alloc, mode, weights)


def result_document(team, library, alloc: Allocation, mode: str,
                    weights: np.ndarray | None = None) -> dict:
    """The allocation in words of the problem: per task its strategy, robots and traits.

    `objective` is the (weighted) mismatch; a lexicographic program's levels follow in
    `levels`, and each task of a weighted problem says its `weight`."""
    tasks = []
    if alloc.X is not None:
        Y = alloc.X @ team.Q
        scale = unit(team.Q, library.requirements())  # the solver's tolerance, as it used it
        for m, t in enumerate(library.tasks):
            r = int(alloc.strategy[m])
            req = t.requirements[r]
            tasks.append({
                "name": t.name,
                "strategy": r,
                "assignment": {s: int(c) for s, c in zip(team.species, alloc.X[m])},
                "traits": [float(v) for v in Y[m]],
                "requirement": [float(v) for v in req],
                "mismatch": float(np.sum((req - Y[m]) ** 2)),
                "met": met(Y[m], req, FEAS_TOL * scale),
            })
            if weights is not None:
                tasks[-1]["weight"] = float(weights[m])
        used = alloc.X.sum(axis=0)
    else:
        used = np.zeros(len(team.species), np.int64)
    return {
        "status": alloc.status,
        "relaxed": alloc.relaxed,
        "mode": mode,
        "objective": alloc.objective,
        "tasks": tasks,
        "unassigned": {s: int(n - u) for s, n, u in zip(team.species, team.N, used)},
        "stats": {
            "nodes": alloc.nodes,
            "qp_solves": alloc.qp_solves,
            "bound": float(alloc.bound) if np.isfinite(alloc.bound) else None,
            "gap": alloc.gap,
            "solve_time_s": alloc.solve_time_s,
        },
        "notes": alloc.notes,
    } | ({"levels": [{"name": n, "value": float(v), "bound": float(b)}
                     for n, v, b in alloc.levels]} if alloc.levels else {})
