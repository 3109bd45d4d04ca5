"""Floods and lies from inside the permitted space (issue 39), each a regression test.

Real Zenoh on loopback: the coordinator with the shipped secure router embedded (in a
process of its own where its memory is measured), robots holding their own credentials, and
strangers where the default mode lets anyone speak.  Bounds are in bytes and counts, never
in wall time; the figures printed (`-s`) are measurements, not assertions.
"""

from __future__ import annotations

import threading
import time

import msgpack
import pytest
import zenoh
from coalition_agent.inbox import Inbox
from support.fake_shell import WALL0
from support.fleet import (
    ARRIVAL_QUIET_S,
    FLEET,
    LIBRARY,
    TASKS,
    free_port,
    start_agents,
    wait,
)
from support.floods import CoordinatorProcess, ask_status, configure, flood

from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.coordinator.daemon import MAX_QUEUED_BYTES, REFUSAL_CREDIT
from coalition_fleet.coordinator.leadership import Election
from coalition_fleet.coordinator.membership import Agent, Membership
from coalition_fleet.coordinator.planning import assignment, coalition_message
from coalition_fleet.coordinator.rations import Ration, Rations
from coalition_fleet.coordinator.refusals import Refusals
from coalition_fleet.protocol import MAX_LISTED, MAX_PAYLOAD, Keys, decode, encode

K = Keys("robotarium")
MEMORY_CAP_MIB = 256  # docs/limits.md, "Budgets": the most a flood adds to the coordinator


# ---------------------------------------------------------------------- the pieces
def test_the_inbox_is_bounded_in_bytes_and_its_urgent_lane_comes_first():
    box = Inbox(100, max_bytes=1000, urgent_size=2)
    assert [box.put(i, size=400) for i in range(3)] == [True, True, False]
    assert box.dropped == 1 and box.dropped_bytes == 400 and box.bytes == 800
    assert box.put("query", urgent=True) and box.put("presence", urgent=True)
    assert not box.put("third", urgent=True)  # the urgent lane has a room of its own
    assert [box.get(timeout=0) for _ in range(4)] == ["query", "presence", 0, 1]
    assert box.bytes == 0 and box.put("again", size=1000)


def test_a_robot_s_ration_and_the_strangers_shared_one():
    present = {"alpha"}
    r = Rations(present, robot=Ration(10, 5, 10_000, 2_000),
                strangers=Ration(100, 3, 10**6, 10**6))
    assert sum(r.allow("alpha", "status", 10, 0.0) for _ in range(20)) == 5  # the burst
    assert r.allow("alpha", "status", 10, 0.1)  # refilled at 10 a second
    assert not r.allow("alpha", "ack", 3_000, 0.2)  # over its bytes
    # a million made-up ids cost what one stranger does: one shared bucket
    assert sum(r.allow(f"made-up-{i}", "advertisement", 1, 1.0) for i in range(1000)) == 3
    assert r.counts() == {"status": 15, "ack": 1, "advertisement (not present)": 997}


def test_refusals_have_a_total_budget_over_all_ids():
    r = Refusals(total_per_s=10.0, total_burst=20.0)
    told = sum(r.due(f"made-up-{i}", "not msgpack", 0.0) for i in range(50_000))
    assert told == 20 and r.over_budget == 50_000 - 20
    assert sum(r.due(f"later-{i}", "not msgpack", 1.0) for i in range(100)) == 10


def test_a_trickle_of_candidate_tokens_cannot_hold_a_takeover_off_for_ever():
    now = int(WALL0 * 1e9)
    e = Election(epoch=now, name=f"{now}-me-1", patience_ns=3 * 10**9)
    lead_at = None
    for step in range(20):  # a plausible older candidate every 1.5 s, none ever verified
        t = now + step * 1_500_000_000
        e.seen(f"{now - 10**9 - step}-stranger{step}-0", True, now_ns=t)
        if step >= 2:  # each lies pending until its verification times out (2 s)
            e.verified(f"{now - 10**9 - step + 2}-stranger{step - 2}-0", None)
        if e.decide(now_ns=t) == "lead":
            lead_at = step
            break
    assert lead_at is not None and lead_at * 1.5 <= 4.5  # within the patience and a step


def test_an_assignment_for_a_coalition_of_1200_long_ids_fits_its_limit():
    ids = [f"{i:04d}-" + "r" * 59 for i in range(1200)]  # 64 characters each
    held = ("transport", 0, tuple(ids), False)
    payload = encode(assignment(int(WALL0 * 1e9), 7, ids[0], held))
    msg = decode(payload, "assignment/1")
    assert len(payload) <= MAX_PAYLOAD and msg["coalition_size"] == 1200
    assert msg["coalition"] == ids[:MAX_LISTED]
    # the whole coalition goes out in coalition/1 (and the plan), within their limits
    whole = coalition_message(7, "transport", ids, False)
    assert decode(encode(whole), "coalition/1")["members"] == ids


# ---------------------------------------------------------------------- on the bus
def _poll_status(session: zenoh.Session, stop: threading.Event, answers: list) -> None:
    while not stop.is_set():
        got, took = ask_status(session, K.coordinator("status"), 30)
        answers.append((got is not None, took))
        time.sleep(0.1)


@pytest.mark.slow
@pytest.mark.parametrize("leaf", ["status", "ack"])
def test_one_robot_flooding_its_own_key_costs_bounded_memory_and_status_is_answered(
        tmp_path, leaf):
    """Issue 39, finding 1: alpha, with its own credential, flooded its own status key and
    grew the coordinator by 1,757 MiB in 20 s (its ack key: OOM in 15 s).  Here 40,000
    messages of 60 KB (2.4 GB, on a router without its own rate limit, so that the
    coordinator's budgets are what is tested) add less than MEMORY_CAP_MIB, and the status
    query is answered throughout."""
    port = free_port()
    c = CoordinatorProcess(tmp_path, port, changes={"downsampling": []}).start()
    try:
        operator = zenoh.open(zenoh.Config.from_file(str(
            configure(tmp_path, "operator.json5", port))))
        got, _ = ask_status(operator, K.coordinator("status"), 10)
        assert got is not None
        before, _ = c.rss_kib()
        answers: list = []
        stop = threading.Event()
        poller = threading.Thread(target=_poll_status, args=(operator, stop, answers))
        poller.start()
        junk = msgpack.packb({"schema": "task_status/1" if leaf == "status" else "ack/1",
                              "agent": "alpha", "detail": "x" * 60_000})
        proc, done = flood(configure(tmp_path, "agent-alpha.json5", port),
                           [K.agent("alpha", leaf)], [junk], 40_000,
                           token=K.agent("alpha", "alive"))
        sent = done.get(timeout=300)
        proc.join(30)
        got, _ = ask_status(operator, K.coordinator("status"), 30)
        stop.set()
        poller.join()
        _, peak = c.rss_kib()
        grew = (peak - before) / 1024
        slowest = max(t for _, t in answers)
        print(f"\n{leaf} flood of {sent} x {len(junk)} B: peak RSS +{grew:.0f} MiB, "
              f"{len(answers)} status answers, slowest {slowest:.2f} s; "
              f"inbound {got['inbound']}")
        assert sent == 40_000 and all(ok for ok, _ in answers) and len(answers) >= 1
        assert grew < MEMORY_CAP_MIB
        inbound = got["inbound"]
        assert inbound["rationed"].get(leaf, 0) > 0  # counted where the operator looks
        assert inbound["max_queued_bytes"] == MAX_QUEUED_BYTES
        operator.close()
    finally:
        c.close()


@pytest.mark.slow
def test_the_router_limits_a_robots_acks_and_statuses_not_its_neighbours(tmp_path):
    """Issue 39, deliverable 2: with the shipped router.json5, alpha's flood on its own ack
    and status keys is cut at the router (100 a second each); beta's acks, spaced as the
    SDK spaces them (EVENT_GAP_S), all arrive."""
    from coalition_agent import EVENT_GAP_S
    port = free_port()
    router = zenoh.open(zenoh.Config.from_file(str(configure(tmp_path, "router.json5",
                                                             port))))
    heard: dict[str, int] = {}
    lock = threading.Lock()

    def count(sample) -> None:
        with lock:
            who = str(sample.key_expr).split("/")[-2:]
            heard["/".join(who)] = heard.get("/".join(who), 0) + 1

    subs = [router.declare_subscriber(K.agents(leaf), count) for leaf in ("ack", "status")]
    beta = zenoh.open(zenoh.Config.from_file(str(configure(tmp_path, "agent-beta.json5",
                                                           port))))
    proc, done = flood(configure(tmp_path, "agent-alpha.json5", port),
                       [K.agent("alpha", "ack"), K.agent("alpha", "status")],
                       [b"\xc1" * 1000], 200_000)
    for _ in range(20):  # beta acknowledges throughout alpha's flood
        beta.put(K.agent("beta", "ack"), b"beta")
        time.sleep(EVENT_GAP_S)
    sent = done.get(timeout=120)
    proc.join(30)
    assert wait(lambda: heard.get("beta/ack") == 20, 5), heard
    flooded = heard.get("alpha/ack", 0) + heard.get("alpha/status", 0)
    print(f"\nalpha put {sent} acks and statuses, {flooded} passed the router; {heard}")
    assert sent == 200_000 and 0 < flooded < sent // 50
    del subs
    beta.close()
    router.close()


@pytest.mark.slow
def test_refusals_do_not_amplify_and_a_loss_is_planned_during_a_flood_of_made_up_ids():
    """Issue 39, finding 2: 50,000 one-byte advertisements on made-up ids brought back
    50,000 refusals (159 times the bytes) and held a real robot's loss off for 34-66 s.
    Now the refusals' bytes stay within the bytes that came in (and REFUSAL_CREDIT), and
    the loss is planned while the flood lasts."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([endpoint]),
                     debounce_s=0.02, settle_quiet_s=ARRIVAL_QUIET_S) as c:
        agents = start_agents(port)
        try:
            assert wait(lambda: len(c.plan.assignments) >= 10, 20), c.status()
            watcher = zenoh.open(zenoh.Config.from_json5(
                f'{{mode: "client", connect: {{endpoints: ["{endpoint}"]}}, '
                f'scouting: {{multicast: {{enabled: false}}}}}}'))
            refused = [0, 0]  # refusals heard, their bytes
            plans: list[tuple[float, set]] = []
            lock = threading.Lock()

            def on_refusal(sample) -> None:
                with lock:
                    refused[0] += 1
                    refused[1] += len(sample.payload.to_bytes())

            def on_plan(sample) -> None:
                plan = msgpack.unpackb(sample.payload.to_bytes())
                plans.append((time.monotonic(), set(plan["assignments"])))

            subs = [watcher.declare_subscriber(K.agents("refusal"), on_refusal),
                    watcher.declare_subscriber(K.plan, on_plan)]
            cfg = tmp_config(endpoint)
            ids = [f"made-up-{i}" for i in range(50_000)]
            proc, done = flood(cfg, [K.agent(i, "advertisement") for i in ids], [b"\xc1"],
                               len(ids), declare=False)
            victim = next(a for a in agents if a.id in c.plan.assignments)
            time.sleep(0.2)  # the flood is under way
            lost_at = time.monotonic()
            victim.close()
            assert wait(lambda: any(t > lost_at and victim.id not in who
                                    for t, who in plans), 30), c.status()["inbound"]
            planned = next(t for t, who in plans if t > lost_at and victim.id not in who)
            sent = done.get(timeout=120)
            proc.join(30)
            with lock:  # heard before the count is read: whatever was heard was counted
                heard = list(refused)  # (the coordinator may still be refusing the flood)
            status = c.status()
            out = status["outbound"]["refusals"]
            print(f"\n{sent} made-up advertisements: {refused[0]} refusals heard "
                  f"({refused[1]} B), loss planned after {planned - lost_at:.2f} s; {out}; "
                  f"inbound {status['inbound']}")
            assert sent == len(ids)
            assert heard[0] <= sent  # at most one reply per message
            assert out["bytes_out"] <= status["inbound"]["bytes_in"] + REFUSAL_CREDIT
            assert heard[1] <= out["bytes_out"]
            del subs
            watcher.close()
        finally:
            for a in agents:
                a.close()


def tmp_config(endpoint: str):
    """A plain client's configuration file (default mode: anyone may put anything)."""
    import tempfile
    from pathlib import Path
    path = Path(tempfile.mkdtemp()) / "client.json5"
    path.write_text(f'{{mode: "client", connect: {{endpoints: ["{endpoint}"]}}, '
                    f'scouting: {{multicast: {{enabled: false}}}}}}')
    return path


@pytest.mark.slow
def test_a_stranger_answering_candidate_queries_does_not_make_two_leaders():
    """Issue 39, finding 4: a session answering every `coordinator/candidate/*` query hid
    the leader's own answer, and a second coordinator led beside it.  Every reply is now
    heard, and the one from the candidate's own session counts."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([endpoint]),
                     debounce_s=0.02) as first:
        stranger = zenoh.open(zenoh.Config.from_file(str(tmp_config(endpoint))))

        def answer(query) -> None:
            query.reply(query.key_expr, b"")

        liar = stranger.declare_queryable(K.coordinator("candidate/*"), answer)
        second = Coordinator("robotarium", TASKS, LIBRARY,
                             router_config([f"tcp/127.0.0.1:{free_port()}"], [endpoint]),
                             debounce_s=0.02).start()
        try:
            assert wait(lambda: len(second.candidates) == 2, 10), second.status()
            assert first.leading and not second.leading
            assert second.status()["role"] == "standby"
        finally:
            second.close()
            liar.undeclare()
            stranger.close()


def test_a_configured_member_s_later_advertisement_is_held_to_its_species():
    """Issue 39, finding 6: with `--species`, a `ground` member that joined with true traits
    and then advertised `aerial=1` was kept, as a variant, and planned for an aerial task.
    A change up is refused now, as a first advertisement's would be; a change down (a
    drained battery) is still a variant."""
    species = {sp.name: dict(sp.traits) for sp in FLEET.species}
    m = Membership.of(tuple(LIBRARY.traits), species=species)
    ground = species["ground"]
    m.appeared("ground-1")
    assert m.admit(Agent("ground-1", "ground", dict(ground)))
    with pytest.raises(ValueError, match="above its configured species"):
        m.admit(Agent("ground-1", "ground", {**ground, "aerial": 1.0}))
    assert "ground-1" not in m.planned().agents  # refused: planned around ...
    assert m.admit(Agent("ground-1", "ground", dict(ground)))  # ... until its traits fit
    m.appeared("ground-2")
    assert m.admit(Agent("ground-2", "ground", dict(ground)))
    drained = {t: v / 2 for t, v in ground.items()}
    assert m.admit(Agent("ground-2", "ground", drained))
    assert {"ground-1", "ground-2"} <= set(m.planned().agents)


@pytest.mark.slow
def test_a_leader_sees_another_coordinator_s_plan_within_a_round_trip():
    """Issue 39, deliverable 4: in the default mode a stranger can lead beside the real
    leader (docs/protocol.md, "One leader"); the leader sees it: a plan/1 it did not send,
    counted (`outbound.foreign_plans`) and on its timeline.  Its own plans are not counted."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([endpoint]),
                     debounce_s=0.02, settle_quiet_s=ARRIVAL_QUIET_S) as c:
        agents = start_agents(port)
        try:
            assert wait(lambda: c.plans_made >= 1 and len(c.plan.assignments) >= 10, 20)
            assert c.status()["outbound"]["foreign_plans"] == 0
            stranger = zenoh.open(zenoh.Config.from_file(str(tmp_config(endpoint))))
            stranger.put(K.plan, msgpack.packb({"schema": "plan/1", "plan": 10**6}))
            assert wait(lambda: c.status()["outbound"]["foreign_plans"] == 1, 10)
            assert any("two leaders" in text for _, text in c.events)
            stranger.close()
        finally:
            for a in agents:
                a.close()


@pytest.mark.slow
def test_an_autopilot_s_position_out_of_range_is_counted_not_shown():
    """Issue 39, finding 7: a GLOBAL_POSITION_INT with latitude 214.7° was shown on the
    map.  Positions are range-checked now, and the bad ones counted on the link."""
    from pymavlink.dialects.v20 import common as mavlink2

    from coalition_fleet.mavlink.bridge import MavlinkBridge
    from coalition_fleet.simulation.vehicle import SimulatedVehicle
    vehicle = SimulatedVehicle(0, 5, 1).start()
    bridge = MavlinkBridge(lost_after_s=3.0)
    try:
        bridge.attach("x", 5, 1, vehicle.endpoint)
        assert wait(lambda: bridge.online("x"))
        gcs = bridge.links[vehicle.endpoint].conn.port.getsockname()
        enc = mavlink2.MAVLink(None, srcSystem=5, srcComponent=1)

        def position(lat: int, lon: int, hdg: int = 65535) -> bytes:
            return enc.global_position_int_encode(0, lat, lon, 0, 10_000, 0, 0, 0,
                                                  hdg).pack(enc)
        for bad in (position(2_147_000_000, 0), position(0, -1_900_000_000),
                    position(0, 0, hdg=40_000)):
            vehicle.conn.port.sendto(bad, gcs)
        vehicle.conn.port.sendto(position(337_756_000, -843_963_000), gcs)
        assert wait(lambda: (bridge.states()["x"].get("position") or {}).get("lat") ==
                    pytest.approx(33.7756))
        assert bridge.link_stats()[vehicle.endpoint]["bad_positions"] == 3
    finally:
        bridge.close()
        vehicle.close()


def test_no_other_process_may_bind_an_autopilot_s_or_the_bridge_s_udp_port():
    """Issue 39, finding 7: a local process that bound an autopilot's port with
    SO_REUSEADDR (pymavlink sets it on every `udpin:`) took its datagrams and spoke for it.
    The simulated autopilot and the bridge's own `udpin:` sockets are bound exclusively."""
    import errno
    import socket

    from coalition_fleet.mavlink.mission import connect
    from coalition_fleet.simulation.vehicle import SimulatedVehicle
    vehicle = SimulatedVehicle(0, 5, 1).start()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    gcs = connect(f"udpin:127.0.0.1:{port}")
    try:
        for taken in (vehicle.port, port):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as thief:
                thief.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                with pytest.raises(OSError) as exc:
                    thief.bind(("127.0.0.1", taken))
                assert exc.value.errno == errno.EADDRINUSE
    finally:
        gcs.close()
        vehicle.close()


@pytest.mark.parametrize("cap", [50, pytest.param(None, marks=pytest.mark.slow)])
def test_the_recorder_never_passes_mcap_s_channel_limit_and_keeps_recording(tmp_path, cap):
    """Issue 39, finding 10: past 65,535 MCAP channels (uint16 ids; 40,000 made-up ids'
    poses make a pose and a LocationFix channel each) every new topic failed.  A file that
    is full of channels goes on in the next; every file opens in the mcap library and
    nothing is left out.  With `cap` 50 the rule is shown on the bus; at the real cap
    (None: MAX_CHANNELS) with 33,000 robots' poses, 66,000 channels (past the uint16)."""
    from mcap.reader import make_reader

    from coalition_fleet.logs.recorder import MAX_CHANNELS, Recorder
    port = free_port()
    router = zenoh.open(router_config([f"tcp/127.0.0.1:{port}"]))
    n = 130 if cap else 33_000
    rec = Recorder(router, "robotarium", tmp_path / "log.mcap",
                   max_channels=cap or MAX_CHANNELS).start()
    try:
        for i in range(n):
            aid = f"made-up-{i}"
            pose = {"schema": "pose/1", "agent": aid, "lat": 10.0, "lon": 20.0, "alt": 0.0}
            if cap:  # on the bus
                router.put(K.agent(aid, "pose"), msgpack.packb(pose))
            else:  # the writer's own path, without the bus's pace
                rec.record(K.agent(aid, "pose"), "pose/1", pose)
                rec.record_located(rec._locate(K.agent(aid, "pose"), "pose/1", pose, 1), 1)
        assert wait(lambda: sum(rec.recorded.values()) == 2 * n, 30), rec.recorded
    finally:
        rec.close()
        router.close()
    total, most = 0, 0
    for path in rec.files:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            most = max(most, len(summary.channels))
            total += sum(1 for _ in reader.iter_messages())
    print(f"\n{2 * n} messages on {2 * n} topics: {len(rec.files)} files, at most {most} "
          f"channels a file, {rec.channel_rotations} rotations for channels")
    assert total == 2 * n and most <= (cap or MAX_CHANNELS)
    assert rec.channel_rotations == len(rec.files) - 1 >= 1


@pytest.mark.slow
def test_a_standby_takes_over_while_candidate_tokens_trickle_in():
    """Issue 39, finding 4: while plausible candidate tokens, never answered, came 1.5 s
    apart, the standby never took over (20 s).  It waits for them 3 s at most now."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    meeting = zenoh.open(router_config([endpoint]))  # a router of its own: none is the bus
    first, second = (Coordinator("robotarium", TASKS, LIBRARY,
                                 router_config([f"tcp/127.0.0.1:{free_port()}"], [endpoint]),
                                 debounce_s=0.02).start() for _ in range(2))
    stranger = zenoh.open(zenoh.Config.from_file(str(tmp_config(endpoint))))
    stop, tokens = threading.Event(), []
    # it holds every verification query unanswered (in a channel it never reads), so that
    # each of its candidates lies pending for verify_s
    silent = stranger.declare_queryable(K.coordinator("candidate/*"),
                                        zenoh.handlers.FifoChannel(1024))

    def trickle() -> None:
        n = 0
        while not stop.wait(0 if n == 0 else 1.5):  # older than both, plausibly named
            name = f"{first.epoch - 10**9 - n}-{'ab' * 16}-{n}"
            tokens.append(stranger.liveliness().declare_token(K.coordinator(
                f"candidate/{name}")))
            n += 1

    dripping = threading.Thread(target=trickle)
    try:
        assert wait(lambda: len(second.candidates) == 2 and not second.leading, 10)
        dripping.start()
        assert wait(lambda: bool(second.election.pending), 10)  # the trickle is seen
        t0 = time.monotonic()
        first.close()
        assert wait(lambda: second.leading, 20), second.status()
        print(f"\ntook over after {time.monotonic() - t0:.2f} s with "
              f"{len(tokens)} candidate tokens trickling in")
        assert len(tokens) >= 2
    finally:
        stop.set()
        if dripping.is_alive():
            dripping.join()
        second.close()
        first.close()
        silent.undeclare()
        stranger.close()
        meeting.close()
