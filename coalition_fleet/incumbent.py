"""Integer solutions for the branch-and-bound: exact evaluation, rounding and local search.

Given integer counts X the best strategy of each task is a lookup, so the program's objective
(eq. opt) at X is Σ_m min_r ‖ŷ_m^(r) − Qᵀx_m‖², the minimum taken over the strategies whose
requirements Qᵀx_m meets (eq. desired-task-req) in strict mode.
"""

from __future__ import annotations

import time

import numpy as np

SHORTFALL_PRICE = 1e4  # per squared unit of unmet requirement, in the solver's scaled units


class Evaluator:
    """The objective at integer points, over every strategy of every task."""

    def __init__(self, Q: np.ndarray, Y: list[np.ndarray], strict: bool, ftol: float) -> None:
        self.Q, self.Y, self.strict, self.ftol = Q, Y, strict, ftol

    def costs(self, m: int, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cost and best strategy of task m for each row of xs (K×S); inf where none is met."""
        traits = np.atleast_2d(xs) @ self.Q  # K×U
        D = self.Y[m][None, :, :] - traits[:, None, :]  # K×P×U
        err = np.einsum("kpu,kpu->kp", D, D)
        if self.strict:
            err = np.where((D <= self.ftol).all(axis=2), err, np.inf)
        r = err.argmin(axis=1)
        return err[np.arange(len(r)), r], r

    def merit(self, m: int, xs: np.ndarray) -> np.ndarray:
        """What the heuristics descend on: the cost plus a heavy price on unmet requirements.

        Finite everywhere, so a search that starts from an allocation missing requirements
        (strict mode) is led towards one meeting them instead of being stuck at inf.
        """
        traits = np.atleast_2d(xs) @ self.Q
        D = self.Y[m][None, :, :] - traits[:, None, :]
        err = np.einsum("kpu,kpu->kp", D, D)
        if self.strict:
            short = np.maximum(D - self.ftol, 0.0)
            err = err + SHORTFALL_PRICE * np.einsum("kpu,kpu->kp", short, short)
        return err.min(axis=1)

    def total(self, X: np.ndarray) -> tuple[float, np.ndarray]:
        out = [self.costs(m, X[m]) for m in range(X.shape[0])]
        return float(sum(c[0] for c, _ in out)), np.array([r[0] for _, r in out])


def repair(X: np.ndarray, N: np.ndarray, ev: Evaluator) -> np.ndarray:
    """Make Σ_m x_m ≤ N by removing, one at a time, the robot whose loss costs least."""
    X = np.clip(X, 0, N[None, :]).astype(np.int64)
    over = np.flatnonzero(X.sum(axis=0) > N)
    if not len(over):
        return X
    cur = np.array([ev.merit(m, X[m])[0] for m in range(X.shape[0])])
    eye = np.eye(X.shape[1], dtype=np.int64)
    for s in over:
        # merit change of removing one robot of species s from each task, kept up to date
        loss = np.array([ev.merit(m, X[m] - eye[s])[0] - cur[m] if X[m, s] > 0 else np.inf
                         for m in range(X.shape[0])])
        for _ in range(int(X[:, s].sum() - N[s])):
            m = int(np.argmin(loss))
            X[m, s] -= 1
            cur[m] += loss[m]
            loss[m] = ev.merit(m, X[m] - eye[s])[0] - cur[m] if X[m, s] > 0 else np.inf
    return X


def _delta(new: np.ndarray, old: float) -> np.ndarray:
    """new − old, with unmet (inf) targets never chosen and leaving an unmet state preferred."""
    with np.errstate(invalid="ignore"):
        return np.where(np.isinf(new), np.inf, new - old)


def local_search(X: np.ndarray, N: np.ndarray, ev: Evaluator, max_moves: int = 200,
                 tol: float = 1e-12, deadline: float = np.inf) -> tuple[np.ndarray, float]:
    """Best-improvement descent on the merit over add, remove, swap-species and
    move-between-tasks steps; returns the point and its exact objective."""
    X = X.copy()
    M, S = X.shape
    eye = np.eye(S, dtype=np.int64)
    cur = np.array([ev.merit(m, X[m])[0] for m in range(M)])
    for _ in range(max_moves):
        if time.perf_counter() > deadline:
            break
        free = N - X.sum(axis=0)
        scale = 1.0 + float(np.abs(cur).sum()) if np.isfinite(cur).all() else 1.0
        best_delta, best_X = -tol * scale, None
        add = np.empty((M, S))
        rem = np.empty((M, S))
        for m in range(M):
            plus = X[m] + eye
            minus = X[m] - eye
            c_plus = ev.merit(m, plus)
            c_minus = np.where(X[m] > 0, ev.merit(m, np.maximum(minus, 0)), np.inf)
            add[m] = _delta(c_plus, cur[m])
            rem[m] = _delta(c_minus, cur[m])
            # swap one robot of species a for one of species b inside task m
            swaps = (X[m][None, None, :] - eye[:, None, :] + eye[None, :, :]).reshape(S * S, S)
            ok = ((X[m] > 0)[:, None] & (free > 0)[None, :]).reshape(-1)
            ok &= ~np.eye(S, dtype=bool).reshape(-1)
            if ok.any():
                c_swap = np.full(S * S, np.inf)
                c_swap[ok] = _delta(ev.merit(m, swaps[ok]), cur[m])
                k = int(np.argmin(c_swap))
                if c_swap[k] < best_delta:
                    best_delta, best_X = c_swap[k], (m, swaps[k])
        add_ok = np.where(free[None, :] > 0, add, np.inf)
        m, s = np.unravel_index(np.argmin(add_ok), add_ok.shape)
        if add_ok[m, s] < best_delta:
            best_delta, best_X = add_ok[m, s], (m, X[m] + eye[s])
        m, s = np.unravel_index(np.argmin(rem), rem.shape)
        if rem[m, s] < best_delta:
            best_delta, best_X = rem[m, s], (m, X[m] - eye[s])
        if M > 1:  # move one robot of species s from task a to task b
            with np.errstate(invalid="ignore"):
                move = rem[:, None, :] + add[None, :, :]
            move = np.where(np.isnan(move), np.inf, move)
            move[np.arange(M), np.arange(M), :] = np.inf
            a, b, s = np.unravel_index(np.argmin(move), move.shape)
            if move[a, b, s] < best_delta:
                best_delta = move[a, b, s]
                best_X = None
                X[a, s] -= 1
                X[b, s] += 1
                cur[a] = ev.merit(a, X[a])[0]
                cur[b] = ev.merit(b, X[b])[0]
                continue
        if best_X is None:
            break
        m, x = best_X
        X[m] = x
        cur[m] = ev.merit(m, x)[0]
    return X, ev.total(X)[0]
