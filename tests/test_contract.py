"""The docs say what the code does (issue 37, item 2): each key, limit and enum a reference
states is read from the doc and compared with the code, the schemas or the shipped ACL, so
that a change to one without the other fails here.  (tests/test_style.py checks the
"Message types" table of docs/protocol.md the same way.)"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from coalition_agent.keys import AGENT_LEAVES, Keys, shard
from coalition_agent.messages import REGISTRY, Advertisement
from hypothesis import given, settings
from hypothesis import strategies as st

from coalition_fleet.allocation.documents import schema

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def section(doc: str, title: str) -> str:
    text = (DOCS / doc).read_text()
    return text.split(f"\n{title}", 1)[1].split("\n## ", 1)[0]


def keys_table() -> dict[str, str]:
    """docs/protocol.md's "Keys" table: key expression → its payload column."""
    rows = re.findall(r"^\| `(coalition/<fleet>/[^`]+)` \| [^|]+ \| [^|]+ \| (.+?) \| ",
                      section("protocol.md", "## Keys"), flags=re.M)
    return dict(rows)


def test_every_key_of_the_protocol_table_is_one_the_code_spells():
    table = keys_table()
    k = Keys("F")
    spelt = {k.agent("ID", leaf).replace("F", "<fleet>", 1)
             .replace(f"/{shard('ID')}/ID/", "/<shard>/<id>/") for leaf in AGENT_LEAVES}
    spelt |= {"coalition/<fleet>/agent/<shard>/<id>/alive"}
    spelt |= {k.mavlink("ID", d).replace("F", "<fleet>", 1)
              .replace(f"/{shard('ID')}/ID/", "/<shard>/<id>/") for d in ("up", "down")}
    from coalition_fleet.coordinator.answers import LEAVES
    spelt |= {f"coalition/<fleet>/coordinator/{leaf}"  # a task request's key may name its
              + ("[/<requester>]" if leaf.startswith("tasks/") else "")  # requester
              for leaf in LEAVES}
    spelt |= {"coalition/<fleet>/coordinator/alive",
              "coalition/<fleet>/coordinator/candidate/<start-ns>-<zid>-<n>",
              k.task("<task>").replace("coalition/F", "coalition/<fleet>"),
              k.task_state("<task>").replace("coalition/F", "coalition/<fleet>"),
              *(getattr(k, p).replace("coalition/F", "coalition/<fleet>")
                for p in ("plan", "explanation", "task_set", "book")),
              k.operator("demonstration").replace("coalition/F", "coalition/<fleet>")}
    assert set(table) == spelt, set(table) ^ spelt


@pytest.mark.parametrize("kind, tag_key", [
    ("task-state", "coalition/<fleet>/task/<task>/state"),
    ("mission", "coalition/<fleet>/agent/<shard>/<id>/mission"),
    ("ack", "coalition/<fleet>/agent/<shard>/<id>/ack"),
    ("task-status", "coalition/<fleet>/agent/<shard>/<id>/status")])
def test_the_states_the_keys_table_lists_are_the_schema_s_enum(kind, tag_key):
    payload = keys_table()[tag_key]
    m = re.search(r"state \(([a-z, ]+)\)", payload) or \
        re.search(r"state ([a-z]+(?: \\\| [a-z]+)+)", payload)
    assert m, payload
    said = re.split(r", | \\\| ", m.group(1))
    assert said == schema(kind)["properties"]["state"]["enum"], (said, kind)


def _ranges(text: str) -> dict[str, tuple[float, float, bool]]:
    """`name lo…hi` (with `…<hi` for an open end) → (lo, hi, hi excluded)."""
    out = {}
    for name, lo, excl, hi in re.findall(r"(\w+) (−?[\d,]+)…(<?)(−?[\d,]+)", text):
        num = lambda v: float(v.replace("−", "-").replace(",", ""))  # noqa: E731
        out[name] = (num(lo), num(hi), excl == "<")
    return out


def test_the_pose_limits_in_limits_md_are_the_schema_s():
    row = next(r for r in section("limits.md", "## The bus").splitlines()
               if r.startswith("| poses (`pose/1`)"))
    said = _ranges(row)
    props = schema("pose")["properties"]
    names = {"lat": "lat", "lon": "lon", "alt": "alt", "heading": "heading_deg",
             "speed": "speed_m_s"}
    assert set(said) == set(names), said
    for word, field in names.items():
        p = props[field]
        hi = p.get("exclusiveMaximum", p.get("maximum"))
        assert said[word] == (p["minimum"], hi, "exclusiveMaximum" in p), (word, p)


def test_the_limits_md_numbers_are_the_code_s():
    from coalition_agent import MAX_INBOX, POSE_PERIOD_S
    from coalition_agent.messages import MAX_FLEET_PAYLOAD, MAX_PAYLOAD

    from coalition_fleet.allocation.limits import MAX_SPECIES
    from coalition_fleet.coordinator.membership import (
        MAX_AGENTS,
        MAX_VARIANTS,
        MAX_WAITING,
        WAITING_S,
    )
    from coalition_fleet.coordinator.refusals import MAX_TRACKED, MIN_GAP_S, REPEAT_S
    from coalition_fleet.protocol import MAX_CLASSES, MAX_DEPTH

    bus = section("limits.md", "## The bus")
    row = {r.split(" | ")[0].strip("| "): r for r in bus.splitlines() if r.startswith("| ")}
    assert MAX_PAYLOAD == 64 * 1024 and "64 KiB" in row["a message"]
    assert MAX_FLEET_PAYLOAD == 4 * 1024 * 1024 and "4 MiB" in row["a message"]
    assert f"nested at most {MAX_DEPTH} deep" in row["a message's content"]
    assert row["agents in one team"].split(" | ")[1].startswith(f"{MAX_AGENTS:,}")
    assert f"{MAX_SPECIES}, of which at most {MAX_VARIANTS} variants" in \
        row["species in the planned team"]
    refusals = row["refusals (`refusal/1`)"]
    assert MIN_GAP_S == 1.0 and "one a second per robot" in refusals
    assert f"again after {REPEAT_S:g} s" in refusals and f"{MAX_TRACKED:,} robots" in refusals
    assert row["rejection classes"].split(" | ")[1].startswith(f"{MAX_CLASSES};")
    waiting = row["advertisements of agents without presence"]
    assert f"{MAX_WAITING:,}, each kept {WAITING_S:g} s" in waiting
    sdk = row["arrivals waiting for a robot's thread (robot SDK: assignments, refusals, "
              "coordinators appearing, advertisements asked for)"]
    assert f"{MAX_INBOX:,} (`inbox_size`)" in sdk
    assert POSE_PERIOD_S == 0.5 and "at most 2 a second" in row["poses (`pose/1`)"]
    from coalition_fleet.coordinator.versions import SHOWN

    told = row['robots of an older protocol or on a wrong shard (docs/protocol.md, "Versions")']
    assert f"{MAX_TRACKED:,} robots remembered, the last {SHOWN} listed" in told


def test_security_md_s_robot_row_is_the_shipped_acl():
    """The access table once said robots could send no poses and hear no refusals, on keys
    of the older layout, while the shipped router.json5 was right."""
    row = next(r for r in (DOCS / "security.md").read_text().splitlines()
               if r.strip().startswith("| robot `<id>` |"))
    send, receive = row.strip().strip("|").split(" | ")[1:3]

    def leaves(text: str, before: str) -> set[str]:
        m = re.search(re.escape(before) + r" `[^`]*\{([a-z,]+)\}`", text)
        assert m, (before, text)
        return set(m.group(1).split(","))

    text = (ROOT / "examples" / "security" / "router.json5").read_text()
    acl = json.loads("\n".join(line for line in text.splitlines()
                               if not line.lstrip().startswith("//")))["access_control"]
    rules = {r["id"]: r for r in acl["rules"]}

    def acl_leaves(rule_id: str) -> set[str]:
        return {k.rsplit("/", 1)[-1] for k in rules[rule_id]["key_exprs"]}

    assert leaves(send, "puts on its own") == acl_leaves("agent alpha: say")
    assert leaves(send, "its own") == acl_leaves("agent alpha: say")
    assert leaves(send, "subscribers on its own") == acl_leaves("agent alpha: subscribe")
    assert leaves(receive, "puts on its own") == acl_leaves("agent alpha: hear")
    assert leaves(receive, "declarations") == acl_leaves("agents: see the coordinator listen")
    assert all(k.startswith(f"coalition/robotarium/agent/{shard('alpha')}/alpha/")
               for r in ("agent alpha: say", "agent alpha: subscribe", "agent alpha: hear")
               for k in rules[r]["key_exprs"])
    assert "`agent/<shard>/<id>/{alive}` token" in send
    assert acl_leaves("agent alpha: alive") == {"alive"}
    assert "coordinator/alive" in send and \
        set(rules["agents: watch the coordinator"]["messages"]) == \
        {"declare_liveliness_subscriber", "liveliness_query"}


def test_recorder_md_lists_every_message_type_it_logs():
    logged = section("recorder.md", "## What a log holds").split("- **What gets logged:**")[1]
    logged = logged.split("\n- **", 1)[0]
    said = set(re.findall(r"`([a-z_]+/\d+)`", logged))
    assert said == set(REGISTRY), set(REGISTRY) ^ said


def test_console_md_documents_every_field_of_the_snapshot():
    from coalition_fleet.console.server import Console

    text = section("console.md", "### The snapshot (`GET /api/state`)")
    top, row = text.split("An agent row:", 1)

    def fields(table: str) -> set[str]:
        names = set()
        for cell in re.findall(r"^\| ((?:`[a-z_]+`(?:, )?)+) \|", table, flags=re.M):
            names |= set(re.findall(r"`([a-z_]+)`", cell))
        return names

    console = Console("robotarium")
    assert fields(top) == set(console.snapshot()), fields(top) ^ set(console.snapshot())
    # a row as presence, an advertisement, a pose and a vehicle make it
    console._on_alive(console.keys.agent("a-1", "alive"), True)
    console._on_advert(Advertisement(id="a-1", species="aerial", traits={"x": 1.0},
                                     mavlink={"system": 1, "component": 1,
                                              "endpoint": "udpout:127.0.0.1:1"}))
    console.agents["a-1"]["pose"] = {}
    console.vehicles["a-1"] = {"link": "online"}
    (agent,) = console.snapshot()["agents"]
    assert set(agent) <= fields(row) and fields(row) <= set(agent), fields(row) ^ set(agent)


# ---------------------------------------------------------------- rejection classes
PEER = st.text(alphabet="ABCDEFGHIJKLMNOPQRSTUVWXYZ_.-", min_size=3, max_size=20)


@settings(max_examples=200, deadline=None)
@given(peer=PEER, leaf=st.sampled_from([*AGENT_LEAVES, "x", "plan"]),
       payload=st.sampled_from([b"\xc1", b"\x80", b"\x81\xa6schema\xa5pose/1"]),
       layout=st.sampled_from(["today", "older", "wrong shard", "deep", "elsewhere"]))
def test_no_rejection_class_holds_the_peer_s_text(peer, leaf, payload, layout):
    """limits.md: a class is our own wording, never the input's text; a class was once cut
    from the key's text ("coalition/robotarium/agent/")."""
    from coalition_fleet.protocol import Inbound, Rejected, check_subject

    inbound = Inbound(Keys("robotarium"))
    k = inbound.keys
    key = {"today": k.agent(peer, leaf) if leaf in AGENT_LEAVES else f"{k.base}/{leaf}",
           "older": f"{k.base}/agent/{peer}/{leaf}",
           "wrong shard": f"{k.base}/agent/zz/{peer}/{leaf}",
           "deep": f"{k.base}/agent/{peer}/{peer}/{peer}/{leaf}",
           "elsewhere": f"{k.base}/{peer}/{leaf}"}[layout]
    got = inbound.accept(key, payload)
    if isinstance(got, Rejected):
        try:
            check_subject(k, key, "pose/1", {"agent": peer})
        except ValueError as exc:
            inbound.rejections.add(key, str(exc))
    for kind in inbound.rejections.counts:
        assert re.fullmatch(r"[a-z][a-z ,()<>_-]*", kind), kind
        assert peer.lower() not in kind and "coalition" not in kind, kind


# ---------------------------------------------------------------- measured tables
def test_every_measured_table_in_the_docs_is_its_run_s_as_the_command_wrote_it():
    """docs/solver.md and docs/results.md hold their current tables between marks, written
    by the benchmark or experiment (benchmarks/doc_tables.py), never edited by hand: each
    is one of the tables of the run it names, kept in benchmarks/history/."""
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from doc_tables import all_tables, marked

    seen = 0
    for doc in sorted(DOCS.glob("*.md")):
        text = doc.read_text()
        assert text.count("<!-- table ") == text.count("<!-- end table "), doc
        for name, (source, table) in marked(doc).items():
            run = re.search(r"run: (benchmarks/history/\S+?)\)", source)
            assert run, (doc.name, name, source)
            path = ROOT / run.group(1)
            written = all_tables(path.read_text())
            assert table in written, (doc.name, name, "differs from", path.name)
            seen += 1
    assert seen >= 4
