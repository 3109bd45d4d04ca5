"""Foxglove live and the map in the logs: a real router and coordinator, simulated robots (one
process each), the Foxglove server, and a WebSocket client speaking Foxglove's protocol; the
recorder on the same bus."""

from __future__ import annotations

import json
import socket
from dataclasses import replace

import jsonschema
import msgpack
import pytest
import zenoh
from coalition_agent import client_config
from coalition_agent.keys import Keys, message_type
from mcap.reader import make_reader
from support.fleet import ARRIVAL_QUIET_S, FLEET, LIBRARY, SITED_TASKS, free_port, subscribed, wait
from support.foxglove_ws import SUBPROTOCOLS, FoxgloveClient

from coalition_fleet import location_fix
from coalition_fleet.allocation.documents import validate
from coalition_fleet.cli import main
from coalition_fleet.console.foxglove_bridge import FoxgloveBridge
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.logs import reading as logs
from coalition_fleet.logs.recorder import Recorder
from coalition_fleet.logs.replay import Replayer
from coalition_fleet.protocol import MESSAGES
from coalition_fleet.simulation.fleet import SimulatedFleet

pytestmark = pytest.mark.xdist_group("foxglove")  # one live fleet for the module
FEW = replace(FLEET, species=tuple(replace(sp, count=1) for sp in FLEET.species))  # 1 each
ROBOTS = [aid for aid, _ in FEW.agents()]
SITES = {location_fix.site_topic("robotarium", t.name): t for t in SITED_TASKS}
ROBOT_TOPICS = {location_fix.robot_topic("robotarium", aid): aid for aid in ROBOTS}
# what a client that connects after the first plan must get: repeated (advertisements, poses),
# from liveliness history (presence), or asked of the coordinator (plan, task set)
BUS_TYPES = ("advertisement/1", "pose/1", "plan/1", "task_set/1", "presence/1")


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """Coordinator (its router embedded), the recorder, robots; the Foxglove server only
    after the first plan, so that the task set reaches it from the coordinator's `tasks`
    queryable, not from the (earlier) put."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path_factory.mktemp("foxglove") / "log.mcap"
    with Coordinator("robotarium", SITED_TASKS, LIBRARY, router_config([ep]), debounce_s=0.02,
                     settle_quiet_s=ARRIVAL_QUIET_S) as c:
        session = zenoh.open(client_config([ep]))
        rec = Recorder(session, "robotarium", out).start()
        try:
            assert subscribed(session, "coalition/robotarium/tasks")  # the recorder hears it
            with SimulatedFleet(FEW, connect=[ep]) as fleet:
                assert wait(lambda: sum((c.plan.message or {}).get("team", {}).values())
                            == len(ROBOTS), 60), "the robots did not all join"
                with FoxgloveBridge("robotarium", [ep], port=free_port()) as bridge:
                    yield c, fleet, bridge, rec, ep
        finally:
            rec.close()
            session.close()


def test_a_foxglove_client_sees_the_bus_and_the_fleet_on_the_map(live):
    _, _, bridge, _, ep = live
    with FoxgloveClient(bridge.url) as fox:
        assert fox.protocol in SUBPROTOCOLS
        assert fox.server_info["op"] == "serverInfo" and "robotarium" in fox.server_info["name"]

        def missing() -> set[str]:
            kinds = {m.channel["metadata"].get("message_type") for m in fox.messages()}
            return (set(SITES) | set(ROBOT_TOPICS) | set(BUS_TYPES)) - fox.topics() - kinds
        assert wait(lambda: not missing(), 90), (missing(), bridge.rejections.recent)
        assert bridge.rejections.total == 0, bridge.rejections.recent
        assert fox.errors == []
        for m in fox.messages():  # each against the schema its channel was advertised with
            ch = m.channel
            assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
            jsonschema.Draft202012Validator(json.loads(ch["schema"])).validate(m.data)
            tag = ch["metadata"]["message_type"]
            if tag == location_fix.SCHEMA_NAME:
                assert ch["schemaName"] == "foxglove.LocationFix"
                assert message_type(ch["metadata"]["source"]) in ("pose/1", "task_set/1")
            else:  # a bus message: on its key, under the logs' schema name
                assert ch["schemaName"] == MESSAGES[tag] and message_type(ch["topic"]) == tag
                assert m.data.get("schema", tag) == tag
        for topic, task in SITES.items():  # where TASKS.toml puts them
            fix = fox.messages(topic)[-1].data
            assert (fix["frame_id"], fix["latitude"], fix["longitude"], fix["altitude"]) == \
                (task.name, task.location["lat"], task.location["lon"], task.location["alt"])
        for topic, aid in ROBOT_TOPICS.items():
            fixes = fox.messages(topic)
            assert {f.data["frame_id"] for f in fixes} == {aid}
            assert {f.channel["metadata"]["source"] for f in fixes} == \
                {Keys("robotarium").agent(aid, "pose")}

        # bad input is counted and never served: garbage, then another robot's name on this
        # key, then a good message, in this order on one session
        key = Keys("robotarium").agent("intruder", "ack")
        good = {"schema": "ack/1", "plan": 1, "agent": "intruder", "task": None,
                "state": "released"}
        with zenoh.open(client_config([ep])) as s:
            s.put(key, b"\xc1 not msgpack")
            s.put(key, msgpack.packb({**good, "agent": ROBOTS[0]}))
            s.put(key, msgpack.packb(good))
            assert wait(lambda: fox.messages(key), 30)
        assert [m.data for m in fox.messages(key)] == [good]
        assert bridge.rejections.total == 2, bridge.rejections.recent


def test_a_recorded_log_draws_the_same_map(live, tmp_path):
    c, _, _, rec, _ = live
    fixes = location_fix.SCHEMA_NAME
    assert wait(lambda: rec.recorded.get(fixes, 0) >= len(SITES) + len(ROBOTS) and
                all(rec.last(Keys("robotarium").agent(a, "pose")) for a in ROBOTS), 60)
    rec.close()
    path = rec.files[-1]
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        located = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()
                   if ch.metadata.get("message_type") == fixes}
        assert set(SITES) | set(ROBOT_TOPICS) <= set(located)
        assert {s.name for s in located.values()} == {"foxglove.LocationFix"}
        for schema, _, message in reader.iter_messages():  # by the log's schemas alone
            jsonschema.Draft202012Validator(json.loads(schema.data)).validate(
                json.loads(message.data))
    for topic, task in SITES.items():
        last = [m.data for m in logs.read(path) if m.topic == topic][-1]
        assert (last["latitude"], last["longitude"]) == (task.location["lat"],
                                                         task.location["lon"])
    # the readers take the new channels in their stride
    info = logs.info(path)
    assert info.complete and info.types[fixes] == rec.recorded[fixes]
    assert info.types["pose/1"] > 0 and info.types["task_set/1"] > 0
    assert logs.recover(path, tmp_path / "fixed.mcap").messages == info.messages
    assert logs.info(tmp_path / "fixed.mcap").types[fixes] == info.types[fixes]
    alone = zenoh.Config.from_json5('{mode: "peer", scouting: {multicast: {enabled: false}, '
                                    'gossip: {enabled: false}}, listen: {endpoints: []}}')
    with zenoh.open(alone) as nowhere:  # replays to no one: the live fleet is left alone
        r = Replayer(nowhere)
        assert r.play(path, speed=0) == sum(info.types[t] for t in (
            "presence/1", "advertisement/1", "ack/1", "task_status/1", "demonstration/1"))
        r.close()
        with pytest.raises(ValueError, match="LocationFix"):
            r.play(path, speed=0, types=(fixes,))


def test_location_fixes_from_a_pose_and_a_task_set():
    pose = {"schema": "pose/1", "agent": "ground-1", "lat": 33.7756, "lon": -84.3963,
            "alt": 2.5, "heading_deg": 90.0}
    one = location_fix.from_pose("robotarium", "ground-1", pose, 1_700_000_000_123_456_789,
                                 Keys("robotarium").agent("ground-1", "pose"))
    assert one.topic == "/fleet/robotarium/robot/ground-1/location"
    assert one.message["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789}
    assert (one.message["latitude"], one.message["altitude"]) == (33.7756, 2.5)
    validate(one.message, location_fix.KIND)
    task = {"name": "a/b c", "state": "active", "location": {"lat": 1.0, "lon": 2.0}}
    site = location_fix.site("robotarium", task, 0, "coalition/robotarium/tasks")
    assert site.topic == "/fleet/robotarium/task/a%2Fb%20c/location"
    assert site.message["altitude"] == 0.0 and site.message["frame_id"] == "a/b c"
    validate(site.message, location_fix.KIND)
    assert location_fix.site("robotarium", {"name": "t", "state": "active", "location": {}},
                             0, "k") is None
    for where in ({"lat": 91.0, "lon": 0.0}, {"lat": 0.0, "lon": float("nan")}, {"lat": 1.0}):
        with pytest.raises(ValueError):
            location_fix.site("robotarium", {"name": "t", "state": "active",
                                             "location": where}, 0, "k")


def test_the_command_reports_a_taken_port_a_bad_fleet_and_no_router_in_one_line(capsys):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        assert main(["foxglove", "--fleet", "robotarium", "--port", str(port),
                     "--connect", "tcp/127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"127.0.0.1:{port}" in err and "Traceback" not in err
    assert main(["foxglove", "--fleet", "no/such fleet"]) == 2
    assert "fleet name" in capsys.readouterr().err
    assert main(["foxglove", "--fleet", "robotarium", "--port", "0",
                 "--connect", "tcp/127.0.0.1:1"]) == 2  # no router there
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot reach the fleet's router" in err and ".rs" not in err
