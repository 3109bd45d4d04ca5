"""The robot SDK is its own distribution: installed alone, it brings Zenoh and msgpack and
nothing of the solver's stack, and a robot built on it joins a real fleet."""

from __future__ import annotations

import json
import logging
import re
import shlex
import subprocess
import sys

import pytest
import zenoh
from coalition_agent import FleetAgent, client_config
from coalition_agent.keys import Keys, message_type, relayout, shard
from support.fleet import (
    ARRIVAL_QUIET_S,
    FLEET,
    LIBRARY,
    ROOT,
    TASKS,
    free_port,
    interrupt,
    subscribed,
    wait,
)
from support.process import Lines

from coalition_fleet.coordinator import Coordinator, router_config

LONE_TRAITS = next(sp for _, sp in FLEET.agents()).traits
HEAVY = ("numpy", "scipy", "sklearn", "proxsuite", "matplotlib", "pymavlink", "mcap", "rich",
         "jsonschema", "coalition_fleet")
ROBOT = """
import json, sys, threading
from coalition_agent import FleetAgent
got = threading.Event()
box = {}
def on_assignment(a):
    box.update(a)
    got.set()
port, species, traits = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
with FleetAgent("robotarium", "sdk-robot-1", species, traits,
                connect=[f"tcp/127.0.0.1:{port}"], on_assignment=on_assignment):
    if not got.wait(120):
        sys.exit("no assignment")
    print(json.dumps(box))
"""


@pytest.mark.slow
def test_the_sdk_installs_alone_and_its_robot_is_assigned(tmp_path):
    venv = tmp_path / "robot"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = str(venv / "bin" / "python")
    subprocess.run([py, "-m", "pip", "install", "-q", str(ROOT / "agents")], check=True,
                   timeout=900)
    found = subprocess.run(
        [py, "-c", "import importlib.util as u, sys; "
                   f"print([m for m in {HEAVY!r} if u.find_spec(m)])"],
        capture_output=True, text=True, check=True, cwd=tmp_path).stdout.strip()
    assert found == "[]", f"installed with the SDK: {found}"
    species = next(sp for _, sp in FLEET.agents())
    port = free_port()
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([f"tcp/127.0.0.1:{port}"]),
                     debounce_s=0.02, settle_quiet_s=ARRIVAL_QUIET_S) as c:
        robot = subprocess.run([py, "-c", ROBOT, str(port), species.name,
                                json.dumps(species.traits)],
                               capture_output=True, text=True, timeout=180, cwd=tmp_path)
        assert robot.returncode == 0, robot.stderr[-2000:]
        assignment = json.loads(robot.stdout)
        assert assignment["agent"] == "sdk-robot-1" and assignment["plan"] >= 1
        # alone, it is the whole team: the coordinator put it on a task's coalition
        assert assignment["task"] in {t.name for t in TASKS}
        assert assignment["coalition"] == ["sdk-robot-1"]
        assert wait(lambda: c.plan.number >= assignment["plan"])


def _doc_commands(text: str, section: str) -> list[list[str]]:
    """The shell commands of a docs page's section, one per ```sh block, split into words."""
    part = text.split(f"## {section}\n", 1)[1].split("\n## ", 1)[0]
    return [shlex.split(block.split("\n```", 1)[0]) for block in part.split("```sh\n")[1:]]


@pytest.mark.slow
def test_the_minimal_robot_of_docs_sdk_md_runs_beside_the_coordinator_it_names(tmp_path):
    """docs/sdk.md's minimal robot and the coordinator command its "Run it" gives (issue 35:
    the page never said how to start one, nor with which files) are extracted from the page
    and run as written, on a port of the test's own.  The robot is given a task, reports it
    underway and completed, and the coordinator takes the task out of the set; it never
    warns that no coordinator is seen."""
    text = (ROOT / "docs" / "sdk.md").read_text()
    block = text.split("## A complete minimal robot", 1)[1].split("```python\n", 1)[1]
    script = tmp_path / "minimal_robot.py"
    script.write_text(block.split("\n```", 1)[0] + "\n")
    coordinator, robot = _doc_commands(text, "Run it")
    ep = f"tcp/127.0.0.1:{free_port()}"
    here = {"tcp/127.0.0.1:7447": ep, "coalition-fleet": [sys.executable, "-m",
                                                          "coalition_fleet.cli"],
            "python": [sys.executable], "minimal_robot.py": str(script)}

    def words(cmd: list[str]) -> list[str]:
        out = []
        for w in cmd:
            v = here.get(w, w)
            out += v if isinstance(v, list) else [v]
        return out

    assert coordinator[:2] == ["coalition-fleet", "coordinator"] and ep not in coordinator
    proc = subprocess.Popen(words(coordinator), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=open(tmp_path / "coordinator.err", "w"), text=True)
    out = Lines(proc)
    try:
        out.until("coordinator for fleet 'robotarium'", 60)
        ran = subprocess.run([*words(robot), "--tasks", "1"], capture_output=True, text=True,
                             timeout=120, cwd=tmp_path)
        assert ran.returncode == 0, ran.stderr[-2000:]
        done = ran.stdout.strip().splitlines()[-1]
        assert done.startswith("completed "), ran.stdout
        task = done.split()[1]
        assert task in {t.name for t in TASKS}
        assert "no coordinator" not in ran.stderr, ran.stderr[-2000:]
        with zenoh.open(client_config([ep])) as s:
            def finished() -> dict:
                for r in s.get("coalition/robotarium/coordinator/status", timeout=5):
                    if r.ok is not None:
                        return json.loads(r.ok.payload.to_bytes()).get("finished", {})
                return {}
            assert wait(lambda: finished().get(task) == "completed", 30)
    finally:
        interrupt(proc, 30)


def test_a_robot_says_when_no_coordinator_of_its_fleet_is_seen(caplog):
    """A robot beside a router but no coordinator of its fleet warned of nothing and waited
    for ever (issue 35: the SDK's robot beside the demo, on another fleet name).  Now it
    logs a warning once per absence, an info line when a coordinator comes, and warns again
    once the coordinator is gone for as long."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    said = lambda: [r.getMessage() for r in caplog.records  # noqa: E731
                    if "no coordinator of fleet 'robotarium' seen" in r.getMessage()]
    caplog.set_level(logging.INFO, logger="coalition_agent")
    with zenoh.open(router_config([ep])), \
            FleetAgent("robotarium", "lonely-1", "ground", dict(LONE_TRAITS), connect=[ep],
                       no_coordinator_s=0.5) as robot:
        assert wait(lambda: len(said()) == 1, 30), caplog.text
        assert ep in said()[0] and "coalition-fleet coordinator --fleet robotarium" in said()[0]
        assert not robot.coordinator_up
        client = client_config([ep])
        with Coordinator("robotarium", TASKS, LIBRARY, client, debounce_s=0.02,
                         settle_quiet_s=ARRIVAL_QUIET_S):
            assert wait(lambda: robot.coordinator_up and robot.assignment is not None, 30)
            assert any("a coordinator of fleet 'robotarium' is up" in r.getMessage()
                       for r in caplog.records)
            assert len(said()) == 1
        assert wait(lambda: len(said()) == 2, 30), caplog.text  # it went: said again
        assert not robot.coordinator_up


def _crc32(data: bytes) -> int:
    """CRC-32 as docs/protocol.md defines it, bit by bit: what a robot in another language
    would write from the docs."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def test_a_robots_keys_carry_the_shard_docs_protocol_md_defines():
    text = (ROOT / "docs" / "protocol.md").read_text()
    examples = re.findall(r"`([A-Za-z0-9_.:-]+)` → `([0-9a-f]{2})`", text)
    assert len(examples) >= 4
    for aid, expected in examples:
        assert shard(aid) == expected == f"{_crc32(aid.encode()) % 64:02x}", aid
    for aid in ("a", "Z" * 64, "x:y.z_w-1", "ground-10"):
        assert shard(aid) == f"{_crc32(aid.encode()) % 64:02x}"
    k = Keys("robotarium")
    key = k.agent("ground-1", "advertisement")
    assert key == "coalition/robotarium/agent/20/ground-1/advertisement"
    assert k.agent_id(key) == "ground-1" and message_type(key) == "advertisement/1"
    # another id's shard, the old layout, another fleet: no agent, no message type
    for bad in (key.replace("/20/", "/21/"), "coalition/robotarium/agent/ground-1/advertisement",
                key.replace("robotarium", "other")):
        assert k.agent_id(bad) is None
    assert message_type(key.replace("/20/", "/21/")) is None
    assert message_type("coalition/robotarium/agent/ground-1/advertisement") is None
    # logs of the layout before shards replay onto today's keys; other keys are unchanged
    assert relayout("coalition/robotarium/agent/ground-1/advertisement") == key
    for same in (key, "coalition/robotarium/task/move_debris/coalition",
                 "coalition/robotarium/plan", "coalition/robotarium/operator/demonstration"):
        assert relayout(same) == same
    # a shard level spreads ids: 10,000 ids over the 64 shards, none with twice its share
    counts = {}
    for i in range(10_000):
        counts[shard(f"r{i}")] = counts.get(shard(f"r{i}"), 0) + 1
    assert len(counts) == 64 and max(counts.values()) < 2 * 10_000 / 64


def test_a_mavlink_tunnel_carries_datagrams_both_ways_bounded_and_out_of_wildcards():
    """coalition_agent.tunnel over a real router: the robot's end talks to an "autopilot"
    socket (udpout), the ground end answers whoever connects to its port (udpin); a datagram
    beyond MAX_DATAGRAM is dropped and counted at either end; and the `@mavlink` keys reach
    no `coalition/<fleet>/**` subscriber (the recorder's, the console's)."""
    import socket

    from coalition_agent.tunnel import MAX_DATAGRAM, MavlinkTunnel

    ep = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("robotarium")
    wild: list[str] = []
    with zenoh.open(router_config([ep])), zenoh.open(client_config([ep])) as robot_s, \
            zenoh.open(client_config([ep])) as gcs_s, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as autopilot, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        gcs_s.declare_subscriber(f"{keys.base}/**", lambda s: wild.append(str(s.key_expr)))
        autopilot.bind(("127.0.0.1", 0))
        autopilot.settimeout(10)
        gcs.settimeout(10)
        with MavlinkTunnel.robot(robot_s, keys, "aerial-1",
                                 f"udpout:127.0.0.1:{autopilot.getsockname()[1]}") as up, \
                MavlinkTunnel.ground(gcs_s, keys, "aerial-1") as down:
            assert down.endpoint == f"udpout:127.0.0.1:{down.port}"
            gcs.connect(("127.0.0.1", down.port))
            assert subscribed(gcs_s, keys.mavlink("aerial-1", "down"))
            assert subscribed(robot_s, keys.mavlink("aerial-1", "up"))
            gcs.send(b"\xfd" + b"x" * (MAX_DATAGRAM + 1))  # too big: dropped at the ground end
            gcs.send(b"\xfdheartbeat")
            data, peer = autopilot.recvfrom(4096)
            assert data == b"\xfdheartbeat" and down.counts.dropped == 1
            autopilot.sendto(b"y" * (MAX_DATAGRAM + 1), peer)  # too big at the robot's end
            autopilot.sendto(b"\xfdmission_ack", peer)
            assert gcs.recv(4096) == b"\xfdmission_ack"
            assert (up.counts.to_zenoh, up.counts.from_zenoh, up.counts.dropped) == (1, 1, 1)
            assert (down.counts.to_zenoh, down.counts.from_zenoh) == (1, 1)
            robot_s.put(keys.agent("aerial-1", "pose"), b"")  # the wildcard hears others
            assert wait(lambda: keys.agent("aerial-1", "pose") in wild, 10)
    assert not [k for k in wild if "mavlink" in k]
    with pytest.raises(ValueError, match="is not udpin|udpout:host:port"):
        MavlinkTunnel(None, "a", "b", "serial:/dev/ttyUSB0")
    with pytest.raises(ValueError, match="up or down"):
        keys.mavlink("aerial-1", "sideways")
