"""A command's output read line by line with a bound on the wait, so a test waits for what
the command says (its readiness signal), never for a time, and never hangs on a pipe."""

from __future__ import annotations

import queue
import subprocess
import threading
import time


class Lines:
    """The stdout lines of `proc`, read on a thread of their own; `until` waits for one."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc, self.seen = proc, []
        self._q: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._q.put(line)
        self._q.put(None)  # the end of the output

    def until(self, text: str, timeout: float) -> str:
        """The first line from now on that contains `text`; AssertionError with what came
        if the output ends, or nothing matches within `timeout` seconds."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self._q.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no {text!r} in {timeout:g} s: "
                                     + "".join(self.seen)[-3000:]) from None
            if line is None:
                raise AssertionError(f"the output ended without {text!r}: "
                                     + "".join(self.seen)[-3000:])
            self.seen.append(line)
            if text in line:
                return line

    @property
    def text(self) -> str:
        return "".join(self.seen)
