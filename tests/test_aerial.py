"""Aerial units end to end: a coordinator (real Zenoh router on loopback) whose MAVLink bridge
uploads missions to simulated autopilots over real UDP, and plans around the ones that go
silent or refuse."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh
from coalition_agent import FleetAgent, client_config
from coalition_agent.keys import TUNNEL, Keys
from coalition_agent.tunnel import MavlinkTunnel
from support.fleet import ARRIVAL_QUIET_S, FLEET, LIBRARY, SITED_TASKS, free_port, subscribed, wait

from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.fleets import read_fleet
from coalition_fleet.logs import reading as logs
from coalition_fleet.logs.recorder import Recorder
from coalition_fleet.mavlink.mission import mission_for
from coalition_fleet.simulation.fleet import SimulatedFleet
from coalition_fleet.simulation.vehicle import SimulatedVehicle

TASKS = SITED_TASKS
WHERE = {t.name: t.location for t in TASKS}
LOST_AFTER_S = 2.5  # two missed 1 Hz heartbeats, and half a period of slack


class Air:
    """The Robotarium fleet in one process: 13 agents, the 5 aerial ones with autopilots."""

    def __init__(self, refuse: tuple[str, ...] = (), busy: tuple[str, ...] = (),
                 refusal_retry_s: float = 30.0, record: Path | None = None,
                 tunnel: bool = False) -> None:
        """`tunnel`: every autopilot is system 1 (PX4's default) and each robot carries its
        link over Zenoh (coalition_agent.tunnel), advertising endpoint "zenoh"."""
        self.port = free_port()
        self.c = Coordinator("robotarium", TASKS, LIBRARY,
                             router_config([f"tcp/127.0.0.1:{self.port}"]), debounce_s=0.02,
                             mavlink_lost_after_s=LOST_AFTER_S,
                             refusal_retry_s=refusal_retry_s,
                             settle_quiet_s=ARRIVAL_QUIET_S).start()
        self.vehicles: dict[str, SimulatedVehicle] = {}
        self.agents: dict[str, FleetAgent] = {}
        self.tunnels: list[MavlinkTunnel] = []
        self.events: list[dict] = []
        self.watch = zenoh.open(client_config([f"tcp/127.0.0.1:{self.port}"]))
        self.watch.declare_subscriber(Keys("robotarium").agents("mission"), lambda s:
                                      self.events.append(msgpack.unpackb(s.payload.to_bytes())))
        # a recorder subscribes before any robot exists: started after them, it could miss
        # what a loaded machine's coordinator has already said (CI, 2026-12-22)
        self.recorder: Recorder | None = None
        if record is not None:
            self._recording = zenoh.open(client_config([f"tcp/127.0.0.1:{self.port}"]))
            self.recorder = Recorder(self._recording, "robotarium", record).start()
            # seen from another session: the router has the recorder's subscription
            assert subscribed(self.watch, Keys("robotarium").plan)
        for n, (aid, sp) in enumerate(FLEET.agents()):
            mavlink = None
            if sp.mavlink:
                v = self.vehicles[aid] = SimulatedVehicle(0, 1 if tunnel else 10 + n, 1,
                                                          refuse=aid in refuse,
                                                          busy=3 * (aid in busy),
                                                          item_s=0.1).start()
                mavlink = {"system": v.system, "component": 1,
                           "endpoint": TUNNEL if tunnel else v.endpoint}
            agent = self.agents[aid] = FleetAgent("robotarium", aid, sp.name, sp.traits,
                                                  connect=[f"tcp/127.0.0.1:{self.port}"],
                                                  mavlink=mavlink, advertise_every_s=0).start()
            if tunnel and sp.mavlink:
                self.tunnels.append(MavlinkTunnel.robot(agent.session, agent.keys, aid,
                                                        self.vehicles[aid].endpoint).start())

    def flies_its_task(self, aid: str) -> bool:
        task = self.c.plan.assignments.get(aid)
        return self.vehicles[aid].mission == mission_for(WHERE[task] if task else None)

    def all_fly_their_tasks(self) -> bool:
        return self.c.plan.number > 0 and all(self.flies_its_task(a) for a in self.vehicles)

    def close(self) -> None:
        for t in self.tunnels:
            t.close()
        for a in self.agents.values():
            a.close()
        self.watch.close()
        if self.recorder is not None:
            self.recorder.close()
            self._recording.close()
            self.recorder = None
        self.c.close()
        for v in self.vehicles.values():
            v.close()


@pytest.fixture
def air():
    made: list[Air] = []

    def make(**kw) -> Air:
        made.append(Air(**kw))
        return made[-1]
    yield make
    for a in made:
        a.close()


def test_each_aerial_unit_flies_exactly_the_mission_for_its_task_and_reassignment_replaces_it(
        air):
    a = air()
    assert wait(lambda: len(a.c.plan.assignments) == 12 and a.all_fly_their_tasks(), 10)
    flying = [aid for aid in a.vehicles if a.c.plan.assignments.get(aid)]
    assert len(flying) == 4  # the Robotarium plan sends the four aerial units to search
    status = a.c.status()
    assert {v["link"] for v in status["vehicles"].values()} == {"online"}
    assert all(v.gcs_heartbeats > 0 for v in a.vehicles.values())  # heartbeats both ways
    # the autopilots report their progress on the bus
    assert wait(lambda: {e["agent"] for e in a.events if e["state"] == "reached"
                         and e["seq"] == 2} == set(flying), 10)
    last = {e["agent"]: e for e in a.events if e["state"] in ("accepted", "cleared")}
    assert {x: e["task"] for x, e in last.items()} == \
        {x: a.c.plan.assignments.get(x) for x in a.vehicles}
    # a new task set moves units: each gets its new mission, units left idle are cleared
    before = {aid: list(a.vehicles[aid].mission) for aid in a.vehicles}
    a.c.set_tasks([t for t in TASKS if t.name != "search_urban"])
    assert wait(lambda: "search_urban" not in a.c.plan.assignments.values()
                and a.all_fly_their_tasks(), 10)
    after = {aid: a.vehicles[aid].mission for aid in a.vehicles}
    assert sum(before[x] != after[x] for x in a.vehicles) >= 4
    for aid in a.vehicles:
        if a.c.plan.assignments.get(aid) is None and before[aid]:
            assert a.vehicles[aid].clears >= 1 and after[aid] == []


@pytest.mark.slow
def test_autopilots_reached_only_over_zenoh_fly_their_tasks_and_a_silent_one_is_lost(air):
    """Each robot carries its autopilot's link over the mesh: the coordinator is told no
    UDP address, and every autopilot is system 1, which over one shared endpoint would
    clash.  Each unit flies its task's mission; one gone silent is lost, planned around and
    taken back, as over UDP."""
    a = air(tunnel=True)
    assert wait(a.all_fly_their_tasks, 30)
    status = a.c.status()
    assert {v["link"] for v in status["vehicles"].values()} == {"online"}
    assert {v["system"] for v in status["vehicles"].values()} == {1}
    # the bridge's links are the tunnels' local ends, one per unit
    assert set(status["mavlink_links"]) == {t.endpoint for t in a.c.tunnels.open.values()}
    assert set(a.c.tunnels.open) == set(a.vehicles)
    assert all(t.counts.to_zenoh > 0 and t.counts.from_zenoh > 0 for t in a.tunnels)
    aid = next(x for x in a.vehicles if a.c.plan.assignments.get(x))
    a.vehicles[aid].silent = True
    assert wait(lambda: aid in a.c.status()["vehicle_lost"]
                and aid not in a.c.plan.assignments, 30)
    a.vehicles[aid].silent = False
    assert wait(lambda: aid not in a.c.status()["vehicle_lost"] and a.all_fly_their_tasks()
                and sum(a.c.plan.message["team"].values()) == 13, 30)


@pytest.mark.slow
def test_a_silent_vehicle_is_detected_and_planned_around_then_taken_back(air):
    a = air()
    assert wait(lambda: len(a.c.plan.assignments) == 12 and a.all_fly_their_tasks(), 10)
    aid = next(x for x in a.vehicles if a.c.plan.assignments.get(x))
    task = a.c.plan.assignments[aid]
    a.vehicles[aid].silent = True
    t0 = time.monotonic()
    assert wait(lambda: aid in a.c.status()["vehicle_lost"]
                and aid not in a.c.plan.assignments, 10)
    lost_in = time.monotonic() - t0
    assert LOST_AFTER_S - 1 <= lost_in < LOST_AFTER_S + 2  # the last beat was ≤ 1 s ago
    plan = a.c.plan.message
    assert sum(plan["team"].values()) == 12 and aid in plan["reason"]
    assert task in a.c.plan.assignments.values()  # its task is still covered
    assert [e["agent"] for e in a.events if e["state"] == "lost"] == [aid]  # it alone
    assert a.c.status()["vehicles"][aid]["link"] == "lost"
    a.vehicles[aid].silent = False  # heartbeats resume: the unit is planned with again
    assert wait(lambda: aid not in a.c.status()["vehicle_lost"]
                and sum(a.c.plan.message["team"].values()) == 13 and a.all_fly_their_tasks(),
                10)
    assert any(e["agent"] == aid and e["state"] == "online" for e in a.events)


@pytest.mark.slow
def test_a_refused_mission_is_reported_logged_and_the_unit_re_planned(air, tmp_path):
    refuser = "aerial-2"
    a = air(refuse=(refuser,), record=tmp_path / "log.mcap")
    rec = a.recorder
    try:
        assert wait(lambda: refuser in a.c.status()["mission_refused"], 10)
        assert wait(lambda: sum(a.c.plan.message["team"].values()) == 12
                    and refuser not in a.c.plan.assignments and a.all_fly_their_tasks(), 10)
        status = a.c.status()
        assert status["mission_errors"] >= 1
        assert "MAV_MISSION_DENIED" in status["mission_refused"][refuser]
        assert any(refuser in e["event"] and "refused" in e["event"] for e in status["events"])
        refusal = next(e for e in a.events if e["agent"] == refuser and e["state"] == "refused")
        assert refusal["result"] == "MAV_MISSION_DENIED" and refusal["task"] is not None
        # the unit is planned around, and its task given to others
        assert refusal["task"] in a.c.plan.assignments.values()
        assert sum(a.c.plan.message["team"].values()) == 12
        # the log has the plan made after the refusal, so it has the refusal, sent before it
        number = a.c.plan.number
        assert wait(lambda: (rec.last("coalition/robotarium/plan") or {}).get("plan", 0)
                    >= number)
    finally:
        rec.close()  # the log is complete before it is read (closing again is harmless)
    logged = [m.data for m in logs.read(tmp_path / "log.mcap") if m.message_type == "mission/1"]
    assert any(m["agent"] == refuser and m["state"] == "refused" for m in logged)
    assert any(m["state"] == "accepted" for m in logged)


def test_advertised_vehicles_that_cannot_be_reached_safely_are_rejected(air):
    a = air()
    port = f"tcp/127.0.0.1:{a.port}"
    bad = [FleetAgent("robotarium", "rogue-1", "aerial", FLEET.species[1].traits,
                      connect=[port], advertise_every_s=0,
                      mavlink={"system": 1, "component": 1, "endpoint": "file:/etc/passwd"}),
           FleetAgent("robotarium", "rogue-2", "aerial", FLEET.species[1].traits,
                      connect=[port], advertise_every_s=0,
                      mavlink={"system": 255, "component": 1, "endpoint": "127.0.0.1:9"}),
           FleetAgent("robotarium", "rogue-3", "aerial", FLEET.species[1].traits,
                      connect=[port], advertise_every_s=0,
                      mavlink={"system": a.vehicles["aerial-1"].system, "component": 1,
                               "endpoint": a.vehicles["aerial-1"].endpoint})]
    assert wait(lambda: "aerial-1" in a.c.registry.agents)
    for b in bad:
        b.start()
    try:
        expected = ("is not udpin|udpout|udp|tcp:host:port", "ground station",
                    "already agent 'aerial-1'")  # each rogue's reason (a count of 3 could
        # be one rogue's advertisement twice, as a robot re-advertises)
        assert wait(lambda: all(e in " ".join(a.c.rejections.recent) for e in expected)), \
            a.c.rejections.recent
        assert not {"rogue-1", "rogue-2", "rogue-3"} & set(a.c.registry.agents)
    finally:
        for b in bad:
            b.close()


@pytest.mark.slow
def test_simulated_aerial_agent_processes_speak_mavlink_and_a_silenced_one_is_replanned():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([ep]), debounce_s=0.02,
                     mavlink_lost_after_s=LOST_AFTER_S, settle_quiet_s=ARRIVAL_QUIET_S) as c, \
            SimulatedFleet(FLEET, connect=[ep]) as fleet:
        def missions_accepted() -> bool:  # each holds, acknowledged, its task's mission
            vs = c.status()["vehicles"]
            return len(vs) == 5 and all(
                v["link"] == "online" and v["mission"]["state"] in ("accepted", "cleared")
                and v["holds_task"] == c.plan.assignments.get(aid) for aid, v in vs.items())
        assert wait(lambda: len(c.plan.assignments) == 12 and missions_accepted(), 30)
        assert set(c.tunnels.open) == set(fleet.systems)  # their links come over Zenoh
        aid = next(x for x in fleet.systems if c.plan.assignments.get(x))
        fleet.signal(aid, signal.SIGUSR1)  # the autopilot goes quiet; the agent stays
        assert wait(lambda: aid in c.status()["vehicle_lost"]
                    and aid not in c.plan.assignments and aid in c.alive, 10)
        fleet.signal(aid, signal.SIGUSR2)
        assert wait(lambda: aid not in c.status()["vehicle_lost"] and missions_accepted()
                    and sum(c.plan.message["team"].values()) == 13, 10)


@pytest.mark.slow
def test_a_busy_autopilot_is_asked_again_and_a_refusing_one_retried_only_now_and_then(air):
    t0 = time.monotonic()
    a = air(refuse=("aerial-2",), busy=("aerial-1",), refusal_retry_s=1.5)
    assert wait(lambda: a.c.plan.assignments.get("aerial-1") and a.flies_its_task("aerial-1"),
                15)
    assert a.vehicles["aerial-1"].busy == 0  # answered MAV_MISSION_ERROR three times first
    assert not any(e["agent"] == "aerial-1" and e["state"] in ("refused", "failed")
                   for e in a.events)
    # the refusing unit is tried again every 1.5 s, not in a tight loop
    assert wait(lambda: sum(e["agent"] == "aerial-2" and e["state"] == "refused"
                            for e in a.events) >= 3, 15)
    refusals = sum(e["agent"] == "aerial-2" and e["state"] == "refused" for e in a.events)
    assert refusals <= (time.monotonic() - t0) / 1.5 + 2


def test_a_transfer_abandoned_because_the_coordinator_let_go_is_no_error_of_the_vehicle():
    """A standby that stood down mid-upload published "failed: link closed" and counted it
    as the vehicle's error; on taking over later it left the unit out of its plans for 30 s
    (tests/test_sites.py, the control room cut off after the field's heal).  Letting go of a
    vehicle (detach, standing by, closing) now ends its transfer without an event."""
    from coalition_fleet.mavlink.bridge import MavlinkBridge

    events = []
    bridge = MavlinkBridge(events.append, lost_after_s=LOST_AFTER_S)
    vehicle = SimulatedVehicle(0, 4, 1, busy=10).start()  # answers "busy" for a while
    try:
        bridge.attach("busy-1", 4, 1, vehicle.endpoint)
        assert wait(lambda: bridge.online("busy-1"))
        bridge.assign("busy-1", 1, "search", WHERE["search_urban"])
        assert wait(lambda: vehicle.busy < 10)  # the upload is under way, being retried
        link = bridge.links[vehicle.endpoint]
        bridge.detach("busy-1", clear_first=False)  # as a coordinator standing by does
        link.thread.join(timeout=10)
        assert not link.thread.is_alive()
    finally:
        bridge.close()  # every event emitted is delivered before this returns
        vehicle.close()
    assert [e.kind for e in events] == ["online"], events


@pytest.mark.slow
def test_a_mission_another_ground_station_uploaded_is_replaced_by_the_leaders():
    """After a split heals, the standby may still upload its plan's mission for a moment,
    after the leader's: the leader's bridge believed the vehicle held its own and never sent
    it again, so the unit flew the standby's task (tests/test_sites.py, the field healed).
    A bridge that hears its vehicle ask another ground station for a mission sends its own
    again once that upload is over."""
    from coalition_fleet.mavlink.bridge import MavlinkBridge

    leader, other = [], []
    vehicle = SimulatedVehicle(0, 6, 1, item_s=0.1).start()
    a = MavlinkBridge(leader.append, lost_after_s=LOST_AFTER_S)
    b = MavlinkBridge(other.append, lost_after_s=LOST_AFTER_S)
    try:
        a.attach("aerial-1", 6, 1, vehicle.endpoint)
        a.assign("aerial-1", 1, "search_urban", WHERE["search_urban"])
        assert wait(lambda: vehicle.mission == mission_for(WHERE["search_urban"]), 10)
        b.attach("aerial-1", 6, 1, vehicle.endpoint)  # the standby, before it stands by
        b.assign("aerial-1", 1, "move_debris", WHERE["move_debris"])
        assert wait(lambda: any(e.kind == "accepted" for e in other), 10)
        b.detach("aerial-1", clear_first=False)  # it stands by
        # the leader's second upload (its event comes after the vehicle took the mission)
        assert wait(lambda: [e.task for e in leader if e.kind == "accepted"]
                    == ["search_urban"] * 2, 10), leader
        assert vehicle.mission == mission_for(WHERE["search_urban"])
    finally:
        a.close()
        b.close()
        vehicle.close()


@pytest.mark.slow
def test_links_are_closed_with_their_last_vehicle_and_a_slow_connect_stalls_no_one():
    from coalition_fleet.mavlink.bridge import MavlinkBridge

    events = []
    bridge = MavlinkBridge(events.append, lost_after_s=LOST_AFTER_S)
    healthy = SimulatedVehicle(0, 3, 1).start()
    try:
        bridge.attach("healthy", 3, 1, healthy.endpoint)
        assert wait(lambda: bridge.online("healthy"))
        baseline = threading.active_count()
        for i in range(5):
            v = SimulatedVehicle(0, 20 + i, 1).start()
            bridge.attach(f"v{i}", v.system, 1, v.endpoint)
            assert wait(lambda i=i: bridge.online(f"v{i}"))
            bridge.detach(f"v{i}")  # clears its (empty) mission, then lets go
            assert wait(lambda i=i: not bridge.attached(f"v{i}")
                        and threading.active_count() <= baseline + 1)
            v.close()
        assert wait(lambda: threading.active_count() == baseline) and len(bridge.links) == 1
        # nothing listens there: pymavlink's TCP connect retries for seconds
        bridge.attach("unreachable", 9, 1, "tcp:127.0.0.1:1")  # the link's thread connects
        assert wait(lambda: bridge.online("unreachable") is False, 10)
        assert bridge.online("healthy") is True
        assert not any(e.agent == "healthy" and e.kind == "lost" for e in events)
    finally:
        bridge.close()
        healthy.close()


@pytest.mark.slow
def test_garbage_on_a_link_is_counted_and_the_vehicle_stays_online():
    import socket

    from coalition_fleet.mavlink.bridge import MavlinkBridge

    vehicle = SimulatedVehicle(0, 5, 1).start()
    bridge = MavlinkBridge(lost_after_s=LOST_AFTER_S)
    try:
        bridge.attach("x", 5, 1, vehicle.endpoint)
        assert wait(lambda: bridge.online("x"))
        gcs = bridge.links[vehicle.endpoint].conn.port.getsockname()
        assert gcs[0] == "127.0.0.1"  # bound to loopback: nothing off-host reaches it
        bad = bytes([0xFD, 9, 0, 0, 0, 5, 1, 0, 0, 0]) + bytes(11)  # starts well, bad CRC
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
            for _ in range(20):  # not the vehicle's address: the kernel drops them
                stranger.sendto(bad, gcs)
        for _ in range(20):  # from the vehicle's own socket: parsed, and counted
            vehicle.conn.port.sendto(bad, gcs)
        assert wait(lambda: bridge.link_stats()[vehicle.endpoint]["receive_errors"] >= 20)
        time.sleep(0.5)  # a window for the stranger's frames, had they got through
        assert bridge.link_stats()[vehicle.endpoint]["receive_errors"] == 20
        time.sleep(LOST_AFTER_S + 0.5)
        assert bridge.online("x") is True
    finally:
        bridge.close()
        vehicle.close()


def test_a_fleet_file_points_robots_at_external_autopilots(tmp_path):
    """Issue 16: a FLEET.toml robot could not be pointed at an autopilot it does not
    simulate.  `autopilots` gives each robot of a species its own (endpoint, system,
    component); here two independent autopilots, started apart from the robots, get the
    missions of the tasks their robots are given."""
    air = next(sp for sp in FLEET.species if sp.name == "aerial")
    pilots = [SimulatedVehicle(0, 40 + i, 1, item_s=0.1).start() for i in range(2)]
    rows = ", ".join(f'{{ endpoint = "{v.endpoint}", system = {v.system} }}' for v in pilots)
    traits = ", ".join(f"{k} = {v!r}" for k, v in air.traits.items())
    f = tmp_path / "fleet.toml"
    f.write_text(f'fleet = "robotarium"\n[[species]]\nname = "aerial"\ncount = 2\n'
                 f"traits = {{ {traits} }}\nautopilots = [ {rows} ]\n")
    spec = read_fleet(f)
    assert [p.system for p in spec.species[0].autopilots] == [40, 41]
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    try:
        with Coordinator("robotarium", TASKS, LIBRARY, router_config([ep]), debounce_s=0.02,
                         mavlink_lost_after_s=LOST_AFTER_S,
                         settle_quiet_s=ARRIVAL_QUIET_S) as c, \
                SimulatedFleet(spec, connect=[ep]):
            def flying() -> bool:
                # both vehicles attached first: an unassigned robot's autopilot has no mission
                # either way, so that alone does not say its link is up (under load,
                # aerial-1's was attached after aerial-2 had flown)
                if set(c.status()["vehicles"]) != {"aerial-1", "aerial-2"}:
                    return False
                held = {a: c.plan.assignments.get(a) for a in ("aerial-1", "aerial-2")}
                return c.plan.number > 0 and any(held.values()) and all(
                    v.mission == mission_for(WHERE[held[a]] if held[a] else None)
                    for a, v in zip(("aerial-1", "aerial-2"), pilots))
            assert wait(flying, 30), c.status()["vehicles"]
            vehicles = c.status()["vehicles"]
            assert {a: (v["system"], v["endpoint"]) for a, v in vehicles.items()} == {
                f"aerial-{i + 1}": (p.system, p.endpoint) for i, p in enumerate(pilots)}
    finally:
        for v in pilots:
            v.close()
