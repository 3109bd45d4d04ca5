"""Property-based fuzzing of every input the fleet takes from outside (issue 8, bad input):
bus messages, documents (problem, demonstrations, strategies), FLEET/TASKS TOML, MCAP logs and
MAVLink from vehicles.  The property everywhere: no crash and no hang; either a result that is
sound, or a rejection as one clear line (a ValueError); and nothing lost (what survives a
round trip or a salvage is what went in)."""

from __future__ import annotations

import copy
import json
import logging
import math
import socket
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from coalition_agent.keys import NAME, Keys
from hypothesis import HealthCheck, Phase, assume, given, settings
from hypothesis import strategies as st
from mcap.writer import CompressionType
from support.fuzz import (
    JSON_VALUES,
    ODD_NUMBERS,
    ODD_TEXT,
    SCALARS,
    TOUCHES,
    byte_edits,
    mutate,
    nested,
    outcome,
    random_frames,
    time_limit,
    toml_document,
    write_log,
)
from support.messages import VALID

from coalition_fleet import fleets, protocol
from coalition_fleet.allocation import documents
from coalition_fleet.coordinator.membership import MAX_TRAIT, Agent, Registry
from coalition_fleet.logs import reading as logs
from coalition_fleet.mavlink.bridge import MavlinkBridge
from coalition_fleet.mavlink.mission import (
    ENDPOINT,
    GCS_COMPONENT,
    GCS_SYSTEM,
    MISSION,
    TUNNEL,
    check_endpoint,
    connect,
    mav,
    mavutil,
    mission_for,
    result_name,
    upload,
    whole_datagrams,
)
from coalition_fleet.simulation.vehicle import SimulatedVehicle

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "coalition_fleet" / "paper" / "scenarios"
PURE = settings(max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
FEW = settings(PURE, max_examples=80)
NO_SHRINK = [Phase.explicit, Phase.reuse, Phase.generate]  # a network example takes seconds
NETWORK = settings(max_examples=150, deadline=None, phases=NO_SHRINK,
                   suppress_health_check=list(HealthCheck))

# ============================================================================ bus messages

TAGS = sorted(protocol.MESSAGES)
MSGPACK_SCALARS = st.one_of(SCALARS.filter(lambda v: not (isinstance(v, int) and not
                                                          -2**63 <= v < 2**64)),
                            st.binary(max_size=16),
                            st.builds(msgpack.ExtType, st.integers(0, 127),
                                      st.binary(max_size=8)))
MSGPACK_KEYS = st.one_of(st.text(max_size=8), ODD_TEXT, st.binary(max_size=4),
                         st.integers(-5, 5), st.none(), st.booleans())
MSGPACK_VALUES = st.recursive(
    MSGPACK_SCALARS, lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(MSGPACK_KEYS, inner, max_size=4), max_leaves=12)


def test_every_message_type_has_a_valid_example():
    assert set(VALID) == set(protocol.MESSAGES)
    for tag, msg in VALID.items():
        assert protocol.decode(protocol.encode(msg), tag) == msg


def decoded(payload: bytes, expect: str):
    """decode() under the property: a validated message or a one-line rejection, which the
    coordinator's rejection table can count."""
    with time_limit(10):
        msg, reason = outcome(protocol.decode, payload, expect)
    if reason is None:
        assert isinstance(msg, dict) and msg["schema"] == expect
        documents.validate(msg, protocol.MESSAGES[expect])  # what passed is valid
        for name in [msg.get(k) for k in ("id", "agent", "species") if k in msg] + \
                msg.get("coalition", []) + msg.get("members", []) + msg.get("idle", []):
            if expect != "demonstration/1":  # its species are objects, names unconstrained
                assert NAME.fullmatch(name), f"{name!r} passed as a name"  # key segments
        assert msgpack.unpackb(protocol.encode(msg), strict_map_key=True) == msg  # lossless
    else:
        table = protocol.Rejections()
        table.add(Keys("fleet").agent("x", "ack"), reason)
        assert table.total == 1 and len(next(iter(table.counts))) <= 40
    return msg, reason


@PURE
@given(payload=st.binary(max_size=512), expect=st.sampled_from(TAGS))
def test_arbitrary_bytes_are_rejected_in_one_line(payload, expect):
    decoded(payload, expect)


@PURE
@given(tag=st.sampled_from(TAGS), cut=st.integers(0, 400), flip=st.integers(0, 400),
       mask=st.integers(0, 255))
def test_damaged_valid_payloads(tag, cut, flip, mask):
    payload = bytearray(protocol.encode(VALID[tag]))
    if flip < len(payload):
        payload[flip] ^= mask
    decoded(bytes(payload[:cut] if cut < len(payload) else payload), tag)


def packable(msg) -> bytes:
    try:
        return msgpack.packb(msg, use_bin_type=True)
    except (ValueError, TypeError, OverflowError):
        assume(False)  # not representable in msgpack at all


@pytest.mark.slow
@PURE
@given(tag=st.sampled_from(TAGS), expect=st.sampled_from(TAGS), data=st.data())
def test_random_structures_with_a_schema_tag(tag, expect, data):
    # the type's own fields, each kept, left out or given a random value; random others
    msg = data.draw(st.dictionaries(MSGPACK_KEYS, MSGPACK_VALUES, max_size=4), label="extra")
    for name, value in VALID[tag].items():
        how = data.draw(st.sampled_from(["keep", "omit", "random"]), label=name)
        if how == "keep":
            msg[name] = value
        elif how == "random":
            msg[name] = data.draw(MSGPACK_VALUES, label=name)
    msg["schema"] = tag
    decoded(packable(msg), expect)


@PURE
@given(tag=st.sampled_from(TAGS), data=st.data())
def test_mutated_valid_messages(tag, data):
    msg = mutate(data, VALID[tag], values=MSGPACK_VALUES)
    got, reason = decoded(packable(msg), tag)
    if reason is None:
        assert got == msg


NAME_FIELDS = [(tag, f) for tag in TAGS for f in ("id", "agent", "species")
               if f in VALID[tag] and tag != "demonstration/1"]
GOOD_NAMES = st.from_regex(r"[A-Za-z0-9_.:-]{1,64}", fullmatch=True)


@PURE
@given(where=st.sampled_from(NAME_FIELDS),
       name=st.one_of(GOOD_NAMES, st.text(max_size=70),
                      st.tuples(GOOD_NAMES, TOUCHES, st.booleans()).map(
                          lambda t: t[0] + t[1] if t[2] else t[1] + t[0])))
def test_names_are_exactly_key_segments(where, name):
    """Agent ids and species names become key segments: exactly NAME, nothing around it."""
    tag, field = where
    _, reason = decoded(msgpack.packb({**VALID[tag], field: name}), tag)
    assert (reason is None) == bool(NAME.fullmatch(name)), (name, reason)


@FEW
@given(tag=st.sampled_from(TAGS), depth=st.integers(1, 3000), as_map=st.booleans(),
       field=st.sampled_from(["traits", "tasks", "assignments", "detail", "x"]))
def test_deep_nesting(tag, depth, as_map, field):
    # built by hand: msgpack's own packer refuses to nest this deep
    head = msgpack.packb({"schema": tag, field: None})[:-1]  # without the last value (nil)
    level = b"\x81\xa1a" if as_map else b"\x91"
    decoded(head + level * depth + b"\xc0", tag)


@pytest.mark.parametrize("tag", TAGS)
def test_oversized_and_foreign_payloads(tag):
    _, reason = decoded(b"\x90" * (protocol.payload_limit(tag) + 1), tag)
    assert "exceeds" in reason
    other = next(t for t in TAGS if t != tag)
    _, reason = decoded(protocol.encode(VALID[other]), tag)
    assert "expected schema" in reason


# ---------------------------------------------------------------------------- registry

TRAIT_VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(),
                         ODD_NUMBERS, st.booleans(), st.none(), st.text(max_size=3),
                         st.floats(0, 20), st.sampled_from([0.0, 1.0, 2.0, MAX_TRAIT]))
TRAITS = ("payload", "coverage", "speed")
AGENTS = st.builds(Agent, id=st.sampled_from(["a-1", "a-2", "b-1", "c-1"]),
                   species=st.sampled_from(["ground", "aerial", "x"]),
                   traits=st.dictionaries(st.sampled_from(TRAITS + ("extra",)), TRAIT_VALUES,
                                          max_size=5))


@PURE
@given(grouping=st.sampled_from(["species", "traits"]),
       steps=st.lists(st.tuples(st.booleans(), AGENTS), min_size=1, max_size=12))
@pytest.mark.slow
def test_registry_takes_any_advertisement_or_refuses_it_in_one_line(grouping, steps):
    reg = Registry(TRAITS, grouping)
    for join, agent in steps:
        if not join:
            reg.remove(agent.id)
            continue
        before = (dict(reg.agents), copy.deepcopy(reg.reference))
        _, reason = outcome(reg.check, agent)
        changed, reason2 = outcome(reg.upsert, agent)
        assert (reason is None) == (reason2 is None)
        if reason2 is not None:  # refused: nothing about the team changed
            assert (reg.agents, reg.reference) == before
        else:
            assert isinstance(changed, bool) and reg.agents[agent.id] is agent
    team, members = reg.team()
    assert sorted(a for ids in members.values() for a in ids) == sorted(reg.agents)
    assert np.isfinite(team.Q).all() and (team.Q >= 0).all() and (team.Q <= MAX_TRAIT).all()
    assert team.N.sum() == len(reg.agents)


# ============================================================================ documents

PROBLEM = json.loads((ROOT / "examples" / "robotarium.json").read_text())
DEMOS = json.loads((ROOT / "examples" / "robotarium-demos.json").read_text())
STRATEGIES = documents.library_document(documents.parse_problem(PROBLEM)[1]) | {
    "learning": {"linkage": "ward"}}
STRATEGIES["tasks"][0]["support"] = [3, 4]
STRATEGIES["tasks"][0]["spread"] = [[0.1] * 5, [0.2] * 5]


def sound_team(team):
    assert team.Q.shape == (len(team.species), len(team.traits))
    assert np.isfinite(team.Q).all() and (team.Q >= 0).all() and (team.N >= 0).all()
    assert len(set(team.species)) == len(team.species)


def sound_library(lib):
    assert len(set(lib.task_names)) == len(lib.task_names)
    for t in lib.tasks:
        Y = t.requirements
        assert Y.ndim == 2 and Y.shape[1] == len(lib.traits) and Y.shape[0] >= 1
        assert np.isfinite(Y).all() and (Y >= 0).all()
        assert not t.support or len(t.support) == Y.shape[0]


def parsed(kind: str, doc):
    with time_limit(20):
        if kind == "problem":
            out, reason = outcome(documents.parse_problem, doc)
            if out is not None:
                team, lib, mode, limit = out
                sound_team(team)
                sound_library(lib)
                assert team.traits == lib.traits and mode in ("auto", "strict", "relaxed")
                assert math.isfinite(limit) and limit > 0
        elif kind == "strategies":
            out, reason = outcome(documents.parse_strategies, doc)
            if out is not None:
                sound_library(out)
                # nothing lost: writing the library back gives a document that reads the same
                again = documents.parse_strategies(documents.library_document(out))
                assert again.task_names == out.task_names
        else:
            out, reason = outcome(documents.parse_demonstrations, doc)
            if out is not None:
                traits, tasks, demos = out
                assert len(demos) == len(doc["demonstrations"])
                for d in demos:
                    sound_team(d.team)
                    assert (d.X >= 0).all() and (d.X.sum(axis=0, dtype=object) <= d.team.N).all()
    return out, reason


KINDS = {"problem": PROBLEM, "strategies": STRATEGIES, "demonstrations": DEMOS}


def test_the_shipped_documents_parse():
    for kind, doc in KINDS.items():
        assert parsed(kind, doc)[1] is None


@pytest.mark.slow
@PURE
@given(kind=st.sampled_from(sorted(KINDS)), doc=JSON_VALUES)
def test_random_documents(kind, doc):
    parsed(kind, doc)


@pytest.mark.slow
@settings(PURE, max_examples=500)
@given(kind=st.sampled_from(sorted(KINDS)), data=st.data())
def test_mutated_shipped_documents(kind, data):
    parsed(kind, mutate(data, KINDS[kind]))


@FEW
@given(kind=st.sampled_from(sorted(KINDS)), depth=st.integers(1, 5000), as_dict=st.booleans(),
       where=st.sampled_from(["traits", "tasks", "species", "extra"]))
@pytest.mark.slow
def test_deeply_nested_documents(kind, depth, as_dict, where):
    doc = copy.deepcopy(KINDS[kind])
    doc[where] = nested(depth, 1.0, as_dict)
    parsed(kind, doc)


@FEW
@given(content=st.one_of(st.binary(max_size=300), st.text(max_size=300).map(str.encode),
                         st.builds(lambda d, o: (o * d).encode(), st.integers(1, 200_000),
                                   st.sampled_from(["[", "{\"a\":", "-", "1"])),
                         JSON_VALUES.map(lambda v: json.dumps(v).encode())),
       kind=st.sampled_from(sorted(KINDS)))
def test_document_files(tmp_path_factory, content, kind):
    path = tmp_path_factory.mktemp("doc") / "doc.json"
    path.write_bytes(content)
    with time_limit(20):
        doc, reason = outcome(documents.load_json, path)
    if reason is not None:
        assert str(path) in reason
    else:
        parsed(kind, doc)


# ============================================================================ TOML files

FLEET_TOML = (SCENARIOS / "robotarium-fleet.toml").read_text()
TASKS_TOML = (SCENARIOS / "robotarium-tasks.toml").read_text()


def read_toml(tmp_path_factory, what: str, text: str):
    path = tmp_path_factory.mktemp("toml") / f"{what}.toml"
    path.write_bytes(text.encode("utf-8", "surrogatepass"))
    with time_limit(20):
        out, reason = outcome(fleets.read_fleet if what == "fleet" else fleets.read_tasks, path)
    if out is not None and what == "fleet":
        assert out.species and len({s.name for s in out.species}) == len(out.species)
        for s in out.species:
            assert isinstance(s.count, int) and s.count >= 0 and s.traits
            assert all(isinstance(v, float) and math.isfinite(v) and v >= 0
                       for v in s.traits.values())
        assert len(out.agents()) == sum(s.count for s in out.species)
    elif out is not None:
        assert out and len({t.name for t in out}) == len(out)
        for t in out:
            assert all(isinstance(v, float) and math.isfinite(v) for v in t.location.values())
            mission_for(t.location)
    return out, reason


def test_the_shipped_toml_files_read(tmp_path_factory):
    assert read_toml(tmp_path_factory, "fleet", FLEET_TOML)[1] is None
    assert read_toml(tmp_path_factory, "tasks", TASKS_TOML)[1] is None


@PURE
@given(what=st.sampled_from(["fleet", "tasks"]),
       text=st.one_of(st.text(max_size=200),
                      st.builds(lambda d: "a = " + "[" * d, st.integers(1, 50_000)),
                      st.builds(lambda d: "a = " + "{b=" * d, st.integers(1, 50_000))))
def test_random_toml_text(tmp_path_factory, what, text):
    read_toml(tmp_path_factory, what, text)


@PURE
@given(what=st.sampled_from(["fleet", "tasks"]), data=st.data())
def test_textually_damaged_toml(tmp_path_factory, what, data):
    text = FLEET_TOML if what == "fleet" else TASKS_TOML
    for _ in range(data.draw(st.integers(1, 3))):
        at = data.draw(st.integers(0, len(text)))
        cut = data.draw(st.integers(0, 10))
        text = text[:at] + data.draw(st.text(max_size=6) | ODD_TEXT.filter(lambda s:
                                                                           len(s) < 100)) \
            + text[at + cut:]
    read_toml(tmp_path_factory, what, text)


@pytest.mark.slow
@settings(PURE, max_examples=400)
@given(what=st.sampled_from(["fleet", "tasks"]), data=st.data())
def test_structurally_mutated_toml(tmp_path_factory, what, data):
    import tomllib
    doc = tomllib.loads(FLEET_TOML if what == "fleet" else TASKS_TOML)
    doc = mutate(data, doc)
    read_toml(tmp_path_factory, what, toml_document(doc))


# ============================================================================ MCAP logs

SHIPPED_LOG = SCENARIOS / "robotarium-demos.mcap"


EXECUTED = [
    logs.LogMessage("coalition/robotarium/plan", "plan/1", 1765000100000000000, {
        "schema": "plan/1", "plan": 4, "status": "optimal", "relaxed": False, "objective": 0.0,
        "assignments": {"aerial-1": "search_urban", "ground-1": "move_debris"}, "idle": [],
        "coalitions": [{"task": "search_urban", "counts": {"aerial": 1}},
                       {"task": "move_debris", "counts": {"ground": 1}}],
        "team": {"aerial": 1, "ground": 1},
        "team_traits": {"aerial": [2.0, 0.0, 10.0, 0.0, 1.0], "ground": [2.0, 1.0, 10.0, 0.0,
                                                                        0.0]},
        "traits": ["coverage_m2", "ground", "payload_lb", "miniature", "aerial"]}),
    logs.LogMessage(Keys("robotarium").agent("aerial-1", "status"), "task_status/1",
                    1765000101000000000, {"schema": "task_status/1", "agent": "aerial-1",
                                          "task": "search_urban", "state": "completed"}),
]


class BaseLogs(tuple):
    def __repr__(self) -> str:
        return "BaseLogs(...)"


@pytest.fixture(scope="module")
def base_logs(tmp_path_factory):
    """The shipped log (zstd chunks) and the same messages uncompressed, chunked and not."""
    d = tmp_path_factory.mktemp("logs")
    info = logs.LogInfo(str(SHIPPED_LOG))
    messages = list(logs.read(SHIPPED_LOG, info))
    out = {"zstd": (SHIPPED_LOG.read_bytes(), None)}
    for name, chunked in (("chunks", True), ("plain", False)):
        p = d / f"{name}.mcap"
        ends = write_log(p, messages, info.metadata, chunked=chunked,
                         compression=CompressionType.NONE)
        out[name] = (p.read_bytes(), None if chunked else ends)
    p = d / "executed.mcap"  # a run: a plan, then a task reported completed
    ends = write_log(p, messages[:2] + EXECUTED, {}, chunked=False,
                     compression=CompressionType.NONE)
    out["executed"] = (p.read_bytes(), ends)
    return BaseLogs((messages, out))


def same(a: list[logs.LogMessage], b: list[logs.LogMessage]) -> bool:
    return [(m.topic, m.message_type, m.log_time_ns, m.data) for m in a] == \
        [(m.topic, m.message_type, m.log_time_ns, m.data) for m in b]


def test_the_base_logs_read_in_full(base_logs, tmp_path):
    messages, variants = base_logs
    assert len(messages) == 24
    for name, (blob, _) in variants.items():
        p = tmp_path / f"{name}.mcap"
        p.write_bytes(blob)
        expected = messages[:2] + EXECUTED if name == "executed" else messages
        assert same(list(logs.read(p)), expected) and logs.info(p).complete
    doc = logs.demonstrations_document([tmp_path / "executed.mcap"], executed_plans=True)
    assert doc["demonstrations"][-1]["assignment"] == {"search_urban": {"aerial": 1}}


def salvage(path: Path, out: Path):
    """Every reader on one (possibly broken) log, under the property; the messages read."""
    with time_limit(20):
        got, reason = outcome(lambda: list(logs.read(path)))
        info, reason_i = outcome(logs.info, path)
        assert (reason is None) == (reason_i is None)
        if got is not None:
            assert info.messages == len(got) and sum(info.channels.values()) == len(got)
        rec, reason_r = outcome(logs.recover, path, out)
        assert (reason is None) == (reason_r is None)
        if rec is not None:  # nothing lost: the salvaged file holds exactly what was readable
            assert rec.messages == len(got)
            again = logs.info(out)
            assert again.complete and again.messages == len(got)
            assert same(list(logs.read(out)), got) and again.metadata == rec.metadata
        for executed in (False, True):
            doc, _ = outcome(logs.demonstrations_document, [path], executed_plans=executed)
            if doc is not None:
                parsed("demonstrations", doc)
    return got


@pytest.mark.slow
@settings(PURE, max_examples=500)
@given(variant=st.sampled_from(["zstd", "chunks", "plain", "executed"]), data=st.data())
def test_damaged_logs(base_logs, tmp_path_factory, variant, data):
    messages, variants = base_logs
    blob = byte_edits(data, variants[variant][0])
    d = tmp_path_factory.mktemp("log")
    (d / "in.mcap").write_bytes(blob)
    salvage(d / "in.mcap", d / "out.mcap")


@pytest.mark.slow
@settings(PURE, max_examples=200)
@given(variant=st.sampled_from(["zstd", "chunks", "plain", "executed"]), cut=st.integers(0, 10_000))
def test_truncated_logs_keep_every_whole_message(base_logs, tmp_path_factory, variant, cut):
    """A recorder killed mid-write: every message written before the cut is still read."""
    messages, variants = base_logs
    blob, ends = variants[variant]
    cut = min(cut, len(blob))
    d = tmp_path_factory.mktemp("log")
    (d / "in.mcap").write_bytes(blob[:cut])
    got = salvage(d / "in.mcap", d / "out.mcap")
    expected = messages[:2] + EXECUTED if variant == "executed" else messages
    if got is not None:
        assert same(got, expected[:len(got)])  # in order, none altered
    if ends is not None:  # unchunked: each message stands alone
        whole = sum(e <= cut for e in ends)
        assert len(got or []) == whole, f"{whole} whole messages before byte {cut}"


def as_json(messages) -> list:
    """Messages comparable whatever their data (NaN is not equal to itself)."""
    return [(m.topic, m.message_type, m.log_time_ns, json.dumps(m.data)) for m in messages]


CHANNELS = st.lists(st.tuples(st.sampled_from(["t/a", "t/b", "coalition/x/plan"]),
                              st.booleans(),  # with a schema, or schemaless (id 0)
                              st.sampled_from(TAGS + [None])),  # message_type metadata
                    min_size=1, max_size=4)


@FEW
@given(channels=CHANNELS, data=st.data(), chunked=st.booleans(),
       compression=st.sampled_from([CompressionType.NONE, CompressionType.ZSTD,
                                    CompressionType.LZ4]),
       metadata=st.dictionaries(st.text(max_size=5), st.dictionaries(
           st.text(max_size=5), st.text(max_size=5), max_size=2), max_size=2))
def test_odd_but_valid_logs_are_read_and_salvaged_whole(tmp_path_factory, channels, data,
                                                        chunked, compression, metadata):
    """Channels sharing a topic, channels without a schema, any JSON: nothing is lost."""
    from mcap.writer import Writer
    d = tmp_path_factory.mktemp("odd")
    written = []
    with open(d / "in.mcap", "wb") as f:
        w = Writer(f, compression=compression, use_chunking=chunked)
        w.start(profile="", library="fuzz")
        ids = []
        for topic, with_schema, tag in channels:
            sid = w.register_schema(tag or "x", "jsonschema", b"{}") if with_schema else 0
            ids.append((w.register_channel(topic, "json", sid, {"message_type": tag} if tag
                                           else {}), topic, tag or ("x" if with_schema else "")))
        for _ in range(data.draw(st.integers(0, 8), label="messages")):
            cid, topic, mtype = data.draw(st.sampled_from(ids), label="channel")
            value = data.draw(JSON_VALUES, label="data")
            t = data.draw(st.integers(0, 2**64 - 1), label="time")
            w.add_message(cid, t, json.dumps(value).encode(), t)
            written.append(logs.LogMessage(topic, mtype, t, value))
        for name, meta in metadata.items():
            w.add_metadata(name, meta)
        w.finish()
    with time_limit(20):
        got = list(logs.read(d / "in.mcap"))
        assert as_json(got) == as_json(written)
        info = logs.info(d / "in.mcap")
        assert info.complete and info.messages == len(written) and info.metadata == metadata
        rec = logs.recover(d / "in.mcap", d / "out.mcap")
        assert rec.messages == len(written)
        assert as_json(logs.read(d / "out.mcap")) == as_json(written)
        assert logs.info(d / "out.mcap").metadata == metadata
        for executed in (False, True):
            doc, _ = outcome(logs.demonstrations_document, [d / "in.mcap"],
                             executed_plans=executed)
            if doc is not None:
                parsed("demonstrations", doc)


# ============================================================================ regressions
# each once a crash, a hang, a reason of many lines or kilobytes, or bad input let through


def _toml(tmp: Path, text: str) -> Path:
    (tmp / "f.toml").write_text(text)
    return tmp / "f.toml"


def _json(tmp: Path, text: str) -> Path:
    (tmp / "f.json").write_text(text)
    return tmp / "f.json"


def _demo_log(tmp: Path) -> Path:
    bad = {k: v for k, v in VALID["demonstration/1"].items() if k != "traits"}
    write_log(tmp / "d.mcap", [logs.LogMessage("k", "demonstration/1", 1, bad)], {},
              chunked=True, compression=CompressionType.NONE)
    return tmp / "d.mcap"


def _over(n: int) -> dict:
    return {"traits": ["a"], "tasks": ["t", "u"], "demonstrations": [{
        "species": [{"name": "g", "count": 5, "traits": [1.0]}],
        "assignment": {"t": {"g": n}, "u": {"g": n}}}]}


REGRESSIONS = {
    "huge integer trait": (lambda t: Registry(("a",)).upsert(Agent("x", "g", {"a": 10**400})),
                           "outside"),
    "key with a line break": (lambda t: documents.validate({"a\nb": float("nan")}, "problem"),
                              "'a\\nb'"),
    "kilobyte schema tag": (lambda t: protocol.decode(msgpack.packb(
        {**VALID["ack/1"], "schema": "x" * 60000}), "ack/1"), "…"),
    "unhashable schema tag": (lambda t: protocol.encode({"schema": ["ack/1"]}), "unknown"),
    "kilobytes quoted": (lambda t: protocol.decode(msgpack.packb(
        {**VALID["ack/1"], "state": "x" * 60000}), "ack/1"), "…"),
    "deep JSON file": (lambda t: documents.load_json(_json(t, "[" * 5000)), "nested too deeply"),
    "5000-digit number": (lambda t: documents.load_json(_json(t, "1" * 5000)), "f.json"),
    "count beyond 64 bits": (lambda t: documents.parse_problem(
        {**PROBLEM, "species": [{"name": "g", "count": 10**30, "traits": [1.0] * 5}]}),
        "beyond 64 bits"),
    "time limit beyond a float": (lambda t: documents.parse_problem(
        {**PROBLEM, "time_limit_s": 10**400}), "beyond 64 bits"),
    "over-assignment wrapping around": (lambda t: documents.parse_demonstrations(
        _over(2**62)), "assigns 9223372036854775808"),
    "deep TOML": (lambda t: fleets.read_fleet(_toml(t, "a = " + "[" * 5000)), "too deeply"),
    "huge TOML integer": (lambda t: fleets.read_fleet(_toml(t, FLEET_TOML.replace(
        "count = 5", "count = 5\nx = 1").replace("ground = 1.0", "ground = 1" + "0" * 400))),
        "finite number"),
    "TOML key with a line break": (lambda t: fleets.read_tasks(_toml(
        t, '[[task]]\nname = "t"\nlocation = { "a\\nb" = "x" }\n')), "'a\\nb'"),
    "kilobyte fleet name": (lambda t: fleets.read_fleet(_toml(t, f'fleet = "{"x" * 5000}"')),
                            "…"),
    "fleet name with a line break": (lambda t: fleets.read_fleet(_toml(
        t, FLEET_TOML.replace('"robotarium"', '"robotarium\\n"'))), "must be 1-64"),
    "agent id with a line break": (lambda t: protocol.decode(msgpack.packb(
        {**VALID["presence/1"], "agent": "ground-1\n"}), "presence/1"), "does not match"),
    "endpoint with a line break": (lambda t: check_endpoint("udpout:127.0.0.1:14550\n"),
                                   "is not"),
    "endpoint with other digits": (lambda t: check_endpoint("udpout:127.0.0.1:١٤٥٥٠"), "is not"),
    "logged demonstration without traits": (lambda t: logs.demonstrations_document(
        [_demo_log(t)]), "not valid"),
}


@pytest.mark.parametrize("case", sorted(REGRESSIONS))
def test_found_by_fuzzing(tmp_path, case):
    call, words = REGRESSIONS[case]
    with time_limit(20):
        _, reason = outcome(call, tmp_path)
    assert reason is not None and words in reason, reason


@PURE
@given(endpoint=st.one_of(st.text(max_size=300), st.integers(), st.none(), st.just(TUNNEL),
                          st.from_regex(r"(udpin|udpout|udp|tcp):[a-z0-9.]{1,20}:[0-9]{1,6}",
                                        fullmatch=True),
                          st.tuples(st.sampled_from(["udpout:127.0.0.1:14550", "h:1"]),
                                    TOUCHES).map("".join)),
       system=st.one_of(st.integers(-5, 300), st.just(GCS_SYSTEM)), component=st.integers())
def test_mavlink_endpoints_and_ids_from_advertisements(endpoint, system, component):
    out, reason = outcome(check_endpoint, endpoint)
    if out is not None:  # a connection string, or the link carried over Zenoh
        assert out == TUNNEL or ENDPOINT.fullmatch(out) and 0 < int(out.rsplit(":", 1)[1]) < 65536
    bridge = MavlinkBridge()  # check() opens nothing
    out2, reason2 = outcome(bridge.check, "aerial-1", system, component, endpoint)
    assert reason is None or reason2 is not None
    if out2 is not None:
        assert out2 == out and system != GCS_SYSTEM


# ============================================================================ MAVLink

LOCATIONS = st.fixed_dictionaries({"lat": st.floats(-90, 90), "lon": st.floats(-180, 180),
                                   "alt": st.floats(0, 1000)})


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def same_mission(got, sent) -> bool:
    """The items a vehicle holds are the ones sent (positions as MISSION_ITEM_INT carries
    them: 1e-7 degrees; altitudes as float32)."""
    return len(got) == len(sent) and all(
        (g.command, g.frame) == (s.command, s.frame) and abs(g.lat - s.lat) < 1e-6
        and abs(g.lon - s.lon) < 1e-6 and math.isclose(g.alt, s.alt, rel_tol=1e-6, abs_tol=1e-4)
        and math.isclose(g.param1, s.param1, rel_tol=1e-6) for g, s in zip(got, sent))


def packed(system: int, component: int, build) -> bytes:
    enc = mav.MAVLink(None, srcSystem=system, srcComponent=component)
    return build(enc).pack(enc)


def odd_to_vehicle(system: int, component: int):
    """Valid MAVLink a vehicle (system, component) may see that is not a sane upload by us:
    other targets, other mission types, sequence numbers out of range, stray answers."""
    wrong_target = st.one_of(st.tuples(st.integers(0, 255).filter(lambda s: s != system),
                                       st.integers(0, 255)),
                             st.tuples(st.just(system),
                                       st.integers(1, 255).filter(lambda c: c != component)))
    u16, u8 = st.integers(0, 65535), st.integers(0, 255)
    sender = st.tuples(st.integers(1, 254), st.integers(0, 255))
    mt = st.integers(0, 255)
    return st.one_of(
        st.builds(lambda s, t, n, m: packed(*s, lambda e: e.mission_count_encode(*t, n, m)),
                  sender, wrong_target, u16, mt),
        st.builds(lambda s, n, m: packed(*s, lambda e: e.mission_count_encode(
            system, component, n, m)), sender, u16, mt.filter(lambda m: m != MISSION)),
        st.builds(lambda s, t, q: packed(*s, lambda e: e.mission_item_int_encode(
            *t, q, 6, 16, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0)), sender, wrong_target | st.just(
                (system, component)), u16),
        st.builds(lambda s, t, c, m: packed(*s, lambda e: e.mission_ack_encode(*t, c, m)),
                  sender, wrong_target | st.just((system, component)), u8, mt),
        st.builds(lambda s, t, m: packed(*s, lambda e: e.mission_clear_all_encode(*t, m)),
                  sender, wrong_target, mt),
        st.builds(lambda s, t, q, m: packed(*s, lambda e: e.mission_request_int_encode(
            *t, q, m)), sender, wrong_target | st.just((system, component)), u16, mt),
        st.builds(lambda s, a: packed(*s, lambda e: e.heartbeat_encode(*a, 3)), sender,
                  st.tuples(u8, u8, u8, st.integers(0, 2**32 - 1), u8)),
    )


def odd_to_ground_station(system: int, component: int, silent: int):
    """Valid MAVLink from a vehicle's side of the link that must not derail our uploads:
    requests out of range, acknowledgements for others or of unknown codes from others,
    heartbeats from other systems and from ground stations, progress with any seq."""
    us = (GCS_SYSTEM, GCS_COMPONENT)
    others = st.tuples(st.integers(0, 255).filter(lambda s: s not in (system, silent)),
                       st.integers(0, 255))
    vehicle = st.just((system, component))
    not_us = st.tuples(st.integers(1, 254), st.integers(0, 255)).filter(
        lambda t: t[0] not in (0, GCS_SYSTEM) and t[1] not in (0, GCS_COMPONENT))
    u16, u8 = st.integers(0, 65535), st.integers(0, 255)
    return st.one_of(
        st.builds(lambda s, q, m: packed(*s, lambda e: e.mission_request_int_encode(
            *us, q, m)), vehicle, st.integers(3, 65535), st.just(MISSION)),
        st.builds(lambda s, q, m: packed(*s, lambda e: e.mission_request_encode(*us, q, m)),
                  others | vehicle, u16, u8.filter(lambda m: m != MISSION)),
        st.builds(lambda s, t, c: packed(*s, lambda e: e.mission_ack_encode(*t, c, MISSION)),
                  others, st.just(us) | not_us, u8),
        st.builds(lambda t, c, m: packed(system, component, lambda e: e.mission_ack_encode(
            *t, c, m)), not_us, u8, u8),
        st.builds(lambda c, m: packed(system, component, lambda e: e.mission_ack_encode(
            *us, c, m)), u8, u8.filter(lambda m: m != MISSION)),
        st.builds(lambda s, a: packed(*s, lambda e: e.heartbeat_encode(*a, 3)), others,
                  st.tuples(u8, u8, u8, st.integers(0, 2**32 - 1), u8)),
        st.builds(lambda a: packed(system, component, lambda e: e.heartbeat_encode(
            mav.MAV_TYPE_GCS, *a, 3)), st.tuples(u8, u8, st.integers(0, 2**32 - 1), u8)),
        st.builds(lambda s, q: packed(*s, lambda e: e.mission_current_encode(q)),
                  others | vehicle, u16),
        st.builds(lambda s, q: packed(*s, lambda e: e.mission_item_reached_encode(q)),
                  others | vehicle, u16),
        st.builds(lambda s, n: packed(*s, lambda e: e.mission_count_encode(*us, n, MISSION)),
                  others | vehicle, u16),
    )


class Bridge:
    """Our ground station (MavlinkBridge) → a relay socket the test owns → a simulated
    autopilot; the relay forwards both ways and can slip hostile packets to either side."""

    def __init__(self) -> None:
        self.vehicle = SimulatedVehicle(0, system=7, component=1, item_s=3600)
        self.vehicle.start()
        self.relay = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.relay.bind(("127.0.0.1", 0))
        self.relay.settimeout(0.02)
        self.gcs: tuple | None = None
        self.plans = 0
        self.events: list = []
        self.warnings: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._forward, daemon=True, name="fuzz relay")
        self._thread.start()
        self.handler = logging.Handler(logging.WARNING)
        self.handler.emit = lambda r: self.warnings.append(r.getMessage())
        logging.getLogger("coalition_fleet.mavlink.bridge").addHandler(self.handler)
        self.bridge = MavlinkBridge(self.events.append, timeout_s=0.3, retries=10)
        self.endpoint = f"udpout:127.0.0.1:{self.relay.getsockname()[1]}"
        self.bridge.attach("aerial-1", 7, 1, self.endpoint)
        self.bridge.attach("aerial-2", 8, 1, self.endpoint)  # behind the same router, silent

    def _forward(self) -> None:
        to_vehicle = ("127.0.0.1", self.vehicle.port)
        while not self._stop.is_set():
            try:
                data, addr = self.relay.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if addr == to_vehicle:
                if self.gcs is not None:
                    self.relay.sendto(data, self.gcs)
            else:
                self.gcs = addr
                self.relay.sendto(data, to_vehicle)

    def inject(self, packets: list[bytes]) -> None:
        for p in packets:
            if self.gcs is not None:
                self.relay.sendto(p, self.gcs)

    def wait(self, cond, timeout: float = 15.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if cond():
                return True
            time.sleep(0.01)
        return cond()

    def close(self) -> None:
        self.bridge.close()
        self._stop.set()
        self._thread.join(timeout=5)
        self.relay.close()
        self.vehicle.close()
        logging.getLogger("coalition_fleet.mavlink.bridge").removeHandler(self.handler)


def test_a_stray_byte_does_not_deafen_our_ground_station():
    """pymavlink keeps an unfinished frame across UDP datagrams: one 0xFD swallowed the next
    ~265 bytes of good packets.  connect() parses each datagram on its own."""
    port = free_udp_port()
    gcs = connect(f"udpin:127.0.0.1:{port}")
    enc = mav.MAVLink(None, srcSystem=7, srcComponent=1)
    beat = enc.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_GENERIC, 0, 0, 0,
                                3).pack(enc)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.sendto(b"\xfd", ("127.0.0.1", port))
            s.sendto(beat, ("127.0.0.1", port))
            got = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
            assert got is not None and got.get_srcSystem() == 7
        finally:
            gcs.close()


def test_a_stray_byte_does_not_deafen_the_simulated_vehicle():
    v = SimulatedVehicle(0, system=7, component=1).start()
    conn = connect(v.endpoint)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(b"\xfd", ("127.0.0.1", v.port))
        time.sleep(0.05)
        assert upload(conn, mission_for({"lat": 1.0, "lon": 2.0}), 7, 1, timeout_s=0.3,
                      retries=5) == mav.MAV_MISSION_ACCEPTED
    finally:
        conn.close()
        v.close()


@pytest.fixture(scope="module")
def vehicle_link():
    v = SimulatedVehicle(0, system=7, component=1, item_s=3600)
    v.start()
    conn = connect(v.endpoint)
    hostile = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield v, conn, hostile
    hostile.close()
    conn.close()
    v.close()
    assert not v._thread.is_alive()


@pytest.mark.slow
@NETWORK
@given(data=st.data(), location=LOCATIONS)
def test_a_vehicle_fed_garbage_still_takes_its_mission(vehicle_link, data, location):
    vehicle, conn, hostile = vehicle_link
    packets = random_frames(mav, st.sampled_from([7, 1, 255, 0]) | st.integers(0, 255), data)
    packets += data.draw(st.lists(odd_to_vehicle(7, 1), max_size=6), label="odd")
    packets = data.draw(st.permutations(packets), label="order")
    for p in packets:
        hostile.sendto(p, ("127.0.0.1", vehicle.port))
    time.sleep(0.02)
    items = mission_for(location)
    with time_limit(30):
        assert upload(conn, items, 7, 1, timeout_s=0.3, retries=15) == mav.MAV_MISSION_ACCEPTED
    assert vehicle._thread.is_alive()
    assert same_mission(vehicle.mission, items)


@pytest.fixture(scope="module")
def bridge_link():
    b = Bridge()
    assert b.wait(lambda: b.bridge.online("aerial-1") is True)
    yield b
    b.close()
    assert not b.vehicle._thread.is_alive()


@pytest.mark.slow
@NETWORK
@given(data=st.data(), location=LOCATIONS, during=st.booleans())
def test_the_bridge_fed_garbage_still_uploads_and_stays_online(bridge_link, data, location,
                                                                during):
    b = bridge_link
    # not from system 8 (the silent vehicle); no MISSION_ACK from 7 (a refusal is its right)
    systems = st.sampled_from([7, 255, 0]) | st.integers(0, 255).filter(lambda s: s != 8)
    packets = random_frames(mav, systems, data, avoid=lambda system, msgid: system == 7 and
                            msgid == mav.MAVLINK_MSG_ID_MISSION_ACK)
    packets += data.draw(st.lists(odd_to_ground_station(7, 1, silent=8), max_size=8),
                         label="odd")
    packets = data.draw(st.permutations(packets), label="order")
    if same_mission(b.vehicle.mission, mission_for(location, b.bridge.loiter_s)):
        location = {**location, "alt": location["alt"] + 1.0}  # the same is not sent again
    b.plans += 1
    plan = b.plans
    b.inject(packets)
    n = len(b.events)
    b.bridge.assign("aerial-1", plan, f"task-{plan}", location)
    if during:
        b.inject(packets)  # also while the transfer runs

    def answers():
        return [e for e in b.events[n:] if e.plan == plan and
                e.kind in ("accepted", "refused", "failed")]
    assert b.wait(answers), f"no answer for plan {plan}: {b.events[n:]}"
    assert [e.kind for e in answers()] == ["accepted"], answers()
    assert same_mission(b.vehicle.mission, mission_for(location, b.bridge.loiter_s))
    link = b.bridge.links[b.endpoint]
    assert link.thread.is_alive() and b.bridge.online("aerial-1") is True
    assert not [e for e in b.events if e.kind == "lost" and e.agent == "aerial-1"]
    assert b.bridge.online("aerial-2") is not True  # garbage is no sign of life
    assert not b.warnings, b.warnings
    assert b.bridge.states()["aerial-1"]["mission"]["state"] == "accepted"


@pytest.mark.parametrize("code", [mav.MAV_MISSION_UNSUPPORTED_FRAME, 200, 255])
def test_an_acknowledgement_of_any_code_is_reported_and_the_link_lives_on(code):
    """A scripted autopilot answers every upload with `code` (200, 255: no such result),
    after a request out of range; the bridge reports a refusal by name and keeps the link."""
    port = free_udp_port()
    vehicle = whole_datagrams(mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=9, source_component=1, dialect="common"))
    events: list = []
    bridge = MavlinkBridge(events.append, timeout_s=0.3, retries=3)
    stop = threading.Event()

    def autopilot():
        beat = 0.0
        while not stop.is_set():
            if time.monotonic() - beat > 0.2:
                vehicle.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_GENERIC,
                                           0, 0, mav.MAV_STATE_STANDBY)
                beat = time.monotonic()
            m = vehicle.recv_match(type="MISSION_COUNT", blocking=True, timeout=0.05)
            if m is not None and m.target_system == 9:
                vehicle.mav.mission_request_int_send(GCS_SYSTEM, GCS_COMPONENT, 60000, MISSION)
                vehicle.mav.mission_ack_send(GCS_SYSTEM, GCS_COMPONENT, code, MISSION)

    t = threading.Thread(target=autopilot, daemon=True)
    t.start()
    try:
        bridge.attach("odd-1", 9, 1, f"udpout:127.0.0.1:{port}")
        end = time.monotonic() + 10
        while time.monotonic() < end and bridge.online("odd-1") is not True:
            time.sleep(0.01)
        bridge.assign("odd-1", 1, "t", {"lat": 1.0, "lon": 2.0})
        while time.monotonic() < end and not any(e.kind == "refused" for e in events):
            time.sleep(0.01)
        refused = [e for e in events if e.kind == "refused"]
        assert [e.result for e in refused] == [result_name(code)], events
        assert result_name(code) in refused[0].detail and "\n" not in refused[0].detail
        assert bridge.online("odd-1") is True
        assert bridge.links[f"udpout:127.0.0.1:{port}"].thread.is_alive()
        assert bridge.states()["odd-1"]["mission"]["state"] == "refused"
    finally:
        stop.set()
        t.join(timeout=5)
        bridge.close()
        vehicle.close()
