"""Each task's life, read from a recorded log (`coalition-fleet log tasks LOG.mcap`).

The recorder logs every `task_state/1` (each change of a task's life) and every
`task_book/1` (the leader's book, after each request: what was asked, by whom).  This reads
them back, in log order, into one `TaskLife` per task: when it was submitted, started and
ended, how long it waited and ran, how it ended, and every state it went through.  A task
submitted again under the same name after it ended is a new life.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from coalition_fleet.logs.reading import read

ENDED = ("completed", "failed", "cancelled")


@dataclass
class TaskLife:
    """One task's life as the log tells it."""

    task: str
    source: str = ""
    priority: str = ""
    requester: str = ""
    request_id: str | None = None
    submitted: float | None = None  # wall-clock seconds (Unix time)
    started: float | None = None
    ended: float | None = None
    state: str = ""  # the last one logged
    why: str = ""
    states: list[str] = field(default_factory=list)  # every state, in order, repeats folded
    largest_coalition: int = 0

    @property
    def waited_s(self) -> float | None:
        """From submitted to started (a coalition first held it)."""
        return None if self.submitted is None or self.started is None else \
            self.started - self.submitted

    @property
    def ran_s(self) -> float | None:
        """From started to ended."""
        return None if self.started is None or self.ended is None else self.ended - self.started


def task_lives(path: str | Path) -> list[TaskLife]:
    """Every task's lives in the log at `path`, in the order they began; ValueError (one
    line) for a file that is not a readable log."""
    lives: list[TaskLife] = []
    current: dict[str, TaskLife] = {}
    requesters: dict[str, str] = {}  # request id → requester, from the books
    for m in read(path):
        if m.message_type == "task_book/1":
            for t in m.data.get("tasks", []):
                if t.get("request_id") and t.get("requester"):
                    requesters[t["request_id"]] = t["requester"]
            continue
        if m.message_type != "task_state/1":
            continue
        d = m.data
        life = current.get(d["task"])
        if life is None or (life.state in ENDED and d["state"] not in ENDED):
            life = current[d["task"]] = TaskLife(d["task"])
            lives.append(life)
        life.source, life.priority = d["source"], d["priority"]
        life.request_id = d.get("request_id")
        life.submitted = d.get("submitted") if d.get("submitted") is not None else life.submitted
        life.started = d.get("started") if d.get("started") is not None else life.started
        life.ended = d.get("ended")
        life.state, life.why = d["state"], d["why"]
        if not life.states or life.states[-1] != d["state"]:
            life.states.append(d["state"])
        life.largest_coalition = max(life.largest_coalition, len(d.get("coalition", [])))
    for life in lives:
        life.requester = requesters.get(life.request_id or "", "")
    return lives
