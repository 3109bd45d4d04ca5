"""The threads the coordinator hands slow work to, so that its event thread never waits on
it: ad-hoc solves for `coordinator/solve` queries, plan explanations, and the declarations
that hold robots' keys at its router (`Landing`).

All are bounded.  The solve worker takes one query at a time with at most `depth` more
waiting and refuses the rest with a one-line reason; the explainer keeps only the newest
plan to explain, since an explanation of a plan already replaced helps no one.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from collections.abc import Callable

from coalition_agent.keys import Keys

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
    """Publishers, never put on, on the keys robots send the coordinator, declared on their
    own thread on a session at the coordinator's router: a robot's advertisement key while
    its token is present, and its other keys (`leaves`) once it has sent on them; all
    undeclared when the token goes.  At most `limit` robots are held.

    Why (zenoh 1.10, docs/reliability.md, "Ten thousand robots"): a router holds a cached
    route only for a key something at it has declared.  A robot's publisher declares its
    keys at the robot's own router; the router they reach the coordinator through has no
    such key and computes each sample's route afresh, in time proportional to the keys it
    holds under `agent/` (every robot's, from their liveliness tokens).  With 10,000 robots
    that router forwarded 216 of 4,000 advertisements a second, and a token's undeclaration
    queued behind them for more than 30 s.  A publisher declared here for the key gives the
    coordinator's router the key and its route (benchmarks/mesh_tokens.py); it is declared
    at a robot's first advertisement, since its token may take long to come through a busy
    mesh, and meanwhile every advertisement costs the router a route.  Each
    declaration costs the router the same time once, so keys a robot never sends on (acks
    and status, for robots that do neither) are not declared."""

    def __init__(self, session, keys: Keys, limit: int,
                 leaves: tuple[str, ...] = ("ack", "status")) -> None:
        self.session = session
        self.keys = keys
        self.limit = limit
        self.leaves = leaves
        self.held: dict[str, dict[str, object]] = {}  # agent → leaf → publisher (thread's)
        # agent → leaves already queued (the caller's); at most `limit` agents, so an agent
        # refused for room is asked for again on its next advertisement
        self._asked: dict[str, set[str]] = {}
        self._queue: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._run, name="landing", daemon=True)
        self._thread.start()

    def present(self, agent: str, present: bool) -> None:
        """An agent's token appeared or went (the event thread); never waits."""
        if present:
            self._ask(agent, "advertisement")
        elif self._asked.pop(agent, None) is not None:
            self._queue.put((agent, None))

    def sent(self, agent: str, leaf: str) -> None:
        """An agent sent on its `leaf` key (the event thread); never waits.  Its
        advertisement's key is held from its first, token or not: the token may come after
        many more (the caller releases agents whose advertisement expired, `keep`)."""
        if leaf in self.leaves or leaf == "advertisement":
            self._ask(agent, leaf)

    def keep(self, agents: set[str]) -> None:
        """Release every agent held but not in `agents` (the event thread)."""
        for agent in self._asked.keys() - agents:
            self.present(agent, False)

    def _ask(self, agent: str, leaf: str) -> None:
        leaves = self._asked.get(agent)
        if leaves is None:
            if len(self._asked) >= self.limit:
                return
            leaves = self._asked[agent] = set()
        if leaf not in leaves:
            leaves.add(leaf)
            self._queue.put((agent, leaf))

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=10)

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            agent, leaf = item
            try:
                if leaf is None:
                    for p in self.held.pop(agent, {}).values():
                        p.undeclare()
                else:  # the caller keeps within `limit`
                    mine = self.held.setdefault(agent, {})
                    if leaf not in mine:
                        mine[leaf] = self.session.declare_publisher(
                            self.keys.agent(agent, leaf))
            except Exception as exc:  # closing, or a key no publisher can take: no harm
                log.debug("landing for %s not changed: %s", agent, exc)
