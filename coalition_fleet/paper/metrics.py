"""The paper's evaluation metrics ("Metrics"): trait mismatch, robot utilisation, success rate.

Every metric takes an assignment X (M×S counts), the team's Q (S×U) and N (S), and the
reference strategies Ŷ_m (P_m×U per task) the assignment is judged against: the strategies
known to solve the tasks, not the ones a method believed in.

Where the paper's formulas leave a choice, we take:

- E_exact(x_m) = min_r ‖ŷ_m^(r) − Qᵀx_m‖₂ / ‖ŷ_m^(r)‖₂ (eq. extraiterr): the relative error
  to the nearest strategy, each strategy normalised by its own size.
- E_min(x_m) = min_r ‖max(ŷ_m^(r) − Qᵀx_m, 0)‖₂ / ‖ŷ_m^(r)‖₂ (eq. mintraiterr): the relative
  shortfall of the strategy nearest to being met.  Over-provision is not penalised, and
  E_min = 0 exactly when some strategy's requirements are all met.  (The paper's case split
  "if ŷ > Qᵀx, else 0" is read per trait, since a vector inequality would leave partly met
  requirements undefined.)
- RU(x_m) = x_mᵀ1 / Nᵀ1 (eq. util); a team's RU is the sum over its tasks.
- SR = successes / runs × 100 (eq. taskperf).
- "Requirements met" (`meets`) is the plans' rule, `coalition_fleet.allocation.requirements`:
  met within FEAS_TOL times the problem's unit, so that the paper and a plan never disagree
  about the same coalition.

A strategy of all zeros is normalised by 1 instead of 0 (its error is then absolute).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coalition_fleet.allocation.requirements import met, tolerance


def _norms(Ym: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(Ym, axis=1)
    return np.where(n > 0, n, 1.0)


def exact_mismatch(x: np.ndarray, Q: np.ndarray, Ym: np.ndarray) -> float:
    """E_exact for one task: relative distance of Qᵀx to the nearest strategy (eq. extraiterr)."""
    y = np.asarray(x, float) @ np.asarray(Q, float)
    Ym = np.atleast_2d(np.asarray(Ym, float))
    return float((np.linalg.norm(Ym - y, axis=1) / _norms(Ym)).min())


def min_mismatch(x: np.ndarray, Q: np.ndarray, Ym: np.ndarray) -> float:
    """E_min for one task: relative shortfall of the strategy nearest to being met
    (eq. mintraiterr); 0 when one strategy is fully met."""
    y = np.asarray(x, float) @ np.asarray(Q, float)
    Ym = np.atleast_2d(np.asarray(Ym, float))
    short = np.maximum(Ym - y, 0.0)
    return float((np.linalg.norm(short, axis=1) / _norms(Ym)).min())


def utilisation(x: np.ndarray, N: np.ndarray) -> float:
    """RU for one task: the share of the team's robots it recruits (eq. util)."""
    total = float(np.sum(N))
    return float(np.sum(x)) / total if total > 0 else 0.0


def meets(x: np.ndarray, Q: np.ndarray, Ym: np.ndarray, tol: float | None = None) -> bool:
    """True when Qᵀx meets every requirement of at least one strategy, by the rule plans use
    (`requirements.met`), so that a paper's "requirements met" and a plan's agree.

    `tol` is the problem's tolerance (`requirements.tolerance` of Q and every task's
    strategies, as `score_tasks` passes it); alone, a task is its own problem."""
    y = np.asarray(x, float) @ np.asarray(Q, float)
    Ym = np.atleast_2d(np.asarray(Ym, float))
    if tol is None:
        tol = tolerance(np.asarray(Q, float), [Ym])
    return any(met(y, row, tol) for row in Ym)


def success_rate(successes: int, runs: int) -> float:
    """SR = successes / runs × 100 (eq. taskperf)."""
    return 100.0 * successes / runs if runs else float("nan")


@dataclass(frozen=True)
class TaskScores:
    e_min: float
    e_exact: float
    ru: float
    met: bool


def score_tasks(X: np.ndarray, Q: np.ndarray, N: np.ndarray,
                Y: list[np.ndarray]) -> list[TaskScores]:
    """Every metric for every task of one assignment."""
    X = np.asarray(X)
    if X.shape != (len(Y), len(N)):
        raise ValueError(f"assignment has shape {X.shape}, expected {(len(Y), len(N))}")
    tol = tolerance(np.asarray(Q, float), [np.atleast_2d(np.asarray(Ym, float)) for Ym in Y])
    return [TaskScores(min_mismatch(X[m], Q, Y[m]), exact_mismatch(X[m], Q, Y[m]),
                       utilisation(X[m], N), meets(X[m], Q, Y[m], tol)) for m in range(len(Y))]
