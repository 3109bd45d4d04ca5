"""Simulated fleets: every agent a separate process
(`python -m coalition_fleet.simulation.robot`), so each is a real Zenoh participant that can be
killed like a crashed robot."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from coalition_fleet.fleets import FleetSpec, SpeciesSpec
from coalition_fleet.mavlink.mission import check_endpoint
from coalition_fleet.simulation.motion import shifted

SPACING_M = 4.0  # robots wait at the depot in rows of ROW, this far apart
ROW = 8


def depot_slot(depot: dict[str, float], n: int) -> tuple[float, float]:
    """The n-th parking place at the depot (lat, lon): rows of ROW robots, SPACING_M apart."""
    return shifted((depot["lat"], depot["lon"]), (n % ROW) * SPACING_M,
                   -(n // ROW) * SPACING_M)


@dataclass
class SimulatedFleet:
    """Start, kill and add agent processes of one fleet."""

    spec: FleetSpec
    connect: Sequence[str] = ("tcp/127.0.0.1:7447",)
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    species: dict[str, SpeciesSpec] = field(default_factory=dict)
    systems: dict[str, int] = field(default_factory=dict)  # aerial agent → MAVLink system id
    wrap: Sequence[str] = ()  # a command prefix, e.g. ("ip", "netns", "exec", "robots")
    logs: Path | None = None  # each robot's stderr goes to <logs>/<id>.log (default: a temp dir)
    zenoh_config: str | None = None  # a zenoh configuration file for every robot, not `connect`
    _next: dict[str, int] = field(default_factory=dict)
    _slots: dict[str, int] = field(default_factory=dict)  # agent → its place at the depot

    def log_of(self, agent_id: str) -> str:
        """What the robot wrote on stderr (a file, so a chatty robot never blocks on a pipe)."""
        path = self._log_path(agent_id)
        return path.read_text(errors="replace") if path.exists() else ""

    def _log_path(self, agent_id: str) -> Path:
        if self.logs is None:
            self.logs = Path(tempfile.mkdtemp(prefix="coalition-fleet-robots-"))
        return Path(self.logs) / f"{agent_id}.log"

    def start(self) -> SimulatedFleet:
        for sp in self.spec.species:  # every endpoint checked before any robot starts
            for i, pilot in enumerate(sp.autopilots):
                try:
                    check_endpoint(pilot.endpoint)
                except ValueError as exc:
                    raise ValueError(f"species {sp.name!r}, autopilots[{i}]: {exc}") from None
        for aid, sp in self.spec.agents():
            self.spawn(aid, sp)
        return self

    def spawn(self, agent_id: str, sp: SpeciesSpec, *vehicle_options: str) -> subprocess.Popen:
        """Start one agent; aerial species (`mavlink = true`) run a simulated MAVLink vehicle
        too, with the next free system id (`vehicle_options`: e.g. "--vehicle-refuse"); a
        species with `autopilots` advertises robot n's, the n-th (a real autopilot)."""
        cmd = [*self.wrap, sys.executable, "-m", "coalition_fleet.simulation.robot",
               "--fleet", self.spec.fleet, "--id", agent_id, "--species", sp.name,
               "--traits", json.dumps(sp.traits)]
        if self.zenoh_config:
            cmd += ["--zenoh-config", self.zenoh_config]
        else:
            for ep in self.connect:
                cmd += ["--connect", ep]
        n = int(agent_id.rsplit("-", 1)[-1]) if agent_id.rsplit("-", 1)[-1].isdigit() else 0
        if self.spec.depot is not None:  # it starts at the depot, and drives or flies
            slot = self._slots.setdefault(agent_id, len(self._slots))
            cmd += ["--home", "{:.7f},{:.7f}".format(*depot_slot(self.spec.depot, slot))]
        if sp.speed_m_s is not None:
            cmd += ["--speed", repr(sp.speed_m_s)]
        if sp.autopilots:
            if not 0 < n <= len(sp.autopilots):
                raise ValueError(f"{agent_id}: species {sp.name!r} has autopilots for robots "
                                 f"1-{len(sp.autopilots)} only")
            pilot = sp.autopilots[n - 1]
            check_endpoint(pilot.endpoint)  # ValueError (one line) before a process starts
            cmd += ["--mavlink", json.dumps(pilot.advertised())]
        elif sp.mavlink:
            used = set(self.systems.values())
            system = next(i for i in range(1, 255) if i not in used)
            self.systems[agent_id] = system
            cmd += ["--vehicle", str(system), *vehicle_options]
        with open(self._log_path(agent_id), "ab") as err:
            p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        self.procs[agent_id] = p
        self.species[agent_id] = sp
        self._next[sp.name] = max(self._next.get(sp.name, 0), n) + 1
        return p

    def add(self, rng: random.Random) -> str:
        spare = [s for s in self.spec.species if not s.autopilots]  # no spare autopilots
        if not spare:
            raise ValueError("every species has one autopilot per robot: none can be added")
        sp = rng.choice(spare)
        aid = f"{sp.name}-{self._next.get(sp.name, 1)}"
        self.spawn(aid, sp)
        return aid

    def kill(self, agent_id: str, sig: int = signal.SIGKILL) -> None:
        p = self.procs.pop(agent_id)
        self.systems.pop(agent_id, None)
        p.send_signal(sig)
        p.wait(timeout=10)

    def signal(self, agent_id: str, sig: int) -> None:
        """Signal an agent process without stopping it (SIGUSR1/2: silence/revive its
        vehicle)."""
        self.procs[agent_id].send_signal(sig)

    def kill_random(self, rng: random.Random) -> str | None:
        if not self.procs:
            return None
        aid = rng.choice(sorted(self.procs))
        self.kill(aid)
        return aid

    def alive(self) -> list[str]:
        return sorted(a for a, p in self.procs.items() if p.poll() is None)

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 10
        for p in self.procs.values():
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.procs.clear()

    def __enter__(self) -> SimulatedFleet:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
