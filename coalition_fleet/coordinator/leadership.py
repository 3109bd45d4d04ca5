"""Which coordinator leads: the oldest live candidate (docs/protocol.md, "Leadership").

Every coordinator holds a liveliness token `coordinator/candidate/<epoch>-<zid>-<n>` (its start
time in ns and its Zenoh session id), and answers queries on that same key.  A candidate
counts once it is verified: its name is plausible and a query on its key is answered by the
session its name names, so a stray token cannot silence the leader (a token is not a
session).  The one whose epoch is smallest leads; the others stand by and publish nothing.
A leader that sees another candidate appear re-stamps its assignments with a fresh epoch,
so that after a healed split agents follow the one leader left and never a stale one.
Plain state: the daemon tells it what the bus says and acts on its decisions.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

EARLIEST_NS = 1_577_836_800 * 10**9  # 2020-01-01: no coordinator started before
AHEAD_NS = 24 * 3600 * 10**9  # a candidate's clock may run at most a day ahead of ours
PATIENCE_NS = 3 * 10**9  # waited at most for older candidates' verifications, in all


def plausible(name: str, now_ns: int | None = None) -> bool:
    """Whether a candidate name could be a coordinator's: `<start ns>-<pid>-<n>` with a start
    time after 2020 and at most a day ahead of this clock.  A stray token such as
    `0-0-0` would otherwise be the oldest candidate, and the leader would stand down for a
    candidate that never leads."""
    head, _, rest = name.partition("-")
    now = time.time_ns() if now_ns is None else now_ns
    return head.isdigit() and len(head) <= 20 and bool(rest) and \
        EARLIEST_NS <= int(head) <= now + AHEAD_NS


def candidate_session(name: str) -> str:
    """The Zenoh session id a candidate name names (`<epoch>-<zid>-<n>`)."""
    parts = name.split("-")
    return parts[1] if len(parts) >= 3 else ""


def seniority(name: str) -> tuple[int, str]:
    """Sort key of a candidate name: its epoch first (unparseable names last)."""
    head, _, rest = name.partition("-")
    return (int(head) if head.isdigit() else 2**63, rest)


@dataclass
class Election:
    """This coordinator's candidacy and the candidates it knows of."""

    epoch: int = field(default_factory=time.time_ns)
    candidates: set[str] = field(default_factory=set)
    leading: bool = False
    name: str = ""

    def __post_init__(self) -> None:
        if not self.name:
            self.name = f"{self.epoch}-{os.getpid()}-0"  # the daemon names it by its session

    ignored: int = 0  # candidate tokens seen and not counted: implausible or unverified
    pending: set[str] = field(default_factory=set)  # plausible, awaiting verification
    owed: bool = False  # a candidate joined while an older one awaited verification
    patience_ns: int = PATIENCE_NS  # the longest a decision waits for pending candidates
    waiting_since: int | None = None  # wall ns: since when a decision waits for them

    def seen(self, name: str, present: bool, now_ns: int | None = None) -> bool:
        """A candidate token came or went; True if it must now be verified (`verified`)."""
        if not present:
            self.candidates.discard(name)
            self.pending.discard(name)
            return False
        if name == self.name or name in self.candidates:
            self.candidates.add(name)
            return False
        if not plausible(name, now_ns):
            self.ignored += 1
            return False
        self.pending.add(name)
        return True

    def verified(self, name: str, replier: str | None) -> None:
        """The answer to a query on a pending candidate's key: `replier` is the session id
        that answered (None: nobody did).  It counts only if it is the one its name names."""
        if name not in self.pending:
            return  # gone meanwhile
        self.pending.discard(name)
        if replier is not None and candidate_session(name) == replier:
            self.candidates.add(name)
        else:
            self.ignored += 1

    def decide(self, joined: bool = False, now_ns: int | None = None) -> str | None:
        """"lead", "stand by", "re-stamp" (we lead and another appeared) or None.  While an
        older candidate awaits verification, a coordinator waits: one that does not lead
        does not take the lead, and one that leads does not re-stamp yet.  A re-stamp then
        would be a third epoch, from a coordinator about to stand by, and it could be later
        than the one the older leader stamps as it comes back (a healed split: robots
        would follow the one that stood down).  The re-stamp is owed, and made once no
        older candidate is pending, if this one still leads.

        It waits `patience_ns` at most, from the first decision it held off, however many
        candidates come meanwhile: tokens trickling in 1.5 s apart, each pending for the
        2 s its verification may take, kept a standby from taking over for good (issue 39).
        A real coordinator's verification takes one round trip; after that the pending ones
        are decided without."""
        now = time.time_ns() if now_ns is None else now_ns
        lead = min(self.candidates | {self.name}, key=seniority) == self.name
        if any(seniority(p) < seniority(self.name) for p in self.pending):
            if not lead:  # an older verified one leads anyway: nothing to wait for
                self.waiting_since = None
                self.owed |= joined and self.leading
                return None
            if self.waiting_since is None:  # it would lead (or re-stamp): wait, not for ever
                self.waiting_since = now
            if now - self.waiting_since < self.patience_ns:
                self.owed |= joined and self.leading
                return None
        else:
            self.waiting_since = None
        joined, self.owed = joined or self.owed, False
        if lead and not self.leading:
            self.leading = True
            self.restamp(now_ns)
            return "lead"
        if not lead and self.leading:
            self.leading = False
            return "stand by"
        if lead and joined:
            self.restamp(now_ns)
            return "re-stamp"
        return None

    def restamp(self, now_ns: int | None = None) -> None:
        """A new epoch, later than any this coordinator used: its assignments come after.
        `now_ns` is the wall clock (the core passes the shell's; None: this machine's)."""
        self.epoch = max(time.time_ns() if now_ns is None else now_ns, self.epoch + 1)

    @property
    def count(self) -> int:
        return len(self.candidates | {self.name})
