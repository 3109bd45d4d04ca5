"""Whether a node's constraints admit any point: one HiGHS LP model per relaxation (highspy).

ProxSuite does not certify infeasibility, so strict nodes it cannot settle are decided by an
LP (relaxation.py).  Through `scipy.optimize.linprog` each such LP cost 2–4 ms, nearly all of
it in building and checking the model again; the nodes of one relaxation differ only in
their variables' box (and, in hull form, in a few coefficients), so one highspy model is
built once, and a node changes its column bounds and re-solves from the last basis: about
0.1 ms.  On NA's strict teams (240 strategies a task) these LPs were a third of a search.
"""

from __future__ import annotations

import highspy
import numpy as np
from scipy.sparse import csc_matrix

_ABSENT = 1e19  # bounds beyond this are absent (ProxSuite writes 1e20)
_INFEASIBLE = highspy.HighsModelStatus.kInfeasible


def highs_model(cost: np.ndarray, A: csc_matrix, row_lower: np.ndarray, row_upper: np.ndarray,
                col_lower: np.ndarray, col_upper: np.ndarray,
                time_limit: float | None = None,
                integer: np.ndarray | None = None) -> highspy.Highs:
    """min costᵀx over {row_lower ≤ A x ≤ row_upper, col_lower ≤ x ≤ col_upper} as a silent,
    single-threaded HiGHS model, ready to `run` (±kHighsInf for absent sides).

    Passing arrays straight to highspy skips what `scipy.optimize.linprog` adds around the same
    solver (argument checks, conversions, a result object): for the hull LP of the paper's
    design that was half of its 3.8 ms.  `integer` (bool per column) makes it a MILP.
    """
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = A.shape[1], A.shape[0]
    lp.col_cost_ = cost
    lp.col_lower_, lp.col_upper_ = col_lower, col_upper
    lp.row_lower_, lp.row_upper_ = row_lower, row_upper
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_, lp.a_matrix_.index_, lp.a_matrix_.value_ = A.indptr, A.indices, A.data
    if integer is not None:
        lp.integrality_ = [highspy.HighsVarType.kInteger if i else highspy.HighsVarType.kContinuous
                           for i in integer]
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("threads", 1)
    if time_limit is not None:
        h.setOptionValue("time_limit", float(time_limit))
    h.passModel(lp)
    return h


class NodeLP:
    """{x : A x = b, l ≤ C x ≤ u, lb ≤ x ≤ ub}: does it have a point?

    A is fixed; C and its sides l, u are given per call (retargeting a relaxation changes the
    sides, hull form some coefficients of C), and the model is rebuilt only when C changes.
    """

    def __init__(self, A: np.ndarray, b: np.ndarray) -> None:
        self._A, self._b = A, b
        self._key: tuple | None = None  # (C, l, u) the model holds
        self._highs: highspy.Highs | None = None
        self._cols = np.zeros(0, np.int32)
        self._keep = np.zeros(0, bool)

    def _build(self, C: np.ndarray, lo: np.ndarray, up: np.ndarray) -> None:
        n = C.shape[1] if C.shape[0] else self._A.shape[1]
        keep = (lo > -_ABSENT) | (up < _ABSENT)  # rows with a side
        rows = np.vstack([self._A.reshape(-1, n), C[keep]])
        low, high = self._sides(lo[keep], up[keep])
        self._highs = highs_model(np.zeros(n), csc_matrix(rows), low, high, np.zeros(n),
                                  np.zeros(n))
        self._cols, self._keep = np.arange(n, dtype=np.int32), keep

    def _sides(self, lo: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        inf = highspy.kHighsInf
        return (np.r_[self._b, np.where(lo > -_ABSENT, lo, -inf)],
                np.r_[self._b, np.where(up < _ABSENT, up, inf)])

    def infeasible(self, lb: np.ndarray, ub: np.ndarray, C: np.ndarray, lo: np.ndarray,
                   up: np.ndarray) -> bool:
        """True when no point meets the rows within the box lb ≤ x ≤ ub."""
        key = self._key
        if key is None or not np.array_equal(C, key[0]) or \
                not np.array_equal((lo > -_ABSENT) | (up < _ABSENT), self._keep):
            self._build(C, lo, up)
        elif not (np.array_equal(lo, key[1]) and np.array_equal(up, key[2])):
            low, high = self._sides(lo[self._keep], up[self._keep])
            rows = np.arange(len(low), dtype=np.int32)
            self._highs.changeRowsBounds(len(rows), rows, low, high)
        self._key = (C.copy(), lo.copy(), up.copy())
        h = self._highs
        h.changeColsBounds(len(self._cols), self._cols, np.asarray(lb, float),
                           np.asarray(ub, float))
        h.run()
        return h.getModelStatus() == _INFEASIBLE
