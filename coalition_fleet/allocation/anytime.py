"""An allocation solved on its own thread, readable while it improves.

The coordinator must not leave a fleet without a plan while a large team's search runs to its
proof: it publishes the best allocation found within a planning budget and a better one if
the search proves it later.  `AnytimeSolve` is that search: `allocate` on a worker thread,
its improving incumbents (`allocate(on_incumbent=)`) kept as they arrive, cancellable when
the team changes under it.  No Zenoh here: the coordinator decides what to publish.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from coalition_fleet.allocation.solver import Allocation, Incumbent, allocate


class AnytimeSolve:
    """`allocate(Q, N, Y, mode, time_limit_s, weights=, must=, objective=)` on a daemon
    thread.

    `best` is the latest (best) incumbent, `result` the final `Allocation` once `done`.
    `on_change` is called on the worker thread after each incumbent and when the search
    ends (proved, at its limit or cancelled), so that a daemon can wake its own thread.
    """

    def __init__(self, Q: np.ndarray, N: np.ndarray, Y: list[np.ndarray], mode: str = "auto",
                 time_limit_s: float | None = 10.0, node_limit: int | None = None,
                 on_change: Callable[[], None] | None = None, weights=None, must=None,
                 objective: str = "mismatch") -> None:
        self._args = (Q, N, Y, mode, time_limit_s, node_limit)
        self._program = {"weights": weights, "must": must, "objective": objective}
        self._on_change = on_change
        self._changed = threading.Condition()
        self._cancel = threading.Event()
        self.best: Incumbent | None = None
        self.result: Allocation | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="anytime-solve", daemon=True)

    def start(self) -> AnytimeSolve:
        self._thread.start()
        return self

    @property
    def done(self) -> bool:
        return self.result is not None or self.error is not None

    def cancel(self) -> None:
        """Stop the search at its next node; `result` then has status "cancelled"."""
        self._cancel.set()

    def wait(self, timeout: float | None) -> bool:
        """Wait until the search has ended (True) or `timeout` seconds have passed."""
        with self._changed:
            self._changed.wait_for(lambda: self.done, timeout)
        return self.done

    def wait_first(self, timeout: float | None = None) -> bool:
        """Wait until there is something to publish: an incumbent, or the end of the search."""
        with self._changed:
            self._changed.wait_for(lambda: self.done or self.best is not None, timeout)
        return self.done or self.best is not None

    def _offer(self, inc: Incumbent) -> None:
        with self._changed:
            self.best = inc
            self._changed.notify_all()
        if self._on_change is not None:
            self._on_change()

    def _run(self) -> None:
        Q, N, Y, mode, time_limit_s, node_limit = self._args
        try:
            result = allocate(Q, N, Y, mode, time_limit_s, node_limit,
                              on_incumbent=self._offer, cancel=self._cancel.is_set,
                              **self._program)
            error = None
        except Exception as exc:  # reported to the caller, who decides; never lost silently
            result, error = None, exc
        with self._changed:
            self.result, self.error = result, error
            self._changed.notify_all()
        if self._on_change is not None:
            self._on_change()
