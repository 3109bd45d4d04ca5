"""A simulated robot: one process, one real Zenoh participant.

    python -m coalition_fleet.simulation.robot --fleet F --id ID --species S \
        --traits '{"payload": 10}' [--connect tcp/127.0.0.1:7447]

It advertises itself, acknowledges every assignment, reports "underway" when given a task,
and leaves cleanly on SIGTERM or SIGINT (SIGKILL leaves the way a crashed robot does).

With `--vehicle SYSTEM` it is an aerial unit: it also runs a simulated autopilot speaking
MAVLink 2 on a free UDP port (coalition_fleet.simulation.vehicle) and advertises that vehicle,
so the coordinator sends it missions.  `--vehicle-drop P` loses packets, `--vehicle-refuse` refuses
missions; SIGUSR1 silences the vehicle (no heartbeats, no answers), SIGUSR2 brings it back.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from coalition_agent import FleetAgent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fleet", required=True)
    p.add_argument("--id", required=True)
    p.add_argument("--species", required=True)
    p.add_argument("--traits", required=True, help="JSON object of trait name → value")
    p.add_argument("--connect", action="append", default=None)
    p.add_argument("--mavlink", default=None, help="JSON object: system, component, endpoint")
    p.add_argument("--vehicle", type=int, default=None, metavar="SYSTEM",
                   help="simulate a MAVLink vehicle with this system id (1-254)")
    p.add_argument("--vehicle-drop", type=float, default=0.0)
    p.add_argument("--vehicle-refuse", action="store_true")
    a = p.parse_args(argv)
    mavlink = json.loads(a.mavlink) if a.mavlink else None
    vehicle = None
    if a.vehicle is not None:
        from coalition_fleet.simulation.vehicle import (
            SimulatedVehicle,  # the simulator, not the SDK
        )

        vehicle = SimulatedVehicle(0, a.vehicle, 1, drop=a.vehicle_drop,
                                   refuse=a.vehicle_refuse, seed=a.vehicle).start()
        mavlink = {"system": a.vehicle, "component": 1, "endpoint": vehicle.endpoint}

        def silence(on: bool) -> None:
            vehicle.silent = on

        signal.signal(signal.SIGUSR1, lambda *_: silence(True))
        signal.signal(signal.SIGUSR2, lambda *_: silence(False))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    robot: FleetAgent | None = None

    def on_assignment(msg: dict) -> None:
        if msg.get("task") is not None and robot is not None:
            robot.report("underway")

    robot = FleetAgent(a.fleet, a.id, a.species, json.loads(a.traits),
                       connect=a.connect or ["tcp/127.0.0.1:7447"],
                       mavlink=mavlink,
                       on_assignment=on_assignment)
    try:
        robot.start()
    except Exception as exc:
        print(f"{a.id}: cannot join the fleet: {exc}", file=sys.stderr)
        return 2
    print(f"{a.id} up", flush=True)
    stop.wait()
    robot.close()
    if vehicle is not None:
        vehicle.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
