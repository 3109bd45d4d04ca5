"""The task service's latency: a submit to its task active, and to its first assignment.

    .venv/bin/python benchmarks/tasks.py [--sizes 13 1000] [--queued 100] [--rounds 10]
        [--priority high] [--json OUT.json] [--markdown OUT.md]

A plain Zenoh router, the coordinator in its own process (`coalition-fleet coordinator`, the
Robotarium mission's tasks and strategies), and n robots in one client session
(tests/support/crowd.py: a liveliness token and an advertisement per robot; the Robotarium
team's 13 robots, or that team's species repeated to n).  Before measuring, `--queued`
tasks are submitted at `--queued-priority`, low by default (each a library task's strategy
under a new name): the book then holds them, 32 planned at a time and the rest waiting, as
a busy operator's queue would.  Each round submits one task at `--priority` (a library
strategy under a new name, placed on the map) and measures, from the moment the query is
sent (CLOCK_MONOTONIC, one process):
- to the submit's answer (the task, queued);
- to its `task_state/1` going `active` (heard by a raw subscriber);
- to the first `assignment/1` naming it (heard by the crowd's session).
Then it is cancelled, and the next round waits for its `cancelled` state.  Medians and the
90th percentile over the rounds, per size.  Figures depend on the machine: docs/protocol.md
("Measured") gives them with the machine's state.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

import zenoh  # noqa: E402
from coalition_agent import client_config  # noqa: E402
from support.crowd import Crowd  # noqa: E402
from support.fleet import FLEET, LIBRARY, TASKS, free_port, listening  # noqa: E402

from coalition_fleet.allocation.documents import library_document  # noqa: E402
from coalition_fleet.coordinator import router_config  # noqa: E402
from coalition_fleet.protocol import Keys, decode  # noqa: E402

FLEET_NAME = "robotarium"


def team(n: int) -> list[tuple[str, str]]:
    """n robots: the Robotarium team's species, in its proportions (its 13 ids for 13)."""
    base = [(aid, sp.name) for aid, sp in FLEET.agents()]
    if n == len(base):
        return base
    return [(f"{base[k % len(base)][1]}-{k}", base[k % len(base)][1]) for k in range(n)]


class Bench:
    """One fleet size: router, coordinator process, crowd, and what the bus says."""

    def __init__(self, n: int, workdir: Path) -> None:
        port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.router = zenoh.open(router_config([self.endpoint]))
        (workdir / "tasks.toml").write_text("".join(
            f'[[task]]\nname = "{t.name}"\nlat = 33.7\nlon = -84.39\n' for t in TASKS))
        (workdir / "strategies.json").write_text(json.dumps(library_document(LIBRARY)))
        self.coordinator = subprocess.Popen(
            [sys.executable, "-m", "coalition_fleet.cli", "coordinator", "--fleet", FLEET_NAME,
             "--tasks", str(workdir / "tasks.toml"),
             "--strategies", str(workdir / "strategies.json"),
             "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", self.endpoint],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.keys = Keys(FLEET_NAME)
        self.crowd = Crowd(self.endpoint, FLEET_NAME,
                           {sp.name: dict(sp.traits) for sp in FLEET.species})
        self.lock = threading.Lock()
        self.active: dict[str, float] = {}  # task → when its state went active
        self.cancelled: dict[str, float] = {}
        self.assigned: dict[str, float] = {}  # task → its first assignment heard
        self.session = zenoh.open(client_config([self.endpoint]))
        self.subs = [
            self.session.declare_subscriber(self.keys.task_state("*"), self._on_state),
            self.crowd.session.declare_subscriber(self.keys.agents("assignment"),
                                                  self._on_assignment)]
        self.n = n

    def join(self) -> None:
        """The robots join, once the coordinator listens (a crowd advertises once)."""
        for aid, species in team(self.n):
            self.crowd.join(aid, species)

    def _on_state(self, sample) -> None:
        now = time.monotonic()
        msg = decode(sample.payload.to_bytes(), "task_state/1")
        with self.lock:
            if msg["state"] == "active":
                self.active.setdefault(msg["task"], now)
            elif msg["state"] == "cancelled":
                self.cancelled.setdefault(msg["task"], now)

    def _on_assignment(self, sample) -> None:
        now = time.monotonic()
        msg = decode(sample.payload.to_bytes(), "assignment/1")
        if msg.get("task"):
            with self.lock:
                self.assigned.setdefault(msg["task"], now)

    def query(self, leaf: str, doc: dict) -> tuple[dict | None, str | None]:
        for reply in self.session.get(self.keys.coordinator(f"{leaf}/bench"),
                                      payload=json.dumps(doc).encode(), timeout=30):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes()), None
            return None, reply.err.payload.to_bytes().decode(errors="replace")
        return None, "no answer"

    def until(self, pred, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.lock:
                if pred():
                    return True
            time.sleep(0.005)
        return False

    def request(self, name: str, priority: str, k: int) -> dict:
        lib = LIBRARY.tasks[k % len(LIBRARY.tasks)]
        return {"request_id": f"{name}-{time.monotonic_ns()}", "name": name,
                "strategies": [list(map(float, lib.requirements[0]))],
                "location": {"lat": 33.7 + 0.001 * (k % 50), "lon": -84.39},
                "priority": priority}

    def leading(self) -> bool:
        for r in self.session.get(self.keys.coordinator("status"), timeout=10):
            return r.ok is not None and json.loads(r.ok.payload.to_bytes())["role"] == "leader"
        return False

    def ready(self) -> bool:
        """The coordinator has planned for every robot."""
        for r in self.session.get(self.keys.coordinator("status"), timeout=10):
            if r.ok is not None:
                st = json.loads(r.ok.payload.to_bytes())
                return st.get("role") == "leader" and st.get("plans_made", 0) > 0 and \
                    len(st.get("agents", [])) >= self.n
        return False

    def close(self) -> None:
        self.coordinator.terminate()
        try:
            self.coordinator.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.coordinator.kill()
        for s in self.subs:
            s.undeclare()
        self.session.close()
        self.crowd.close()
        self.router.close()


def measure(n: int, queued: int, rounds: int, priority: str, queued_priority: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        b = Bench(n, Path(tmp))
        try:
            listening(b.endpoint)
            end = time.monotonic() + 120
            while not b.leading():
                if time.monotonic() > end:
                    raise SystemExit("the coordinator never took the lead")
                time.sleep(0.2)
            b.join()
            while not b.ready():
                if time.monotonic() > end:
                    raise SystemExit(f"{n} robots: the coordinator never planned for them")
                time.sleep(0.2)
            for k in range(queued):  # the queue, at the service's rate (10 a second)
                while True:
                    _, err = b.query("tasks/submit", b.request(f"queued-{k}", queued_priority, k))
                    if err is None:
                        break
                    if not err.startswith("busy"):
                        raise SystemExit(f"queued task {k} refused: {err}")
                    time.sleep(0.1)
            rows = []
            for r in range(rounds):
                name = f"measured-{r}"
                doc = b.request(name, priority, r)
                t0 = time.monotonic()
                task, err = b.query("tasks/submit", doc)
                answered = time.monotonic() - t0
                if err is not None:
                    raise SystemExit(f"round {r}: refused: {err}")
                ok = b.until(lambda name=name: name in b.active and name in b.assigned, 60)
                with b.lock:
                    active = b.active.get(name, float("nan")) - t0
                    assigned = b.assigned.get(name, float("nan")) - t0
                rows.append({"answer_s": answered, "active_s": active,
                             "assignment_s": assigned, "reached": ok})
                b.query("tasks/cancel", {"name": name})
                b.until(lambda name=name: name in b.cancelled, 30)
                time.sleep(0.5)  # let the plan without it go out before the next round
            return {"robots": n, "queued": queued, "priority": priority,
                    "queued_priority": queued_priority, "rounds": rows}
        finally:
            b.close()


def summary(res: dict) -> dict:
    out = {"robots": res["robots"], "queued": res["queued"], "priority": res["priority"],
           "reached": sum(r["reached"] for r in res["rounds"]), "rounds": len(res["rounds"])}
    for what in ("answer_s", "active_s", "assignment_s"):
        xs = sorted(r[what] for r in res["rounds"] if r["reached"])
        out[what] = {"median": statistics.median(xs) if xs else None,
                     "p90": xs[min(len(xs) - 1, int(0.9 * len(xs)))] if xs else None}
    return out


def markdown(rows: list[dict]) -> str:
    def ms(x) -> str:
        return f"{1000 * x:.0f}" if x is not None else "-"

    lines = ["**Task service latency**", "",
             "| robots | tasks queued | priority | rounds reached | answer, median / p90 (ms) "
             "| active, median / p90 (ms) | first assignment, median / p90 (ms) |",
             "|---|---|---|---|---|---|---|"]
    for s in rows:
        lines.append(f"| {s['robots']:,} | {s['queued']} | {s['priority']} | "
                     f"{s['reached']} of {s['rounds']} | "
                     + " | ".join(f"{ms(s[w]['median'])} / {ms(s[w]['p90'])}"
                                  for w in ("answer_s", "active_s", "assignment_s")) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[13, 1000])
    ap.add_argument("--queued", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--priority", default="high", help="the measured tasks' (default high)")
    ap.add_argument("--queued-priority", default="low", help="the queued tasks' (default low)")
    ap.add_argument("--json", metavar="OUT.json")
    ap.add_argument("--markdown", metavar="OUT.md")
    args = ap.parse_args(argv)
    rows = []
    for n in args.sizes:
        res = measure(n, args.queued, args.rounds, args.priority, args.queued_priority)
        rows.append(summary(res))
        print(json.dumps(rows[-1]), flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps({"rows": rows}, indent=1))
    table = markdown(rows)
    print(table)
    if args.markdown:
        from doc_tables import run_header

        argv = argv if argv is not None else sys.argv[1:]
        Path(args.markdown).write_text(run_header("tasks.py", argv) + table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
