"""A simulated robot: one process, one real Zenoh participant.

    python -m coalition_fleet.simulation.robot --fleet F --id ID --species S \
        --traits '{"payload": 10}' [--connect tcp/127.0.0.1:7447]

It advertises itself, acknowledges every assignment, reports "underway" when given a task,
and leaves cleanly on SIGTERM or SIGINT (SIGKILL leaves the way a crashed robot does).

With `--home LAT,LON` it has a position, published as `pose/1` twice a second: a ground robot
drives straight to its task's site (the assignment's `site`) at `--speed` (default 3 m/s), an
aerial one flies its MAVLink mission there (8 m/s) and its pose is its autopilot's.  Once on
site it reports progress (task_status "underway" with `progress`, once a second), growing
to 1 over `--work-s` seconds; it never reports the task completed (an operator says when).

With `--vehicle SYSTEM` it is an aerial unit: it also runs a simulated autopilot speaking
MAVLink 2 on a free UDP port of its loopback (coalition_fleet.simulation.vehicle) and
advertises that vehicle, so the coordinator sends it missions.  The link is carried over
Zenoh (`--vehicle-link zenoh`, the default: coalition_agent.tunnel, advertised as endpoint
"zenoh"), as a robot whose autopilot is reachable only from its own computer does; with
`--vehicle-link udp` it advertises the loopback address itself, for a coordinator on the
same host and network namespace.  `--vehicle-drop P` loses packets, `--vehicle-refuse` refuses
missions; SIGUSR1 silences the vehicle (no heartbeats, no answers), SIGUSR2 brings it back.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

from coalition_agent import Assignment, FleetAgent, client_config
from coalition_agent.keys import TUNNEL
from coalition_agent.tunnel import MavlinkTunnel

from coalition_fleet.simulation.motion import heading_deg, moved

TICK_S = 0.25  # how often the body moves (poses leave at most at 2 Hz, the SDK's limit)
PROGRESS_S = 1.0  # how often progress is reported on site


class Body:
    """The robot's whereabouts and its work on site (module docstring).  `assigned` runs on
    the agent's thread, `step` on the main one."""

    def __init__(self, home: tuple[float, float] | None, speed_m_s: float, work_s: float,
                 vehicle=None) -> None:
        self.at = home
        self.alt = self.heading = 0.0
        self.speed, self.work_s, self.vehicle = speed_m_s, max(work_s, 1e-3), vehicle
        self.lock = threading.Lock()
        self.site: tuple[float, float] | None = None
        self.task: str | None = None
        self.progress: float | None = None  # None: not on site
        self.last = time.monotonic()
        self.reported = 0.0  # when progress was last reported, and what it was
        self.told: float | None = None

    def assigned(self, msg: Assignment) -> None:
        site = msg.site
        with self.lock:
            if msg.task != self.task:
                self.progress = self.told = None  # a new task (or none): work starts afresh
            self.task = msg.task
            self.site = (site["lat"], site["lon"]) if self.task and site else None

    def step(self, robot: FleetAgent) -> None:
        now = time.monotonic()
        dt, self.last = now - self.last, now
        with self.lock:
            moving = False
            if self.vehicle is not None:  # its autopilot flies it: the pose is the autopilot's
                v = self.vehicle
                if v.position is not None:
                    self.at, self.alt, self.heading = v.position, v.alt, v.heading_deg
                there = bool(v.mission) and v.current == len(v.mission) - 1 and v.arrived
                moving = bool(v.mission) and not there
            elif self.site is not None:
                self.heading = heading_deg(self.at, self.site, self.heading)
                self.at, there = moved(self.at, self.site, self.speed * dt)
                moving = not there
            else:
                there = False
            if self.task is not None and self.site is not None and there:
                self.progress = 0.0 if self.progress is None else \
                    min(1.0, self.progress + dt / self.work_s)
            task, progress, told = self.task, self.progress, self.told
        try:
            robot.report_pose(*self.at, self.alt, heading_deg=self.heading,
                              speed_m_s=self.speed if moving else 0.0)
            if task is not None and progress is not None and progress != told and \
                    (told is None or progress == 1.0 or now - self.reported >= PROGRESS_S):
                robot.report("underway", "on site", progress=round(progress, 4))
                self.told, self.reported = progress, now
        except ValueError:  # released meanwhile: no task to report on
            pass


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fleet", required=True)
    p.add_argument("--id", required=True)
    p.add_argument("--species", required=True)
    p.add_argument("--traits", required=True, help="JSON object of trait name → value")
    p.add_argument("--connect", action="append", default=None)
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a zenoh configuration instead of --connect (a namespace, credentials)")
    p.add_argument("--mavlink", default=None, help="JSON object: system, component, endpoint")
    p.add_argument("--vehicle", type=int, default=None, metavar="SYSTEM",
                   help="simulate a MAVLink vehicle with this system id (1-254)")
    p.add_argument("--home", default=None, metavar="LAT,LON", help="where it starts")
    p.add_argument("--speed", type=float, default=None, help="m/s (ground 3, aerial 8)")
    p.add_argument("--work-s", type=float, default=120.0,
                   help="seconds on site to do its share of a task")
    p.add_argument("--vehicle-link", choices=("zenoh", "udp"), default="zenoh",
                   help="how the coordinator reaches the vehicle: over the Zenoh mesh "
                        "(default), or at its loopback UDP address")
    p.add_argument("--vehicle-drop", type=float, default=0.0)
    p.add_argument("--vehicle-refuse", action="store_true")
    a = p.parse_args(argv)
    home = None
    if a.home is not None:
        try:
            lat, lon = (float(v) for v in a.home.split(","))
        except ValueError:
            p.error(f"--home {a.home!r} is not LAT,LON")
        home = (lat, lon)
    mavlink = json.loads(a.mavlink) if a.mavlink else None
    vehicle = None
    if a.vehicle is not None:
        from coalition_fleet.simulation.vehicle import (
            SimulatedVehicle,  # the simulator, not the SDK
        )

        vehicle = SimulatedVehicle(0, a.vehicle, 1, drop=a.vehicle_drop,
                                   refuse=a.vehicle_refuse, seed=a.vehicle, home=home,
                                   speed_m_s=a.speed or 8.0).start()
        mavlink = {"system": a.vehicle, "component": 1,
                   "endpoint": TUNNEL if a.vehicle_link == "zenoh" else vehicle.endpoint}

        def silence(on: bool) -> None:
            vehicle.silent = on

        signal.signal(signal.SIGUSR1, lambda *_: silence(True))
        signal.signal(signal.SIGUSR2, lambda *_: silence(False))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    robot: FleetAgent | None = None
    body = Body(home, a.speed or 3.0, a.work_s, vehicle)

    def on_assignment(msg: Assignment) -> None:
        body.assigned(msg)
        if msg.task is not None and robot is not None:
            robot.report("underway")

    try:
        config = client_config(a.connect or ["tcp/127.0.0.1:7447"], a.zenoh_config)
    except ValueError as exc:
        print(f"{a.id}: {exc}", file=sys.stderr)
        return 2
    robot = FleetAgent(a.fleet, a.id, a.species, json.loads(a.traits), config=config,
                       mavlink=mavlink,
                       on_assignment=on_assignment)
    try:
        robot.start()
    except Exception as exc:
        print(f"{a.id}: cannot join the fleet: {exc}", file=sys.stderr)
        return 2
    tunnel = None
    if vehicle is not None and a.vehicle_link == "zenoh":  # the vehicle's link, over Zenoh
        tunnel = MavlinkTunnel.robot(robot.session, robot.keys, a.id, vehicle.endpoint).start()
    print(f"{a.id} up", flush=True)
    while not stop.wait(TICK_S):
        if home is not None:
            body.step(robot)
    if tunnel is not None:
        tunnel.close()
    robot.close()
    if vehicle is not None:
        vehicle.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
