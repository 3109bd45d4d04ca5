"""A simulated robot: one process, one real Zenoh participant.

    python -m coalition_agent.sim --fleet F --id ID --species S --traits '{"payload": 10}' \
        [--connect tcp/127.0.0.1:7447]

It advertises itself, acknowledges every assignment, reports "underway" when given a task,
and leaves cleanly on SIGTERM or SIGINT (SIGKILL leaves the way a crashed robot does).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from . import FleetAgent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fleet", required=True)
    p.add_argument("--id", required=True)
    p.add_argument("--species", required=True)
    p.add_argument("--traits", required=True, help="JSON object of trait name → value")
    p.add_argument("--connect", action="append", default=None)
    p.add_argument("--mavlink", default=None, help="JSON object: system, component, endpoint")
    a = p.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    robot: FleetAgent | None = None

    def on_assignment(msg: dict) -> None:
        if msg.get("task") is not None and robot is not None:
            robot.report("underway")

    robot = FleetAgent(a.fleet, a.id, a.species, json.loads(a.traits),
                       connect=a.connect or ["tcp/127.0.0.1:7447"],
                       mavlink=json.loads(a.mavlink) if a.mavlink else None,
                       on_assignment=on_assignment)
    try:
        robot.start()
    except Exception as exc:
        print(f"{a.id}: cannot join the fleet: {exc}", file=sys.stderr)
        return 2
    print(f"{a.id} up", flush=True)
    stop.wait()
    robot.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
