"""When a requirement counts as met: the one rule that the solver, explanations, plans, the
console and the tests share.

A coalition meets a strategy when it provides every trait at least as required, less a
tolerance of `FEAS_TOL` times the problem's unit: the largest trait or requirement value in
it, and at least 1.  The tolerance is relative so that traits counted in grams and in tonnes
behave alike, and it is the unit the solver scales the program by, so that what the solver
proves and what a plan reports can never disagree about the same allocation.
"""

from __future__ import annotations

import numpy as np

FEAS_TOL = 1e-9  # requirements count as met within this, relative to the problem's unit


def unit(Q: np.ndarray, Y: list[np.ndarray]) -> float:
    """The problem's unit: the largest trait or requirement value, at least 1."""
    return max(1.0, float(np.abs(Q).max(initial=0.0)),
               max((float(np.abs(Ym).max(initial=0.0)) for Ym in Y), default=0.0))


def tolerance(Q: np.ndarray, Y: list[np.ndarray]) -> float:
    """How far below a requirement a provided trait may fall and still meet it."""
    return FEAS_TOL * unit(Q, Y)


def met(provided: np.ndarray, required: np.ndarray, tol: float) -> bool:
    """Whether `provided` (U traits) meets `required` (U traits) within `tol`."""
    return bool(np.all(np.asarray(provided) >= np.asarray(required) - tol))


def shortfall(provided: np.ndarray, required: np.ndarray, tol: float) -> np.ndarray:
    """Per trait, how much is missing beyond the tolerance (0 where the trait is met)."""
    gap = np.asarray(required, float) - np.asarray(provided, float)
    return np.where(gap > tol, gap, 0.0)
