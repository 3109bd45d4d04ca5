"""Where robots are: poses on the bus (pose/1), simulated robots that drive and fly to their
task's site, the autopilot's GLOBAL_POSITION_INT read by the coordinator's bridge, and task
progress once a coalition is on site.  Real router, real robot processes, real MAVLink."""

from __future__ import annotations

import math
import threading
import time

import msgpack
import pytest
import zenoh
from coalition_agent import POSE_PERIOD_S, FleetAgent, client_config
from coalition_agent.keys import Keys
from support.fleet import ARRIVAL_QUIET_S, free_port, subscribed, wait

from coalition_fleet.allocation.documents import validate
from coalition_fleet.allocation.model import StrategyLibrary, TaskStrategies
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.fleets import FleetSpec, SpeciesSpec, TaskSpec
from coalition_fleet.simulation.fleet import SimulatedFleet
from coalition_fleet.simulation.motion import offset_m

DEPOT = {"lat": 33.7760, "lon": -84.3970}
SITES = {"survey": {"lat": 33.7763, "lon": -84.3966, "alt": 12.0},  # ~48 m from the depot
         "haul": {"lat": 33.7757, "lon": -84.3974, "alt": 5.0}}
TRAITS = ("payload", "aerial")
# survey needs one flyer; haul needs two ground robots' payload
LIBRARY = StrategyLibrary(TRAITS, (TaskStrategies("survey", ((0.0, 1.0),)),
                                   TaskStrategies("haul", ((20.0, 0.0),))))
SPEC = FleetSpec("telemetry", (
    SpeciesSpec("rover", 2, {"payload": 10.0, "aerial": 0.0}, speed_m_s=20.0),
    SpeciesSpec("drone", 1, {"payload": 0.0, "aerial": 1.0}, mavlink=True, speed_m_s=20.0)),
    depot=DEPOT)


def distance_m(pose: dict, site: dict) -> float:
    return math.hypot(*offset_m((pose["lat"], pose["lon"]), (site["lat"], site["lon"])))


class Poses:
    """A raw subscriber to every robot's pose: the newest per robot, each checked against
    schemas/pose.schema.json."""

    def __init__(self, session: zenoh.Session, fleet: str) -> None:
        self.last: dict[str, dict] = {}
        self.count: dict[str, int] = {}
        self.bad: list[str] = []
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(Keys(fleet).agents("pose"), self._on)

    def _on(self, sample) -> None:
        msg = msgpack.unpackb(sample.payload.to_bytes())
        try:
            validate(msg, "pose")
        except ValueError as exc:
            self.bad.append(str(exc))
        with self.lock:
            self.last[str(sample.key_expr).split("/")[4]] = msg
            self.count[msg["agent"]] = self.count.get(msg["agent"], 0) + 1


@pytest.mark.slow
def test_robots_go_to_their_sites_and_report_progress_on_site():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    tasks = [TaskSpec(n, loc) for n, loc in SITES.items()]
    with Coordinator("telemetry", tasks, LIBRARY, router_config([ep]), debounce_s=0.02,
                     settle_quiet_s=ARRIVAL_QUIET_S) as c:
        watch = zenoh.open(client_config([ep]))
        try:
            poses = Poses(watch, "telemetry")
            assert subscribed(watch, Keys("telemetry").agent("x", "pose"))
            with SimulatedFleet(SPEC, [ep]) as sim:
                sim_ids = sorted(sim.procs)
                # at the depot first
                assert wait(lambda: set(poses.last) == set(sim_ids), 30), poses.last
                for aid in sim_ids:
                    assert distance_m(poses.last[aid], DEPOT) < 50
                assert wait(lambda: c.plan.message and not c.plan.message.get("improving")
                            and len(c.plan.assignments) == 3, 30), c.plan.message
                # each robot reaches its task's site, and says so in its pose
                for aid, task in c.plan.assignments.items():
                    assert wait(lambda aid=aid, task=task:
                                distance_m(poses.last[aid], SITES[task]) < 1.0, 60), \
                        (aid, poses.last[aid])
                drone = "drone-1"
                assert poses.last[drone]["alt"] == pytest.approx(SITES["survey"]["alt"],
                                                                 abs=0.01)
                # the coordinator's bridge read the autopilot's GLOBAL_POSITION_INT
                assert wait(lambda: (c.status()["vehicles"][drone].get("position") or {})
                            and distance_m(c.status()["vehicles"][drone]["position"],
                                           SITES["survey"]) < 1.0, 30)
                validate(c.status(), "status")
                # progress once the coalition is on site, growing
                assert wait(lambda: set(c.status()["progress"]) == {"survey", "haul"}, 30), \
                    c.status()["progress"]
                first = c.status()["progress"]["haul"]
                assert wait(lambda: c.status()["progress"]["haul"] > first, 30)
                assert poses.bad == []
        finally:
            watch.close()


def test_report_pose_sends_at_most_twice_a_second_and_the_latest_wins():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with Coordinator("poses", [TaskSpec("t")],
                     StrategyLibrary(("a",), (TaskStrategies("t", ((1.0,),)),)),
                     router_config([ep]), settle_quiet_s=ARRIVAL_QUIET_S):
        watch = zenoh.open(client_config([ep]))
        try:
            poses = Poses(watch, "poses")
            assert subscribed(watch, Keys("poses").agent("x", "pose"))
            with FleetAgent("poses", "r1", "rover", {"a": 1.0}, connect=[ep],
                            advertise_every_s=0) as robot:
                t0 = time.monotonic()
                for i in range(300):  # a 1 kHz localisation loop, for 0.3 s or more
                    robot.report_pose(10.0 + i * 1e-6, 20.0, 1.0, heading_deg=359.9,
                                      speed_m_s=1.5)
                    time.sleep(0.001)
                last_lat = 10.0 + 299 * 1e-6
                assert wait(lambda: poses.last.get("r1", {}).get("lat") == last_lat, 10)
                elapsed = time.monotonic() - t0
                assert poses.count["r1"] <= elapsed / POSE_PERIOD_S + 2, \
                    (poses.count, elapsed)
                assert poses.last["r1"] == {"schema": "pose/1", "agent": "r1", "lat": last_lat,
                                            "lon": 20.0, "alt": 1.0, "heading_deg": 359.9,
                                            "speed_m_s": 1.5}
                for bad in ({"lat": 91.0, "lon": 0.0}, {"lat": 0.0, "lon": float("nan")},
                            {"lat": 0.0, "lon": 0.0, "speed_m_s": -1.0}):
                    with pytest.raises(ValueError, match="must be a number in"):
                        robot.report_pose(**bad)
                assert poses.bad == []
        finally:
            watch.close()


def test_a_pose_on_another_robots_key_is_refused_by_the_recorder_rules():
    """Identity comes from the key: a pose naming another agent is rejected."""
    from coalition_fleet.protocol import Keys, check_subject

    keys = Keys("f")
    msg = {"schema": "pose/1", "agent": "b", "lat": 0.0, "lon": 0.0, "alt": 0.0}
    with pytest.raises(ValueError, match="not its key's agent"):
        check_subject(keys, keys.agent("a", "pose"), "pose/1", msg)
    check_subject(keys, keys.agent("b", "pose"), "pose/1", msg)
