"""A Lagrangian bound on the coupling constraint Σ_m x_m ≤ N, for large teams.

The only link between tasks is Σ_m x_m ≤ N (eq. num_agent_consv).  Pricing it with μ ≥ 0
splits the program into one problem per (task, strategy) pair,

    φ_m^r(μ) = min  ‖Qᵀx − ŷ_m^r‖² + μᵀx   over 0 ≤ x ≤ N   (strict: Qᵀx ≥ ŷ_m^r − ftol),

and for every μ ≥ 0 and every node whose strategy pattern is (r_m) (free tasks: their best
enabled strategy)

    Σ_m φ_m^{r_m}(μ) − μᵀN  ≤  the node's optimum,

because the node's box lies inside 0 ≤ x ≤ N and the pair problems relax integrality.  So
one table a_m^r = φ_m^r(μ*) at good multipliers μ* bounds every node of the tree by a
lookup, with the competition for robots priced in, where the pair bounds v_m^r ignore it.

At fleet scale (8 tasks, 10 species, 5 strategies) the tasks' best coalitions ask for about
twice the team, so that is where the search's bound was weakest: the pair bounds gave
28,000–72,000 at the root against optima of 1–2 × 10⁵, and 1,500 nodes raised them to
84,000–114,000; after 60 multiplier steps (about 1 s) this bound was 104,000–106,000.

μ is found by projected subgradient ascent (Polyak steps towards the incumbent's value,
shrinking when no step improves): the subgradient at μ is Σ_m x_m(μ) − N at the pairs'
minimisers.  The pair problems are solved by ProxSuite, one model per pair changing only its
linear term, and each value is the safeguarded bound at ProxSuite's point (as in
`relaxation.py`), so the table is valid whatever the QP's accuracy; on teams whose mesh is
small (`enumeration.py`) they are solved exactly over the integer counts instead, which
gives a stronger table.  A fixed number of steps, so a node-limited search stays a function
of its input.

With task weights w_m (Σ_m w_m‖ŷ_m − Qᵀx_m‖²) a pair's priced problem is
min w_m‖Qᵀx − ŷ‖² + μᵀx = w_m · φ(μ / w_m): the unweighted pair at the price μ / w_m, times
w_m, so the same pairs serve and the bound stays valid (a lower bound times w_m > 0).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import proxsuite

from coalition_fleet.allocation.enumeration import PairEnumerator

INF = 1e20
EPS = 1e-9
STEPS = 60  # multiplier steps (each solves every pair once)
SHRINK_AFTER = 5  # steps without a better bound before the step length shrinks
SHRINK = 0.7


class _PricedPair:
    """φ(μ) of one (task, strategy) pair: a box QP whose linear term carries the price."""

    def __init__(self, Q: np.ndarray, N: np.ndarray, y: np.ndarray, strict: bool,
                 ftol: float, H: np.ndarray) -> None:
        S, U = Q.shape
        self.Q, self.y, self.strict = Q, y, strict
        self.H = H
        self.g0 = -2.0 * Q @ y
        self.const = float(y @ y)
        self.lb, self.ub = np.zeros(S), N.astype(float)
        self.l_rows = np.maximum(y - ftol, 0.0)
        rows = U if strict else 0
        qp = proxsuite.proxqp.dense.QP(S, 0, rows, True)
        qp.settings.eps_abs = EPS
        qp.settings.eps_rel = 0.0
        qp.settings.max_iter = 1000
        C = Q.T if strict else None
        qp.init(H, self.g0, None, None, C, self.l_rows if strict else None,
                np.full(U, INF) if strict else None, self.lb, self.ub, True)
        self.qp = qp

    def value(self, mu: np.ndarray) -> tuple[float, np.ndarray]:
        """A lower bound on φ(μ) (equal to it at convergence) and the QP's point."""
        g = self.g0 + mu
        self.qp.update(g=g, update_preconditioner=False)
        self.qp.solve()
        res = self.qp.results
        x = np.minimum(np.maximum(res.x, self.lb), self.ub)
        Hx = self.H @ x
        c = Hx + g
        bound = self.const - 0.5 * float(x @ Hx)
        if self.strict:  # rows Qᵀx ≥ l: only their negative multipliers count
            zm = np.minimum(res.z[: len(self.l_rows)], 0.0)
            c = c + self.Q @ zm
            bound -= float(zm @ self.l_rows)
        bound += float(c @ np.where(c > 0, self.lb, self.ub))
        return bound, x


class _EnumeratedPair:
    """φ(μ) of one pair exactly, over the team's integer counts (`PairEnumerator.priced`).

    For teams whose mesh is small.  In strict mode the relaxed pair problem is nearly worthless
    with more species than traits (its continuous optimum meets the requirements with almost
    no overshoot), and the integer one is not: on the growth family's 12 tasks × 4 species the
    priced bound at the same multipliers was 0.056 and 0.121 against 0.001 and 0.000."""

    def __init__(self, enum: PairEnumerator, y: np.ndarray) -> None:
        self.enum, self.y = enum, y

    def value(self, mu: np.ndarray) -> tuple[float, np.ndarray | None]:
        return self.enum.priced(self.y, mu)


class CouplingDual:
    """The Lagrangian bound of a team's program over the (task, strategy) pairs in play.

    `candidates[m]` flags the strategies of task m that can be part of a solution (the
    others get +inf).  `ascend` searches μ; `table` and `offset` are then the best bound's
    a_m^r and −μᵀN, so that a pattern's bound is Σ_m a_m^{r_m} + offset.
    """

    def __init__(self, Q: np.ndarray, N: np.ndarray, Y: list[np.ndarray], strict: bool,
                 ftol: float, candidates: list[np.ndarray],
                 enum: PairEnumerator | None = None, weights: np.ndarray | None = None) -> None:
        self.N = N.astype(float)
        self.weights = weights  # w_m per task (None: all 1; module docstring)
        H = 2.0 * Q @ Q.T

        def pair(y: np.ndarray) -> _PricedPair | _EnumeratedPair:
            return _EnumeratedPair(enum, y) if enum is not None else \
                _PricedPair(Q, N, y, strict, ftol, H)

        self.pairs = [[pair(Ym[r]) if ok[r] else None for r in range(len(Ym))]
                      for Ym, ok in zip(Y, candidates)]
        self.table = [np.full(len(Ym), np.inf) for Ym in Y]
        self.offset = 0.0
        self.best = -np.inf
        self.mu = np.zeros(len(N))
        self.steps = 0
        self.last: tuple[tuple, list] = ((), [])  # the last step's minimisers (`ascend`)

    def _evaluate(self, mu: np.ndarray) -> tuple[float, list[np.ndarray], np.ndarray]:
        table, used = [], np.zeros(len(self.N))
        total = -float(mu @ self.N)
        pattern, chosen = [], []
        for m, row in enumerate(self.pairs):
            values = np.full(len(row), np.inf)
            points: list[np.ndarray | None] = [None] * len(row)
            wm = None if self.weights is None else float(self.weights[m])
            for r, pair in enumerate(row):
                if pair is None:
                    continue
                if wm is None:
                    values[r], points[r] = pair.value(mu)
                else:  # w_m · φ(μ / w_m)
                    v, points[r] = pair.value(mu / wm)
                    values[r] = wm * v
            r = int(np.argmin(values))
            total += float(values[r])
            if points[r] is not None:
                used += points[r]
            pattern.append(r)
            chosen.append(points[r])
            table.append(values)
        self.last = (tuple(pattern), chosen)
        return total, table, used - self.N

    def ascend(self, target: float, steps: int | None = None,
               stop: Callable[[], bool] | None = None,
               on_step: Callable[[tuple, list], float] | None = None) -> float:
        """Projected subgradient steps on μ (`STEPS` unless told) towards `target` (the
        incumbent's value, or any value above the bound); returns the best bound.  `stop` is
        polled between steps (the caller's limits).

        `on_step(pattern, points)` is called after each step with the pattern of the pairs'
        minimisers (per task its cheapest priced strategy) and their points (per task an
        S-vector, None where enumerated): priced, the tasks' points nearly share the team,
        so they are where a caller's primal heuristic starts (a Lagrangian heuristic).  It
        returns the incumbent's value, which becomes the steps' target: the better the
        incumbent, the better aimed the Polyak steps."""
        steps = STEPS if steps is None else steps
        mu = self.mu.copy()
        scale, quiet = 2.0, 0
        for _ in range(steps):
            if stop is not None and stop():
                break
            value, table, sub = self._evaluate(mu)
            self.steps += 1
            if not np.isfinite(value):
                break
            if on_step is not None:
                target = min(target, on_step(*self.last))
            if value > self.best:
                self.best, self.table, self.mu = value, table, mu.copy()
                self.offset = -float(mu @ self.N)
                quiet = 0
            else:
                quiet += 1
                if quiet >= SHRINK_AFTER:
                    scale, quiet = scale * SHRINK, 0
            goal = target if np.isfinite(target) and target > value else \
                abs(value) * 1.5 + 1e-6
            norm = float(sub @ sub)
            if norm <= 1e-18:  # the pairs' minimisers fit the team: μ is optimal
                break
            mu = np.maximum(mu + scale * (goal - value) / norm * sub, 0.0)
        return self.best

    def pattern(self, fixed: tuple, enabled: list[np.ndarray]) -> float:
        """The bound of a pattern (−1: free, its best enabled strategy)."""
        total = self.offset
        for m, r in enumerate(fixed):
            a = self.table[m]
            total += float(a[r]) if r >= 0 else float(a[enabled[m]].min(initial=np.inf))
        return total
