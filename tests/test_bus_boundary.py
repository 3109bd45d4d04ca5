"""The bus boundary (issue 33, item 3): one table of message types, typed records, one
inbound pipeline and one bounded inbox."""

from __future__ import annotations

import copy
import dataclasses
import json
import queue
import threading

import msgpack
import pytest
import zenoh
from coalition_agent import Assignment, FleetAgent, client_config
from coalition_agent import messages as sdk
from coalition_agent.inbox import Closed, Empty, Inbox
from coalition_agent.keys import AGENT_LEAVES, FLEET_LEAVES, Keys, message_type, shard
from support.fleet import ROOT, free_port, subscribed, wait
from support.messages import VALID

from coalition_fleet import protocol
from coalition_fleet.allocation.documents import validate
from coalition_fleet.coordinator import router_config
from coalition_fleet.logs.replay import FLEET_SIDE
from coalition_fleet.protocol import Inbound, Rejected, Rejections

KEYS = Keys("f")


def key_of(entry: sdk.MessageType, agent: str = "ground-1") -> str:
    """The key a message of this type travels on, spelt by `Keys` (not by the registry)."""
    by_scope = {"agent": lambda: KEYS.agent(agent, entry.leaf),
                "task": lambda: {"coalition": KEYS.task("move_debris"),
                                 "state": KEYS.task_state("move_debris")}[entry.leaf],
                "operator": lambda: KEYS.operator(entry.leaf),
                "fleet": lambda: {"plan": KEYS.plan, "explanation": KEYS.explanation,
                                  "tasks": KEYS.task_set, "book": KEYS.book}[entry.leaf]}
    return by_scope[entry.scope]()


def about(tag: str, agent: str = "ground-1") -> dict:
    """VALID's example of `tag`, about `agent` if it is about one."""
    msg = dict(VALID[tag])
    subject = sdk.REGISTRY[tag].subject
    if subject is not None:
        msg[subject] = agent
    return msg


# ============================================================================ the registry

def test_every_tag_has_one_entry_and_one_record_class():
    assert list(sdk.REGISTRY) == [t.tag for t in sdk.REGISTRY.values()]
    assert set(sdk.REGISTRY) == set(VALID)
    records = [t.record for t in sdk.REGISTRY.values()]
    assert len(set(records)) == len(records)
    for tag, entry in sdk.REGISTRY.items():
        assert entry.record.TAG == tag
        assert entry.record.__name__.lower() == entry.schema.replace("-", ""), tag


def test_keys_parse_what_the_registry_says():
    places = set()
    for tag, entry in sdk.REGISTRY.items():
        key = key_of(entry)
        assert message_type(key) == tag, key
        places.add((entry.scope, entry.leaf))
    assert len(places) == len(sdk.REGISTRY)  # no two types share a key
    assert AGENT_LEAVES == {t.leaf: t.tag for t in sdk.REGISTRY.values() if t.per_agent}
    assert FLEET_LEAVES == {t.leaf: t.tag for t in sdk.REGISTRY.values() if t.fleet_wide}


def test_protocol_takes_its_tables_from_the_registry():
    assert protocol.MESSAGES == {t: e.schema for t, e in sdk.REGISTRY.items()}
    assert protocol.FLEET_WIDE == {"plan/1", "explanation/1", "task_set/1", "task_book/1"}
    assert protocol.TEAM_SIZED == {"coalition/1", "task_state/1"}  # a task's whole coalition
    for tag, entry in sdk.REGISTRY.items():
        assert protocol.payload_limit(tag) == entry.limit == (
            protocol.MAX_FLEET_PAYLOAD if tag in protocol.FLEET_WIDE | protocol.TEAM_SIZED
            else protocol.MAX_PAYLOAD)
        assert protocol.SUBJECT_FIELD.get(tag) == entry.subject
    assert FLEET_SIDE == ("advertisement/1", "ack/1", "task_status/1", "presence/1",
                          "demonstration/1")  # docs/recorder.md, "Replay"


def test_records_and_subjects_agree_with_the_json_schemas():
    """Each record has the schema's properties as its fields and its required ones required;
    the subject field is a required string; the two copies of the schemas are the same."""
    for tag, entry in sdk.REGISTRY.items():
        name = f"{entry.schema}.schema.json"
        text = (ROOT / "schemas" / name).read_text()
        assert text == (ROOT / "coalition_fleet" / "schemas" / name).read_text(), name
        schema = json.loads(text)
        assert schema["properties"]["schema"]["const"] == tag
        fields = {f.name: f for f in dataclasses.fields(entry.record)}
        assert set(fields) == set(schema["properties"]) - {"schema"}, tag
        required = {n for n, f in fields.items() if not f.metadata["optional"]}
        assert required == set(schema["required"]) - {"schema"}, tag
        if entry.subject is not None:
            assert entry.subject in required
            assert schema["properties"][entry.subject]["type"] == "string"


# ============================================================================ records

def test_a_record_reads_as_the_dict_it_was_made_of():
    msg = VALID["assignment/1"]
    a = sdk.record(msg)
    assert isinstance(a, Assignment)
    assert (a.plan, a.task, a.coalition, a.relaxed) == (3, "move_debris",
                                                         ("ground-1", "ground-2"), False)
    assert a.site is None and "site" not in a and a.get("site") is None
    assert a == msg and msg == a and dict(a) == msg and {**a} == msg
    assert a["coalition"] == ["ground-1", "ground-2"] and list(a) == list(msg)
    assert len(a) == len(msg)
    with pytest.raises(KeyError):
        a["site"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.task = "other"  # type: ignore[misc]
    for change in (lambda: a.__setitem__("task", "other"), lambda: a.update(task="other"),
                   lambda: a.pop("task"), a.clear, lambda: a.setdefault("site", {})):
        with pytest.raises(TypeError, match="read-only"):
            change()
    mine = a.to_message()
    mine["task"] = "other"
    assert a.task == a["task"] == "move_debris" and type(mine) is dict
    # what took the dicts takes the records (for the release they are deprecated in)
    assert protocol.encode(a) == protocol.encode(msg) == msgpack.packb(a, use_bin_type=True)
    assert json.dumps(a) == json.dumps(msg)
    validate(a, "assignment")
    again = copy.deepcopy(a)
    assert type(again) is Assignment and again == a and again.coalition == a.coalition


def test_a_record_made_by_hand_is_its_message():
    a = Assignment(plan=4, agent="ground-1", task=None, coalition=["ground-1"])
    assert a.coalition == ("ground-1",)
    assert a.to_message() == {"schema": "assignment/1", "plan": 4, "agent": "ground-1",
                              "task": None, "coalition": ["ground-1"]}
    assert protocol.decode(protocol.encode(a), "assignment/1") == a
    with pytest.raises(ValueError, match="plan is a bool"):
        Assignment(plan=True, agent="ground-1", task=None)


def test_the_sdk_s_light_checks_refuse_wrong_types():
    for msg, why in (({**VALID["pose/1"], "lat": "north"}, "lat is a str"),
                     ({k: v for k, v in VALID["ack/1"].items() if k != "state"},
                      "state is missing"),
                     ({**VALID["refusal/1"], "schema": "ack/1"}, "not a refusal/1")):
        with pytest.raises(ValueError, match=why):
            sdk.Refusal.from_message(msg) if why.startswith("not") else sdk.record(msg)
    with pytest.raises(ValueError, match="unknown message schema"):
        sdk.record({"schema": "nothing/1"})


# ============================================================================ Inbound

def test_a_valid_message_of_each_type_gives_its_record():
    inbound = Inbound(KEYS)
    for tag, entry in sdk.REGISTRY.items():
        if entry.sender == "liveliness":
            continue  # presence is never put (below)
        got = inbound.accept(key_of(entry), msgpack.packb(about(tag)))
        assert isinstance(got, entry.record), (tag, got)
        assert got == about(tag)
    assert inbound.rejections.total == 0


@pytest.mark.parametrize("case", ["oversize", "oversize plan", "unknown key", "other fleet",
                                  "wrong shard", "undecodable", "schema-invalid",
                                  "wrong subject", "put on liveliness"])
def test_each_rejection_is_counted_in_its_class(case):
    advert = KEYS.agent("ground-1", "advertisement")
    good = msgpack.packb(about("advertisement/1"))
    key, payload, kind, tag = {
        # garbage over the limit: refused for its size, unread (not as "not msgpack")
        "oversize": (advert, b"\xc1" * (protocol.MAX_PAYLOAD + 1), "payload of",
                     "advertisement/1"),
        "oversize plan": (KEYS.plan, b"\xc1" * (protocol.MAX_FLEET_PAYLOAD + 1), "payload of",
                          "plan/1"),
        "unknown key": (f"{KEYS.base}/agent/20/ground-1/nothing", good,
                        "no message type on key", None),
        "other fleet": (Keys("g").agent("ground-1", "advertisement"), good,
                        "no message type on key", None),
        "wrong shard": (advert.replace(f"/{shard('ground-1')}/", "/21/"), good,
                        "wrong shard", None),
        "undecodable": (advert, b"\xc1 not msgpack", "not msgpack", "advertisement/1"),
        "schema-invalid": (advert, msgpack.packb({**about("advertisement/1"), "traits": 5}),
                           "advertisement", "advertisement/1"),
        "wrong subject": (advert, msgpack.packb(about("advertisement/1", "ghost")),
                          "another agent than the key names", "advertisement/1"),
        "put on liveliness": (KEYS.agent("ground-1", "alive"), msgpack.packb(
            VALID["presence/1"]), "a put on a liveliness key", "presence/1"),
    }[case]
    lock = threading.Lock()
    inbound = Inbound(KEYS, Rejections(), lock=lock)
    got = inbound.accept(key, payload)
    assert isinstance(got, Rejected), got
    assert "\n" not in got.reason and got.key == key and got.tag == tag
    assert inbound.rejections.counts == {kind: 1}, (inbound.rejections.counts, got.reason)
    assert inbound.rejections.recent == [f"{key}: {got.reason}"]
    if case == "wrong subject":
        assert "names 'ghost', not its key's agent 'ground-1'" in got.reason
        assert got.agent == "ground-1"
    assert not lock.locked()


def test_route_reads_the_key_alone():
    inbound = Inbound(KEYS)
    assert inbound.route(KEYS.agent("ground-1", "status")) == (
        sdk.REGISTRY["task_status/1"], "ground-1")
    assert inbound.route(KEYS.plan) == (sdk.REGISTRY["plan/1"], None)
    assert inbound.rejections.total == 0
    wrong = KEYS.agent("ground-1", "status").replace(f"/{shard('ground-1')}/", "/00/")
    assert isinstance(inbound.route(wrong), Rejected)
    assert inbound.rejections.counts == {"wrong shard": 1}


def test_a_fleet_wide_message_may_be_larger_than_an_agent_s():
    plan = {**VALID["plan/1"], "assignments": {f"r{i:05d}": "move_debris"
                                               for i in range(6000)}}
    payload = msgpack.packb(plan)
    assert protocol.MAX_PAYLOAD < len(payload) < protocol.MAX_FLEET_PAYLOAD
    assert isinstance(Inbound(KEYS).accept(KEYS.plan, payload), sdk.Plan)


# ============================================================================ the inbox

def test_a_full_inbox_drops_and_counts_and_keeps_what_it_holds():
    box = Inbox(3)
    assert [box.put(i) for i in range(5)] == [True, True, True, False, False]
    assert box.dropped == 2 and len(box) == 3
    assert [box.get(timeout=0) for _ in range(3)] == [0, 1, 2]
    with pytest.raises(Empty):
        box.get(timeout=0)
    assert box.put(3) and box.dropped == 2
    box.close()
    assert not box.put(4) and box.dropped == 2  # closed: refused, nobody is listening
    assert box.get() == 3  # what came before close() is still delivered
    with pytest.raises(Closed):
        box.get()
    with pytest.raises(ValueError):
        Inbox(0)


def test_a_waiting_consumer_wakes_for_an_item_and_for_close():
    box = Inbox(10)
    got: list = []
    done = threading.Event()

    def consume():
        try:
            while True:
                got.append(box.get())
        except Closed:
            done.set()

    t = threading.Thread(target=consume)
    t.start()
    box.put("a")
    assert wait(lambda: got == ["a"])
    box.close()
    assert done.wait(10)
    t.join(10)


# ============================================================================ the SDK, live

@pytest.fixture
def router():
    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(router_config([ep])) as r:
        yield ep, r


def test_the_sdk_hands_records_and_counts_what_its_full_inbox_dropped(router):
    """A robot's callback that blocks fills the agent's inbox: later assignments are dropped
    and counted (`dropped`), the queued ones still come in order, as records."""
    ep, _ = router
    keys = Keys("robotarium")
    entered, release = threading.Event(), threading.Event()
    heard: queue.Queue = queue.Queue()

    def on_assignment(a):
        heard.put(a)
        entered.set()
        release.wait(30)

    robot = FleetAgent("robotarium", "ground-1", "ground", {"payload_lb": 10.0},
                       connect=[ep], advertise_every_s=0, on_assignment=on_assignment,
                       inbox_size=2)
    with zenoh.open(client_config([ep])) as s, robot:
        key = keys.agent("ground-1", "assignment")
        assert subscribed(s, key)

        def put(plan):
            s.put(key, msgpack.packb(Assignment(plan=plan, agent="ground-1", task="t",
                                                epoch=1).to_message()),
                  congestion_control=zenoh.CongestionControl.BLOCK)
        put(1)
        assert entered.wait(30)  # its thread is in the callback: the inbox fills from now
        for plan in range(2, 7):
            put(plan)
        assert wait(lambda: robot.dropped == 3), robot.dropped
        release.set()
        plans = [heard.get(timeout=30) for _ in range(3)]
        assert all(isinstance(a, Assignment) for a in plans)
        assert [a.plan for a in plans] == [a["plan"] for a in plans] == [1, 2, 3]
        assert robot.assignment is plans[-1]


def test_the_recorder_counts_puts_outside_the_layout(router, tmp_path):
    """The recorder takes its input through Inbound: a put on a wrong shard or on a key of
    no message type is counted (it was ignored before), and a good one is written."""
    from coalition_fleet.logs import reading
    from coalition_fleet.logs.recorder import Recorder

    ep, _ = router
    keys = Keys("robotarium")
    with zenoh.open(client_config([ep])) as s:
        rec = Recorder(s, "robotarium", tmp_path / "log.mcap").start()
        try:
            good = keys.agent("ground-1", "pose")
            assert subscribed(s, good)
            wrong = good.replace(f"/{shard('ground-1')}/", "/00/")
            s.put(wrong, msgpack.packb(about("pose/1")))
            s.put(f"{keys.base}/nothing", b"")
            s.put(good, msgpack.packb(about("pose/1")))
            assert wait(lambda: rec.recorded.get("pose/1") == 1), rec.rejections.recent
            assert rec.rejections.counts == {"wrong shard": 1, "no message type on key": 1}
            assert rec.overflowed == 0
        finally:
            rec.close()
    assert [m.topic for m in reading.read(tmp_path / "log.mcap")
            if m.message_type == "pose/1"] == [good]
