"""The Robotarium team and mission the fleet tests run, and how they wait for it.

Tests wait for readiness (a predicate over what the bus has delivered), never for a fixed
time; the timeout is only how long to keep looking on a loaded machine.
"""

from __future__ import annotations

import itertools
import os
import random
import socket
import time
from pathlib import Path

from coalition_agent import FleetAgent

from coalition_fleet.allocation.documents import load_json, parse_problem
from coalition_fleet.fleets import TaskSpec, read_fleet, read_tasks

ROOT = Path(__file__).resolve().parents[2]
TEAM, LIBRARY, _, _ = parse_problem(load_json(ROOT / "examples" / "robotarium.json"))
TASKS = [TaskSpec(t) for t in LIBRARY.task_names]  # no locations
SITED_TASKS = list(read_tasks(ROOT / "agents" / "fleets" / "robotarium-tasks.toml"))
FLEET = read_fleet(ROOT / "agents" / "fleets" / "robotarium.toml")
# A coordinator's first plan waits for the team to stop arriving (1 s quiet by default, for
# robots reconnecting one by one to a restarted router).  Tests start their in-process agents
# at once, so they wait less; the tests of the settle rule itself keep the default.
ARRIVAL_QUIET_S = 0.2


PORTS_PER_WORKER = 4000  # below Linux's ephemeral range (32768-60999), which the kernel
PORT_BASE = 16000  # hands out for bind(0) and outgoing connections, so never to others here
_ports = itertools.count(random.Random().randrange(PORTS_PER_WORKER))


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing holds now, and that no other test process of
    this run will pick: each pytest-xdist worker (`PYTEST_XDIST_WORKER`, gw0, gw1, ...)
    takes its ports from its own range, in turn.  bind(0) gave two workers the same port."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    n = int(worker[2:]) if worker[2:].isdigit() else 0
    base = PORT_BASE + (n % 4) * PORTS_PER_WORKER
    for _ in range(PORTS_PER_WORKER):
        port = base + next(_ports) % PORTS_PER_WORKER
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:  # held, or lingering from an earlier test
                continue
            return port
    raise RuntimeError(f"no free port in {base}-{base + PORTS_PER_WORKER - 1}")


def wait(pred, timeout: float = 15.0, step: float = 0.01) -> bool:
    """Whether `pred()` became true within `timeout` seconds (checked every `step`)."""
    deadline = time.monotonic() + timeout
    while True:
        if pred():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(step)


def start_agents(port: int, fleet: str = "robotarium", spec=FLEET) -> list[FleetAgent]:
    return [FleetAgent(fleet, aid, sp.name, sp.traits, connect=[f"tcp/127.0.0.1:{port}"],
                       advertise_every_s=0).start() for aid, sp in spec.agents()]


def settled(c, agents) -> bool:
    """Every agent holds exactly what the coordinator's last, final plan says (nothing for
    idle ones)."""
    plan = c.plan
    if plan.message is None or plan.message.get("status") == "empty" or \
            plan.message.get("improving"):
        return False
    if sum(plan.message.get("team", {}).values()) != len(agents):
        return False
    return all((a.assignment or {}).get("task") == plan.assignments.get(a.id) for a in agents)


def explained(c) -> bool:
    """The coordinator's current plan has its explanation (it follows the plan)."""
    msg = c.plan.message or {}
    return (msg.get("explanation") or {}).get("summary") not in (None, "explanation follows")


def subscribed(session, key: str, timeout: float = 15.0) -> bool:
    """Whether a subscriber matching `key` is visible to `session` (Zenoh's matching status):
    the readiness signal that what is put on `key` from now on reaches it."""
    publisher = session.declare_publisher(key)
    try:
        return wait(lambda: publisher.matching_status.matching, timeout)
    finally:
        publisher.undeclare()


def listening(endpoint: str, timeout: float = 30.0) -> bool:
    """Whether something accepts TCP connections at `endpoint` ("tcp/host:port"): the
    readiness signal of a router started in another process."""
    import socket

    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)

    def accepts() -> bool:
        try:
            socket.create_connection((host, int(port)), timeout=1).close()
            return True
        except OSError:
            return False
    return wait(accepts, timeout, step=0.05)


def interrupt(proc, timeout: float = 60.0) -> None:
    """Stop a command as a user would (Ctrl-C), so that it stops what it started (a demo's
    robots: SIGKILL left them running, orphaned); killed if it has not ended in `timeout`."""
    import signal
    import subprocess

    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
