"""The threads the coordinator hands slow work to, so that its event thread never waits on
it: ad-hoc solves for `coordinator/solve` queries, and plan explanations.

Both are bounded.  The solve worker takes one query at a time with at most `depth` more
waiting and refuses the rest with a one-line reason; the explainer keeps only the newest
plan to explain, since an explanation of a plan already replaced helps no one.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from collections.abc import Callable

log = logging.getLogger("coalition_fleet.coordinator")
SOLVE_LIMIT_S = 10.0  # the most an ad-hoc solve query may take
SOLVE_DEPTH = 2  # queries waiting behind the one being solved; more are refused


def reply_json(query, obj) -> None:
    """Answer a query with a JSON document (docs/protocol.md, "Queryables")."""
    query.reply(query.key_expr, json.dumps(obj, default=float).encode(),
                encoding="application/json")


class SolveWorker:
    """`coordinator/solve`: a problem document in, a result document out (schemas/)."""

    def __init__(self, on_reject: Callable[[str, str], None], limit_s: float = SOLVE_LIMIT_S,
                 depth: int = SOLVE_DEPTH) -> None:
        self.on_reject = on_reject
        self.limit_s = limit_s
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._thread = threading.Thread(target=self._run, name="solve-worker", daemon=True)
        self._thread.start()

    def submit(self, query) -> bool:
        """Queue a query; False (nothing queued) when the worker is full."""
        try:
            self._queue.put_nowait(query)
            return True
        except queue.Full:
            return False

    def close(self) -> None:
        self._queue.put(None)  # after what is queued (a full queue waits for the worker)
        self._thread.join(timeout=self.limit_s + 5)

    def _run(self) -> None:
        from coalition_fleet.allocation.solver import solve

        while (query := self._queue.get()) is not None:
            with query:
                try:
                    raw = query.payload.to_bytes() if query.payload is not None else b"null"
                    problem = json.loads(raw)
                    if isinstance(problem, dict):  # an ad-hoc solve is capped
                        problem["time_limit_s"] = min(float(problem.get("time_limit_s", 10)),
                                                      self.limit_s)
                    result = solve(problem)
                except (ValueError, TypeError, RecursionError) as exc:
                    reason = "nested too deeply" if isinstance(exc, RecursionError) \
                        else str(exc)
                    self.on_reject(str(query.key_expr), reason)
                    self._answer(query.reply_err, reason.encode())
                    continue
                self._answer(lambda r, q=query: reply_json(q, r), result)

    @staticmethod
    def _answer(send, *args) -> None:
        try:
            send(*args)
        except Exception as exc:  # the querier left, or the session closed: nothing to do
            log.debug("solve reply not sent: %s", exc)


class Explainer:
    """Explains the newest final plan on its own thread; `on_done(number, explanation)`."""

    def __init__(self, on_done: Callable[[int, dict], None]) -> None:
        self.on_done = on_done
        self._job: tuple[int, Callable[[], dict]] | None = None
        self._changed = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="explainer", daemon=True)
        self._thread.start()

    def submit(self, number: int, explain: Callable[[], dict]) -> None:
        """Explain plan `number` next, in place of any plan still waiting."""
        with self._changed:
            self._job = (number, explain)
            self._changed.notify()

    def close(self) -> None:
        with self._changed:
            self._stop = True
            self._changed.notify()
        self._thread.join(timeout=10)

    def _run(self) -> None:
        while True:
            with self._changed:
                self._changed.wait_for(lambda: self._stop or self._job is not None)
                if self._stop:
                    return
                (number, explain), self._job = self._job, None
            try:
                self.on_done(number, explain())
            except Exception:  # an explanation bug must not stop the next plan's
                log.exception("explaining plan %d failed", number)


class Landing:
    """Publishers, never put on, on the keys each present robot sends the coordinator
    (`keys_of(agent)`), declared on their own thread on a session at the coordinator's
    router; undeclared when the robot goes.

    Why (zenoh 1.10, docs/reliability.md, "Ten thousand robots"): a router holds a cached
    route only for a key something at it has declared.  A robot's publisher declares its
    keys at the robot's own router; the router they reach the coordinator through has no
    such key and computes each sample's route afresh, in time proportional to the keys it
    holds under `agent/` (every robot's, from their liveliness tokens).  With 10,000 robots
    that router forwarded 216 of 4,000 advertisements a second, and a token's undeclaration
    queued behind the rest for more than 30 s.  A publisher declared here for the key gives
    the coordinator's router the key and its route: 4,000 a second, and the undeclaration in
    a millisecond (benchmarks/mesh_tokens.py).  At most `limit` robots are held."""

    def __init__(self, session, keys_of: Callable[[str], list[str]], limit: int) -> None:
        self.session = session
        self.keys_of = keys_of
        self.limit = limit
        self.held: dict[str, list] = {}  # agent → its publishers (the thread's own)
        self._queue: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="landing", daemon=True)
        self._thread.start()

    def note(self, agent: str, present: bool) -> None:
        """An agent appeared (its token) or went; never waits."""
        self._queue.put((agent, present))

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=10)

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            agent, present = item
            try:
                if present and agent not in self.held and len(self.held) < self.limit:
                    self.held[agent] = [self.session.declare_publisher(k)
                                        for k in self.keys_of(agent)]
                elif not present:
                    for p in self.held.pop(agent, ()):
                        p.undeclare()
            except Exception as exc:  # closing, or a key no publisher can take: no harm
                log.debug("landing for %s not changed: %s", agent, exc)
