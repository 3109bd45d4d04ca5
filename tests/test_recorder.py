"""The flight recorder on a live bus: real Zenoh sessions, real MCAP files."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
import zenoh
from coalition_agent import FleetAgent, client_config
from coalition_agent.keys import Keys
from mcap.reader import make_reader
from support.fleet import (
    ARRIVAL_QUIET_S,
    FLEET,
    LIBRARY,
    TASKS,
    free_port,
    settled,
    subscribed,
    wait,
)

from coalition_fleet.allocation.documents import validate
from coalition_fleet.cli import main
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.logs import reading as logs
from coalition_fleet.logs.recorder import Recorder
from coalition_fleet.protocol import MESSAGES


@pytest.fixture
def bus():
    port = free_port()
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([f"tcp/127.0.0.1:{port}"]),
                     debounce_s=0.02, settle_quiet_s=ARRIVAL_QUIET_S) as c:
        yield port, c


def valid_by_the_log_alone(path) -> int:
    """Validate every message of an MCAP log with only the schemas stored in it (no file of
    schemas/ at hand, no registry: an external $ref would not resolve); returns the count."""
    import json

    import jsonschema

    n = 0
    with open(path, "rb") as f:
        for schema, _, message in make_reader(f).iter_messages():
            jsonschema.Draft202012Validator(json.loads(schema.data)).validate(
                json.loads(message.data))
            n += 1
    return n


def agents_on(port):
    return [FleetAgent("robotarium", aid, sp.name, sp.traits,
                       connect=[f"tcp/127.0.0.1:{port}"]).start() for aid, sp in FLEET.agents()]


KINDS = ("advertisement/1", "assignment/1", "ack/1", "coalition/1", "plan/1", "presence/1")


def test_a_recorded_session_reads_back_and_every_message_fits_its_schema(bus, tmp_path):
    port, c = bus
    session = zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
    rec = Recorder(session, "robotarium", tmp_path / "log.mcap",
                   metadata={"tasks": {"names": ",".join(LIBRARY.task_names)}}).start()
    agents = agents_on(port)
    try:
        assert wait(lambda: len(c.plan.assignments) == 12)
        agents[0].close()
        assert wait(lambda: "ground-1" not in c.registry.agents)
        assert wait(lambda: rec.recorded.get("presence/1", 0) >= 14)  # 13 came, 1 left
        # the plan record is set before its messages go out: wait until each kind has come
        # (under load the coalitions could still be on their way when the recorder closed)
        assert wait(lambda: all(rec.recorded.get(k, 0) > 0 for k in KINDS)), rec.recorded
    finally:
        rec.close()
        session.close()
        for a in agents[1:]:
            a.close()
    info = logs.info(tmp_path / "log.mcap")
    # How many advertisements and plans a run holds depends on timing; that every message the
    # recorder took is in the file, and every kind of message is there, does not.
    assert info.complete and info.messages == sum(rec.recorded.values())
    assert info.types["presence/1"] >= 14 and info.types["assignment/1"] >= 12
    for kind in KINDS:
        assert info.types[kind] > 0, kind
    assert info.metadata["fleet"]["name"] == "robotarium" and "tasks" in info.metadata
    for m in logs.read(tmp_path / "log.mcap"):
        validate(m.data, MESSAGES[m.message_type])
    assert valid_by_the_log_alone(tmp_path / "log.mcap") == info.messages
    presence = [m.data for m in logs.read(tmp_path / "log.mcap") if m.message_type == "presence/1"]
    assert {"schema": "presence/1", "agent": "ground-1", "alive": False} in presence
    with open(tmp_path / "log.mcap", "rb") as f:  # what Foxglove needs: jsonschema + json
        summary = make_reader(f).get_summary()
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    assert {ch.message_encoding for ch in summary.channels.values()} == {"json"}
    assert summary.chunk_indexes  # chunked
    assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}


def test_rotation_by_size(bus, tmp_path):
    port, c = bus
    session = zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
    rec = Recorder(session, "robotarium", tmp_path / "log.mcap", rotate_bytes=4000).start()
    agents = agents_on(port)
    try:
        assert wait(lambda: len(c.plan.assignments) == 12)
        assert wait(lambda: len(rec.files) >= 2 and sum(rec.recorded.values()) > 40)
    finally:
        rec.close()
        session.close()
        for a in agents:
            a.close()
    assert len(rec.files) >= 2
    assert sum(logs.info(f).messages for f in rec.files) > 40
    assert all(logs.info(f).complete for f in rec.files)


def recording(port) -> bool:
    """The recorder process is subscribed (only it listens to agents' mission keys here)."""
    with zenoh.open(client_config([f"tcp/127.0.0.1:{port}"])) as s:
        return subscribed(s, Keys("robotarium").agent("probe", "mission"), timeout=30)


def _record(port, out, seconds=30, *extra: str):
    return subprocess.Popen([sys.executable, "-m", "coalition_fleet.cli", "record",
                             "--fleet", "robotarium", "--out", str(out), "--seconds", str(seconds),
                             "--connect", f"tcp/127.0.0.1:{port}", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_a_killed_recorder_loses_nothing_that_was_flushed(bus, tmp_path):
    """Issue 16: nothing reached disk until a 64 KiB chunk filled (36 s with 8 quiet robots),
    so a SIGKILL left a 0-byte file.  Now the header is on disk once the recorder runs, and
    every message is within `--flush-s` of being on disk: with the bus quiet, the unfinished
    file catches up with what a raw subscriber saw (the recorder still running, nothing
    closed), and the file a SIGKILL leaves holds all of it."""
    port, c = bus
    out = tmp_path / "live.mcap"
    p = _record(port, out, 60, "--flush-s", "0.2")
    try:
        assert recording(port)
        header = logs.info(out)  # readable before any message: header and metadata
        assert header.messages == 0 and header.metadata["fleet"]["name"] == "robotarium"
        seen: dict[str, int] = {}
        with zenoh.open(client_config([f"tcp/127.0.0.1:{port}"])) as raw:
            raw.declare_subscriber("coalition/robotarium/agent/**", lambda s: seen.__setitem__(
                str(s.key_expr), seen.get(str(s.key_expr), 0) + 1))
            assert subscribed(raw, Keys("robotarium").agent("probe", "mission"))
            agents = [FleetAgent("robotarium", aid, sp.name, sp.traits,  # a few quiet robots:
                                 connect=[f"tcp/127.0.0.1:{port}"],  # no full chunk
                                 advertise_every_s=0).start()
                      for aid, sp in list(FLEET.agents())[:4]]
            try:
                assert wait(lambda: settled(c, agents))

                def logged() -> dict[str, int]:
                    counts = logs.info(out).channels
                    return {k: n for k, n in counts.items()
                            if "/agent/" in k and not k.endswith("/alive")}

                assert wait(lambda: seen and logged() == seen, timeout=30), \
                    sorted(set(logged().items()) ^ set(seen.items()))
                on_disk = logged()
                p.send_signal(signal.SIGKILL)
                p.wait()
            finally:
                for a in agents:
                    a.close()
        after = logged()  # the killed file still holds all of it (later messages may follow)
        assert all(after.get(k, 0) >= n for k, n in on_disk.items()), (on_disk, after)
        assert not logs.info(out).complete
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.mark.slow
def test_sigkill_leaves_what_was_written_readable_and_recover_finishes_it(bus, tmp_path):
    port, c = bus
    out = tmp_path / "killed.mcap"
    p = _record(port, out)
    assert recording(port)
    agents = agents_on(port)
    try:
        assert wait(lambda: len(c.plan.assignments) == 12)
        for _ in range(30):  # enough traffic for a few chunks
            for a in agents:
                a.update_traits(payload_lb=a.traits["payload_lb"])
            time.sleep(0.02)
        assert wait(lambda: out.stat().st_size > 0)  # a chunk or more on disk
        p.send_signal(signal.SIGKILL)
        p.wait()
    finally:
        for a in agents:
            a.close()
    info = logs.info(out)
    assert not info.complete and info.messages > 0  # the chunks written before the kill
    fixed = tmp_path / "fixed.mcap"
    assert main(["log", "recover", str(out), "--out", str(fixed)]) == 0
    again = logs.info(fixed)
    assert again.complete and again.messages == info.messages
    with open(fixed, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == info.messages


@pytest.mark.slow
def test_sigint_finishes_the_file(bus, tmp_path):
    port, _ = bus
    out = tmp_path / "stopped.mcap"
    p = _record(port, out)
    assert recording(port)
    p.send_signal(signal.SIGINT)
    assert p.wait(timeout=10) == 0
    assert logs.info(out).complete


def test_corrupt_and_truncated_logs_give_one_line_errors(bus, tmp_path, capsys):
    port, c = bus
    session = zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
    rec = Recorder(session, "robotarium", tmp_path / "ok.mcap").start()
    agents = agents_on(port)
    assert wait(lambda: len(c.plan.assignments) == 12)
    rec.close()
    session.close()
    for a in agents:
        a.close()
    data = (tmp_path / "ok.mcap").read_bytes()
    (tmp_path / "half.mcap").write_bytes(data[: len(data) // 2])
    half = logs.info(tmp_path / "half.mcap")
    assert not half.complete  # read up to the damage, no crash
    (tmp_path / "garbage.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 4)
    (tmp_path / "text.mcap").write_text("hello")
    for name in ("garbage.mcap", "text.mcap", "missing.mcap"):
        assert main(["log", "info", str(tmp_path / name)]) in (0, 2)
        err = capsys.readouterr().err
        assert "Traceback" not in err
    assert main(["log", "info", str(tmp_path / "text.mcap")]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


def _before_shards(src, dst) -> int:
    """A copy of a log with robots' keys in the layout before shards
    (`coalition/<fleet>/agent/<id>/<leaf>`), as logs recorded until 2026-12-19 have them;
    returns how many topics it changed."""
    from mcap.writer import CompressionType, Writer

    changed = set()
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start()
        sids, cids = {}, {}
        for schema, channel, message in reader.iter_messages():
            if schema.id not in sids:
                sids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in cids:
                parts = channel.topic.split("/")
                topic = channel.topic
                if len(parts) == 6 and parts[2] == "agent":
                    topic = "/".join(parts[:3] + parts[4:])
                    changed.add(topic)
                cids[channel.id] = w.register_channel(topic, channel.message_encoding,
                                                      sids[schema.id], dict(channel.metadata))
            w.add_message(cids[channel.id], message.log_time, message.data,
                          message.publish_time)
        for record in reader.iter_metadata():
            w.add_metadata(record.name, dict(record.metadata))
        w.finish()
    return len(changed)


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["today", "before shards"])
def test_replay_into_a_fresh_coordinator_gives_the_same_plan(bus, tmp_path, layout):
    from coalition_fleet.logs.replay import Replayer

    port, c = bus
    session = zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
    rec = Recorder(session, "robotarium", tmp_path / "live.mcap").start()
    agents = agents_on(port)
    try:
        assert wait(lambda: len(c.plan.assignments) == 12)
        assert wait(lambda: rec.recorded.get("ack/1", 0) >= 12)
        live = c.plan.message
    finally:
        rec.close()
        session.close()
    port2 = free_port()
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([f"tcp/127.0.0.1:{port2}"]),
                     debounce_s=0.02, settle_quiet_s=ARRIVAL_QUIET_S) as fresh, \
            zenoh.open(client_config([f"tcp/127.0.0.1:{port2}"])) as s:
        assert subscribed(s, Keys("robotarium").agent("probe", "advertisement"))
        replayer = Replayer(s)
        log = tmp_path / "live.mcap"
        if layout == "before shards":  # replayed onto today's keys (keys.relayout)
            assert _before_shards(log, tmp_path / "old.mcap") >= 13 * 3
            log = tmp_path / "old.mcap"
        assert replayer.play(log, speed=4.0) > 0
        assert wait(lambda: fresh.plan.message is not None and
                    len(fresh.plan.assignments) == 12)
        again = fresh.plan.message
    for a in agents:
        a.close()
    assert again["assignments"] == live["assignments"]
    assert [(co["task"], co["strategy"], co["members"]) for co in again["coalitions"]] == \
        [(co["task"], co["strategy"], co["members"]) for co in live["coalitions"]]


def test_an_operator_demonstration_is_logged_and_learned_from(bus, tmp_path, capsys):
    port, c = bus
    session = zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
    rec = Recorder(session, "robotarium", tmp_path / "demo.mcap").start()
    agents = agents_on(port)
    try:
        assert wait(lambda: len(c.registry.agents) == 13)
        f = tmp_path / "assignment.json"
        f.write_text('{"move_debris": {"ground": 5}, "search_urban": {"aerial": 4}, '
                     '"retrieve_narrow": {"mini_ground": 3}}')
        args = ["operator", "demonstrate", "--fleet", "robotarium", "--assignment", str(f),
                "--connect", f"tcp/127.0.0.1:{port}", "--operator", "ada"]
        assert main(args) == 0
        f.write_text('{"move_debris": {"ground": 9}}')  # more than the live team has
        assert main(args) == 2
        assert "but the team has 5" in capsys.readouterr().err
        assert wait(lambda: rec.recorded.get("demonstration/1", 0) >= 1)
    finally:
        rec.close()
        session.close()
        for a in agents:
            a.close()
    demos = [m.data for m in logs.read(tmp_path / "demo.mcap")
             if m.message_type == "demonstration/1"]
    assert len(demos) == 1 and demos[0]["operator"] == "ada"
    # the demonstration's schema refers to two other files: bundled, it stands alone
    assert valid_by_the_log_alone(tmp_path / "demo.mcap") > 0
    assert {s["name"]: s["count"] for s in demos[0]["species"]} == {
        "aerial": 4, "ground": 5, "mini_aerial": 1, "mini_ground": 3}
    out = tmp_path / "lib.json"
    assert main(["learn", str(tmp_path / "demo.mcap"), "--out", str(out)]) == 0
    assert out.exists()


def test_executed_plans_that_succeeded_count_as_demonstrations_when_asked(bus, tmp_path,
                                                                          capsys):
    port, c = bus
    session = zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
    rec = Recorder(session, "robotarium", tmp_path / "run.mcap").start()
    agents = agents_on(port)
    try:
        assert wait(lambda: len(c.plan.assignments) == 12)
        assert wait(lambda: all(a.assignment for a in agents if a.id in c.plan.assignments))
        done = next(a for a in agents if c.plan.assignments.get(a.id) == "search_urban")
        plans = rec.recorded.get("plan/1", 0)
        done.report("completed")
        assert wait(lambda: c.finished.get("search_urban") == "completed")
        # the report and the plan that followed it are in the log
        assert wait(lambda: rec.recorded.get("task_status/1", 0) >= 1 and
                    rec.recorded.get("plan/1", 0) > plans)
    finally:
        rec.close()
        session.close()
        for a in agents:
            a.close()
    with pytest.raises(ValueError, match="no demonstrations"):
        logs.demonstrations_document([tmp_path / "run.mcap"])  # off by default
    doc = logs.demonstrations_document([tmp_path / "run.mcap"], executed_plans=True)
    assert [d["assignment"] for d in doc["demonstrations"]] == [{"search_urban": {"aerial": 4}}]
    # one success is not enough to learn every task from: said in one line
    assert main(["learn", str(tmp_path / "run.mcap"), "--executed-plans",
                 "--out", str(tmp_path / "lib.json")]) == 2
    assert "has no demonstrations" in capsys.readouterr().err


@pytest.mark.slow
def test_an_operator_can_demonstrate_interactively(bus, tmp_path):
    port, c = bus
    session = zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
    rec = Recorder(session, "robotarium", tmp_path / "ask.mcap").start()
    agents = agents_on(port)
    try:
        assert wait(lambda: len(c.registry.agents) == 13)
        r = subprocess.run([sys.executable, "-m", "coalition_fleet.cli", "operator",
                            "demonstrate", "--fleet", "robotarium",
                            "--connect", f"tcp/127.0.0.1:{port}"],
                           input="ground=5\naerial=4\nmini_ground=3\n", text=True,
                           capture_output=True, timeout=30)
        assert r.returncode == 0, r.stderr
        assert "live team" in r.stdout
        assert wait(lambda: rec.recorded.get("demonstration/1", 0) >= 1)
    finally:
        rec.close()
        session.close()
        for a in agents:
            a.close()
    demos = [m.data for m in logs.read(tmp_path / "ask.mcap")
             if m.message_type == "demonstration/1"]
    assert demos and demos[0]["assignment"] == {"move_debris": {"ground": 5},
                                                "search_urban": {"aerial": 4},
                                                "retrieve_narrow": {"mini_ground": 3}}


@pytest.fixture
def small_disk(tmp_path):
    """A real file system of 192 KiB (tmpfs), mounted for the test: a disk that fills."""
    where = tmp_path / "disk"
    where.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=192k", "tmpfs", str(where)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"this machine does not let the tests mount a tmpfs: {done.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.mark.slow
def test_a_full_disk_stops_the_recording_in_one_line_and_keeps_what_was_written(
        bus, tmp_path, small_disk):
    """Issue 15, finding 10: a full disk brought ~135 tracebacks, nothing in the status and
    an exit 1 with a traceback.  Now: one line, exit 2, and the chunks written stay readable;
    the coordinator recording in-process notes it in its status and plans on."""
    port, c = bus
    out = small_disk / "full.mcap"
    p = _record(port, out, seconds=120)
    assert recording(port)
    agents = agents_on(port)
    try:
        assert wait(lambda: len(c.plan.assignments) == 12)
        # an in-process recorder on the same full disk, as `coordinator --record` runs it
        session = zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
        rec = Recorder(session, "robotarium", small_disk / "coordinator.mcap",
                       on_error=c.note).start()
        filler = b"x" * 4096
        while p.poll() is None:  # traffic until the recorder process gives up
            for a in agents:
                a.update_traits(payload_lb=a.traits["payload_lb"])
            session.put(Keys("robotarium").agent("ground-1", "mission"), filler)  # rejected
            time.sleep(0.01)
        assert p.returncode == 2
        err = p.stderr.read()
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        assert "recording stopped" in err and "No space left on device" in err
        assert wait(lambda: rec.error is not None)
        assert "No space left on device" in rec.error
        assert any("recording stopped" in e["event"] for e in c.status()["events"])
        before = c.plan.number
        agents[0].close()  # the coordinator plans on
        assert wait(lambda: c.plan.number > before and "ground-1" not in c.plan.assignments)
        rec.close()  # closing a stopped recorder raises nothing
        session.close()
    finally:
        for a in agents:
            a.close()
    kept = logs.info(out)  # read as it is, or recovered whole
    assert kept.messages > 0
    # and both open in the mcap library itself (issue 39: they did not)
    for path in (out, small_disk / "coordinator.mcap"):
        with open(path, "rb") as f:
            assert sum(1 for _ in make_reader(f).iter_messages()) > 0, path


def test_the_recorder_takes_a_message_s_subject_from_its_key(bus, tmp_path):
    """Issue 15, item 4: a payload naming another agent than its key's is refused and
    counted, in the recorder as in the coordinator and the console."""
    import msgpack

    from coalition_fleet.protocol import Keys

    port, _ = bus
    keys = Keys("robotarium")
    session = zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
    rec = Recorder(session, "robotarium", tmp_path / "log.mcap").start()
    try:
        assert subscribed(session, keys.agent("ground-1", "mission"))
        for i in range(5):
            session.put(keys.agent("ground-1", "advertisement"), msgpack.packb(
                {"schema": "advertisement/1", "id": f"ghost-{i}", "species": "ground",
                 "traits": {"payload_lb": 10.0}}))
            session.put(keys.agent("ground-1", "mission"), msgpack.packb(
                {"schema": "mission/1", "agent": "aerial-1", "state": "online"}))
        assert wait(lambda: rec.rejections.total == 10)
        assert "names 'ghost-0', not its key's agent 'ground-1'" in " ".join(
            rec.rejections.recent)
    finally:
        rec.close()
        session.close()
    assert not [m for m in logs.read(tmp_path / "log.mcap")
                if m.message_type in ("advertisement/1", "mission/1")]
