"""The leader's queryables (docs/protocol.md, "Queryables"): declared when it takes the lead,
undeclared when it stands by, answered on the event thread.

A query's callback only enqueues it; `answer` replies from the event thread, so every
answer comes from one consistent moment of the core's state, and from the plan the
assignments came from.  `coordinator/solve` is slow: it goes to the solve worker, which
replies from its own thread, or is refused at once when the worker is full.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Mapping

import zenoh

from coalition_fleet.coordinator import queries
from coalition_fleet.coordinator.task_book import MAX_REQUEST_BYTES
from coalition_fleet.coordinator.workers import SolveWorker, reply_json
from coalition_fleet.protocol import Keys, encode

log = logging.getLogger("coalition_fleet.coordinator")
LEAVES = ("status", "plan", "tasks", "strategies", "solve", "tasks/submit", "tasks/cancel")
BUSY = "busy: the solve worker is full, try again later"


class Queryables:
    """The leader's queryables (module docstring)."""

    def __init__(self, session: zenoh.Session, keys: Keys,
                 enqueue: Callable[[tuple], object]) -> None:
        self.session, self.keys, self.enqueue = session, keys, enqueue
        self._declared: list = []

    def declare(self) -> None:
        def on_query(leaf: str) -> Callable:
            return lambda query: self.enqueue(("query", leaf, query))

        # a task request's key may name its requester: tasks/submit/<requester>
        self._declared = [self.session.declare_queryable(
            self.keys.coordinator(leaf + ("/**" if leaf.startswith("tasks/") else "")),
            on_query(leaf)) for leaf in LEAVES]

    def undeclare(self) -> None:
        for q in self._declared:
            q.undeclare()
        self._declared = []

    def answer(self, leaf: str, query, *, status: Callable[[], dict], plan: dict | None,
               task_set: Callable[[], dict], library, solver: SolveWorker) -> str | None:
        """Reply to `query` on `leaf`; the reason if it was refused (to be counted)."""
        if leaf == "solve":  # slow: on the solve worker, which replies
            if solver.submit(query):
                return None
            with query:
                query.reply_err(BUSY.encode())
            return BUSY
        answer = {"status": status, "plan": lambda: plan, "tasks": task_set,
                  "strategies": lambda: queries.strategies(library)}[leaf]
        with query:
            try:
                doc = answer()
                if doc is None:
                    query.reply_err(b"no plan yet")
                else:
                    reply_json(query, doc)
            except zenoh.ZError as exc:  # the querier left, or we are closing
                log.debug("reply to %s not sent: %s", leaf, exc)
        return None

    @staticmethod
    def request(query) -> tuple[object, str | None]:
        """A task query's JSON document, or why it is not one: its size is checked before
        it is read."""
        payload = query.payload.to_bytes() if query.payload is not None else b""
        if len(payload) > MAX_REQUEST_BYTES:
            return None, f"a task request of {len(payload)} bytes: at most {MAX_REQUEST_BYTES}"
        try:
            return json.loads(payload), None
        except (ValueError, RecursionError):
            return None, "a task request is a JSON object (UTF-8)"

    @staticmethod
    def reply_book(query, document: Mapping | None) -> None:
        """Answer a query for the task book with the task_book/1 this coordinator holds
        (msgpack, as published); none held: no reply, so the asker hears from others."""
        try:
            with query:
                if document is not None:
                    query.reply(query.key_expr, encode(dict(document)))
        except (zenoh.ZError, ValueError) as exc:  # the querier left, or we are closing
            log.debug("task book reply not sent: %s", exc)

    @staticmethod
    def reply(query, document: Mapping | None, error: str | None) -> None:
        """Answer a query the core decided on: a JSON document, or a one-line refusal."""
        try:
            with query:
                if error is not None:
                    query.reply_err(error.encode())
                else:
                    reply_json(query, dict(document))
        except zenoh.ZError as exc:  # the querier left, or we are closing
            log.debug("task reply not sent: %s", exc)
