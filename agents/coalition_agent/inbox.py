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

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError(f"an inbox holds at least 1 item, not {maxsize}")
        self.maxsize = maxsize
        self.dropped = 0  # items refused because it was full
        self._items: deque = deque()
        self._ready = threading.Condition(threading.Lock())
        self._closed = False

    def put(self, item: Any) -> bool:
        """Queue `item` without blocking; False if it was dropped (full, counted) or the
        inbox is closed."""
        with self._ready:
            if self._closed:
                return False
            if len(self._items) >= self.maxsize:
                self.dropped += 1
                return False
            self._items.append(item)
            self._ready.notify()
            return True

    def get(self, timeout: float | None = None) -> Any:
        """The oldest item, waiting at most `timeout` seconds (None: until one comes).
        Raises `Empty` on timeout, `Closed` once closed and drained."""
        with self._ready:
            if timeout is None:
                while not self._items and not self._closed:
                    self._ready.wait()
            else:
                end = time.monotonic() + max(0.0, timeout)
                while not self._items and not self._closed:
                    left = end - time.monotonic()
                    if left <= 0:
                        raise Empty
                    self._ready.wait(left)
            if self._items:
                return self._items.popleft()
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
        return len(self._items)
