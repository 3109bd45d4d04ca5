"""`allocate` on two cores: the same search, raced in another order in a second process.

Branch-and-bound time varies a great deal with the order in which it meets tasks and
species (which strategy it fixes first, which count it branches on, how ties fall).  The
second process searches the very same problem with its tasks and species permuted, which is
a different search order with no change to the search itself.  Whichever proves first wins
and the other is cancelled; if both stop at their limits, the better allocation is kept with
the better of the two proven bounds (each is a valid bound on the one optimum).

Measured in benchmarks/history/2026-12-18-solver-spinning-loop-two-cores.md; off by
default.  With a node limit each process has the whole budget, and the objective is the
same on every run, but which of two equally good allocations comes back can depend on
which process finished first.
"""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np

from coalition_fleet.allocation.lexicographic import lex_key
from coalition_fleet.allocation.solver import REL_GAP, Allocation, allocate

PROVED = ("optimal", "infeasible")


def _context():
    """Processes forked from a server that has loaded the solver and started nothing: a
    plain fork of this process would inherit the solver libraries' thread pools without
    their threads (HiGHS then waits forever in the child), and spawning reimports
    everything on every call."""
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["coalition_fleet.allocation.solver"])
    return ctx


def _permutation(n: int, seed: int) -> np.ndarray:
    p = np.random.default_rng(seed).permutation(n)
    return p if n < 2 or (p != np.arange(n)).any() else np.roll(p, 1)


def _second(Q, N, Y, mode, time_limit_s, node_limit, proved, conn, program=None) -> None:
    """The second process: search, say at once when proved, send the allocation back."""
    a = allocate(Q, N, Y, mode, time_limit_s, node_limit, cancel=proved.is_set,
                 **(program or {}))
    if a.status in PROVED:
        proved.set()
    conn.send(a)
    conn.close()


def _back(a: Allocation, tasks: np.ndarray, species: np.ndarray) -> Allocation:
    """The second process's allocation in the problem's own order of tasks and species."""
    if a.X is not None:
        X = np.empty_like(a.X)
        X[np.ix_(tasks, species)] = a.X
        strategy = np.empty_like(a.strategy)
        strategy[tasks] = a.strategy
        a.X, a.strategy = X, strategy
    return a


def allocate_raced(Q: np.ndarray, N: np.ndarray, Y: list[np.ndarray], mode: str = "auto",
                   time_limit_s: float | None = 10.0, node_limit: int | None = None,
                   seed: int = 1, weights=None, must=None,
                   objective: str = "mismatch") -> Allocation:
    """`allocate(Q, N, Y, mode, time_limit_s, node_limit, weights=, must=, objective=)`
    raced on two cores (see module docstring).  `seed` picks the second process's order of
    tasks and species; the weights and must flags follow their tasks.

    The second process comes from multiprocessing's fork server, so a script that calls this
    needs the usual `if __name__ == "__main__":` guard.
    """
    Q, N = np.asarray(Q, float), np.asarray(N, np.int64)
    Y = [np.atleast_2d(np.asarray(Ym, float)) for Ym in Y]
    t0 = time.perf_counter()
    tasks, species = _permutation(len(Y), seed), _permutation(len(N), seed + 1)
    program = {"weights": weights, "must": must, "objective": objective}
    theirs_program = {"weights": None if weights is None else np.asarray(weights, float)[tasks],
                      "must": None if must is None else np.asarray(must, bool)[tasks],
                      "objective": objective}
    ctx = _context()
    proved = ctx.Event()
    receive, send = ctx.Pipe(duplex=False)
    other = ctx.Process(target=_second, daemon=True,
                        args=(Q[species], N[species], [Y[m] for m in tasks], mode,
                              time_limit_s, node_limit, proved, send, theirs_program))
    other.start()
    send.close()
    mine = allocate(Q, N, Y, mode, time_limit_s, node_limit, cancel=proved.is_set, **program)
    if mine.status in PROVED:
        proved.set()  # the second process stops at its next node
    theirs = None
    try:
        if receive.poll(None if time_limit_s is None else time_limit_s + 30):
            theirs = _back(receive.recv(), tasks, species)
    except (EOFError, OSError):  # the second process died: this one's answer stands
        theirs = None
    other.join(timeout=10)
    if other.is_alive():
        other.kill()
    best = _better(mine, theirs)
    best.nodes = mine.nodes + (theirs.nodes if theirs else 0)
    best.qp_solves = mine.qp_solves + (theirs.qp_solves if theirs else 0)
    best.solve_time_s = time.perf_counter() - t0
    return best


def _better(a: Allocation, b: Allocation | None) -> Allocation:
    """The allocation to return: a proof first, then Algorithm 1's preference (requirements
    met over relaxed), then the lower objective with the higher of the two bounds."""
    if b is None or a.status in PROVED:
        return a
    if b.status in PROVED:
        return b
    if (a.X is None) != (b.X is None):
        return a if a.X is not None else b
    if a.X is None:
        return a
    if a.relaxed != b.relaxed:  # one met every requirement: it wins, as Algorithm 1 says
        return b if a.relaxed else a
    if a.levels or b.levels:  # lexicographic: level by level; each keeps its own bound
        return a if lex_key(a) <= lex_key(b) else b
    best = a if a.objective <= b.objective else b
    best.bound = min(best.objective, max(a.bound, b.bound))
    if best.gap is not None and best.gap <= REL_GAP:
        best.status = "optimal"
    elif "cancelled" in (a.status, b.status):
        best.status = a.status if a.status != "cancelled" else b.status
    return best
