"""The one inbox between Zenoh's callbacks and a daemon's own thread: bounded, never blocking.

Zenoh runs subscriber callbacks on its own threads; a callback that blocks or works holds up
every later sample of the session, and one that calls Zenoh from inside can deadlock it.  So
every callback of the SDK, the recorder, the console and the Foxglove bridge only puts what
arrived here, and one thread of the daemon takes it off (docs/architecture.md, "Threads").

Bounded, because an unbounded queue turns a flood, or a consumer stuck in a robot's callback,
into memory without end.  When it is full, `put` drops the new item and counts it in
`dropped` (never silently; its owner shows the count) rather than block Zenoh's thread; what
is already queued stays, in order.  `close()` ends it: the consumer gets what was queued
before, then `Closed`; later puts are refused (and not counted: nothing is listening).

Bounded in bytes as well as in items (`max_bytes`, with the size the caller gives each put):
100,000 items of 64 KiB each were 6 GiB, and one robot flooding its own key grew the
coordinator by 1.9 GiB in 20 s (issue 39).  And it has two lanes: items put `urgent` (a
daemon's own queries, presence, timers' news) are taken before the others, from a room of
their own (`urgent_size`), so that a queue full of a flooder's messages neither delays nor
crowds out what the daemon must answer promptly.  Within a lane the order is kept.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from typing import Any

Empty = queue.Empty  # `get` timed out


class Closed(Exception):
    """The inbox was closed and everything put before has been taken."""


class Inbox:
    """A bounded FIFO of items for one consumer thread (module docstring)."""

    def __init__(self, maxsize: int, max_bytes: int | None = None,
                 urgent_size: int = 0) -> None:
        if maxsize < 1:
            raise ValueError(f"an inbox holds at least 1 item, not {maxsize}")
        if max_bytes is not None and max_bytes < 1:
            raise ValueError(f"an inbox holds at least 1 byte, not {max_bytes}")
        self.maxsize, self.max_bytes, self.urgent_size = maxsize, max_bytes, urgent_size
        self.dropped = 0  # items refused because it was full
        self.dropped_bytes = 0  # ... of which the sizes given (`put(size=)`) add up to this
        self.bytes = 0  # the sizes of the items queued now (ordinary lane)
        self._items: deque = deque()  # (item, size)
        self._urgent: deque = deque()
        self._ready = threading.Condition(threading.Lock())
        self._closed = False

    def put(self, item: Any, size: int = 0, urgent: bool = False) -> bool:
        """Queue `item` without blocking; False if it was dropped (full in items or in
        bytes, counted) or the inbox is closed.  `size`: what it holds, in bytes, as the
        caller counts it; `urgent`: taken before the ordinary items (an inbox made without
        `urgent_size` has one lane, and `urgent` is ignored)."""
        with self._ready:
            if self._closed:
                return False
            if urgent and self.urgent_size:
                if len(self._urgent) >= self.urgent_size:
                    self.dropped += 1
                    return False
                self._urgent.append(item)
            elif len(self._items) >= self.maxsize or (
                    self.max_bytes is not None and self.bytes + size > self.max_bytes):
                self.dropped += 1
                self.dropped_bytes += size
                return False
            else:
                self._items.append((item, size))
                self.bytes += size
            self._ready.notify()
            return True

    def get(self, timeout: float | None = None) -> Any:
        """The oldest item, waiting at most `timeout` seconds (None: until one comes).
        Raises `Empty` on timeout, `Closed` once closed and drained."""
        with self._ready:
            if timeout is None:
                while not self._items and not self._urgent and not self._closed:
                    self._ready.wait()
            else:
                end = time.monotonic() + max(0.0, timeout)
                while not self._items and not self._urgent and not self._closed:
                    left = end - time.monotonic()
                    if left <= 0:
                        raise Empty
                    self._ready.wait(left)
            if self._urgent:
                return self._urgent.popleft()
            if self._items:
                item, size = self._items.popleft()
                self.bytes -= size
                return item
            raise Closed

    def close(self) -> None:
        """No more puts; the consumer drains what is queued, then gets `Closed`."""
        with self._ready:
            self._closed = True
            self._ready.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

    def __len__(self) -> int:
        return len(self._items) + len(self._urgent)

    @property
    def ordinary(self) -> int:
        """Items waiting in the ordinary lane (not urgent)."""
        return len(self._items)
