"""Token buckets: how many requests a requester, and everyone together, may make a second.

The task service takes at most `per_requester` requests a second from one requester (the
requester named by the query's key, docs/protocol.md "Tasks") and at most `total` from all
of them, each with a burst of as many.  A requester flooding the service is refused, counted
and told, while another requester's requests still get through, up to the total.  Requesters
are remembered in a bounded table (the least recently seen forgotten), so made-up names cost
bounded memory.  Pure: the caller passes the monotonic time.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

MAX_REQUESTERS = 1024  # requesters whose buckets are remembered


@dataclass
class Bucket:
    """One token bucket: `rate` tokens a second, at most `rate` held (the burst)."""

    rate: float
    tokens: float = -1.0  # full on first use
    at: float = 0.0

    def take(self, now: float) -> bool:
        if self.tokens < 0:
            self.tokens, self.at = self.rate, now
        self.tokens = min(self.rate, self.tokens + max(0.0, now - self.at) * self.rate)
        self.at = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


@dataclass
class Rates:
    """A bucket per requester and one for all (module docstring)."""

    per_requester: float
    total: float
    buckets: OrderedDict[str, Bucket] = field(default_factory=OrderedDict)
    everyone: Bucket | None = None

    def refusal(self, requester: str, now: float) -> str | None:
        """None if this request may go on; else why not (one line).  A request refused for
        its requester's own rate does not use up the total."""
        bucket = self.buckets.pop(requester, None) or Bucket(self.per_requester)
        self.buckets[requester] = bucket  # newest last
        while len(self.buckets) > MAX_REQUESTERS:
            self.buckets.popitem(last=False)
        if not bucket.take(now):
            return (f"busy: at most {self.per_requester:g} task requests a second from one "
                    "requester")
        if self.everyone is None:
            self.everyone = Bucket(self.total)
        if not self.everyone.take(now):
            return f"busy: at most {self.total:g} task requests a second in all"
        return None
