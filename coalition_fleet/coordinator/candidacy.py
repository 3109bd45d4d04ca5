"""This coordinator's candidacy on the bus (docs/protocol.md, "Leadership"): its candidate
token, the queryable that verifies it, and the verification of other candidates.

The verifying answer is a constant, given by a thread of its own from the queryable's FIFO
channel (never inside a Zenoh callback), so that two coordinators starting at once verify
each other while their event threads are busy.  A verification asks a candidate's key and
tells who answered through `on_verified`, from a short-lived thread: one round trip, never
on the event thread.  The decisions are the core's (`Election`, core.py).
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable

import zenoh

from coalition_fleet.coordinator.leadership import candidate_session
from coalition_fleet.protocol import Keys

log = logging.getLogger("coalition_fleet.coordinator")
ANSWERS_QUEUED = 64  # verification queries waiting for an answer; more wait in Zenoh


class Candidacy:
    """The candidate's token and answers, and the questions to others (module docstring)."""

    def __init__(self, session: zenoh.Session, keys: Keys, name: str, verify_s: float,
                 on_verified: Callable[[str, str | None], None]) -> None:
        self.session, self.keys, self.name = session, keys, name
        self.verify_s = verify_s
        self.on_verified = on_verified
        mine = keys.coordinator(f"candidate/{name}")
        self._queryable = session.declare_queryable(
            mine, zenoh.handlers.FifoChannel(ANSWERS_QUEUED))
        self._answers = threading.Thread(target=self._answer, daemon=True,
                                         name="candidacy")
        self._answers.start()
        self._token = session.liveliness().declare_token(mine)
        self._alive = session.liveliness().declare_token(keys.coordinator("alive"))

    def _answer(self) -> None:
        try:
            for query in self._queryable.handler:
                try:
                    with query:
                        query.reply(query.key_expr, b"")
                except zenoh.ZError as exc:  # the querier left
                    log.debug("candidacy answer not sent: %s", exc)
        except zenoh.ZError:  # the session closed
            return

    def others(self) -> list[str]:
        """The candidates standing now, asked outright: a subscriber's history may come
        later, and a younger coordinator must not lead (and publish) even for a moment."""
        names = []
        for reply in self.session.liveliness().get(self.keys.coordinator("candidate/*"),
                                                   timeout=self.verify_s):
            if reply.ok is not None:
                names.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return names

    def verify(self, name: str) -> str | None:
        """The session id that answers a query on candidate `name`'s key: the one its name
        names if that one answers, else another that did, or None.  Every reply is heard
        (no consolidation): a stranger answering every candidate query first once hid the
        real candidate's answer (zenoh's default consolidation kept one reply a key), and a
        standby saw no leader and led beside it (issue 39)."""
        want, other = candidate_session(name), None
        try:
            for reply in self.session.get(self.keys.coordinator(f"candidate/{name}"),
                                          timeout=self.verify_s,
                                          consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is not None and reply.replier_id is not None:
                    zid = str(getattr(reply.replier_id, "zid", reply.replier_id))
                    if zid == want:
                        return zid
                    other = other or zid
        except zenoh.ZError:  # the session is closing: nobody verified
            return None
        return other

    def verify_later(self, name: str) -> None:
        threading.Thread(target=lambda: self.on_verified(name, self.verify(name)),
                         daemon=True, name="verify-candidate").start()

    def close(self) -> None:
        for thing in (self._alive, self._token, self._queryable):
            with contextlib.suppress(zenoh.ZError):  # the session closed first: gone anyway
                thing.undeclare()
