"""Reading flight-recorder logs: what is in them, every message, and salvaging broken ones."""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from coalition_fleet.allocation.documents import one_line, validate

MAGIC = b"\x89MCAP0\r\n"


@dataclass
class LogMessage:
    topic: str
    message_type: str
    log_time_ns: int
    data: dict
    channel_id: int | None = field(default=None, compare=False, repr=False)  # in its log


@dataclass
class LogInfo:
    path: str
    messages: int = 0
    channels: Counter = field(default_factory=Counter)  # topic → count
    types: Counter = field(default_factory=Counter)  # message type → count
    start_ns: int | None = None
    end_ns: int | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = True  # False: the file ends without its summary (recorder killed)

    @property
    def seconds(self) -> float:
        if self.start_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9


def _open(path: str | Path):
    p = Path(path)
    try:
        f = open(p, "rb")
    except OSError as exc:
        raise ValueError(f"log {p}: {exc.strerror or exc}") from None
    if f.read(len(MAGIC)) != MAGIC:
        f.close()
        raise ValueError(f"log {p}: not an MCAP file")
    f.seek(0)
    return f


def read(path: str | Path, info: LogInfo | None = None, catalog: dict | None = None):
    """Every message of a log, in file order, also from a file whose writer died (records
    are read as a stream up to the last complete one).  Raises ValueError, one line, for a
    file that is not MCAP or whose records are damaged before any summary.

    `catalog`, if given, collects the schema and channel records: {"schemas", "channels"}.
    """
    info = info if info is not None else LogInfo(str(path))
    channels, schemas = {}, {}
    if catalog is not None:
        catalog.update(schemas=schemas, channels=channels)
    with _open(path) as f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                kind = type(rec).__name__
                if kind == "Schema":
                    schemas[rec.id] = rec
                elif kind == "Channel":
                    channels[rec.id] = rec
                elif kind == "Metadata":
                    info.metadata[rec.name] = dict(rec.metadata)
                elif kind == "Message":
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        raise ValueError(f"log {path}: message on unknown channel "
                                         f"{rec.channel_id}")
                    try:
                        data = json.loads(rec.data)
                    except ValueError:
                        raise ValueError(f"log {path}: a message on {ch.topic} is not JSON") \
                            from None
                    mtype = ch.metadata.get("message_type", schemas[ch.schema_id].name
                                            if ch.schema_id in schemas else "")
                    info.messages += 1
                    info.channels[ch.topic] += 1
                    info.types[mtype] += 1
                    t = rec.log_time
                    info.start_ns = t if info.start_ns is None else min(info.start_ns, t)
                    info.end_ns = t if info.end_ns is None else max(info.end_ns, t)
                    yield LogMessage(ch.topic, mtype, t, data, ch.id)
                elif kind == "Footer":
                    return
        except (McapError, EOFError, ValueError) as exc:
            if isinstance(exc, ValueError) and str(exc).startswith("log "):
                raise
            info.complete = False  # truncated or killed mid-record: stop at what is whole
            return
        except Exception as exc:  # the reader's own parsing errors (struct, zstd)
            info.complete = False
            if info.messages == 0:
                raise ValueError(f"log {path}: unreadable ({type(exc).__name__})") from None
            return
    info.complete = False  # no footer


def info(path: str | Path) -> LogInfo:
    out = LogInfo(str(path))
    for _ in read(path, out):
        pass
    if out.complete:  # cross-check with the summary the writer left
        with _open(path) as f:
            try:
                make_reader(f).get_summary()
            except Exception:
                out.complete = False
    return out


def recover(path: str | Path, out: str | Path) -> LogInfo:
    """Rewrite every readable message (with its channel and schema) into a finished file."""
    src = LogInfo(str(path))
    catalog: dict = {}
    with open(out, "wb") as g:
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start(profile="", library="coalition-fleet log recover")
        sid, cid = {}, {}
        for m in read(path, src, catalog):
            schemas, channels = catalog["schemas"], catalog["channels"]
            ch = channels[m.channel_id]  # not by topic: two channels may share one
            if ch.schema_id not in sid:
                s = schemas.get(ch.schema_id)  # 0 (or one lost): a channel without schema
                sid[ch.schema_id] = 0 if s is None else w.register_schema(s.name, s.encoding,
                                                                          s.data)
            if ch.id not in cid:
                cid[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                sid[ch.schema_id], dict(ch.metadata))
            w.add_message(cid[ch.id], m.log_time_ns, json.dumps(m.data).encode(),
                          m.log_time_ns)
        for name, data in src.metadata.items():
            w.add_metadata(name, data)
        w.finish()
    return src


def _checked(path, m: LogMessage, kind: str) -> dict:
    """A logged message's data, valid as `kind`, else a ValueError naming the log."""
    try:
        validate(m.data, kind)
    except ValueError as exc:
        raise ValueError(one_line(f"log {path}: a {m.message_type} message on {m.topic} is "
                                  f"not valid: {exc}")) from None
    return m.data


def _executed(path) -> list[dict]:
    """Executed plans as demonstrations: for every task reported completed, its coalition in
    the last plan before the report, with that plan's team snapshot."""
    plan = None
    out = []
    for m in read(path):
        if m.message_type == "plan/1" and isinstance(m.data, dict) and "team_traits" in m.data:
            plan = _checked(path, m, "plan")
        elif m.message_type == "task_status/1" and plan:
            status = _checked(path, m, "task-status")
            if status["state"] != "completed":
                continue
            try:  # a plan's coalitions and team are free-form in its schema
                co = next((c for c in plan.get("coalitions", []) if c["task"] == status["task"]),
                          None)
                if co is None or not co.get("counts"):
                    continue
                species = [{"name": s, "count": int(plan["team"][s]), "traits": q}
                           for s, q in plan["team_traits"].items()]
                demo = {"schema": "demonstration/1", "traits": plan["traits"],
                        "tasks": [c["task"] for c in plan["coalitions"]], "species": species,
                        "assignment": {co["task"]: co["counts"]}, "source": "executed_plan"}
            except (KeyError, TypeError, AttributeError, ValueError, OverflowError):
                raise ValueError(f"log {path}: plan {plan['plan']} does not describe its "
                                 "coalitions and team") from None
            out.append(_checked(path, LogMessage(m.topic, "demonstration/1", m.log_time_ns,
                                                 demo), "demonstration"))
            plan = {**plan, "coalitions": [c for c in plan["coalitions"] if c is not co]}
    return out


def demonstrations_document(paths, executed_plans: bool = False) -> dict:
    """A demonstrations document (schemas/demonstrations.schema.json) from the
    `demonstration/1` messages of one or more logs; traits and tasks must agree.  With
    `executed_plans`, coalitions whose task reported completed count too."""
    traits = tasks = None
    demos = []
    for path in paths:
        found = [_checked(path, m, "demonstration") for m in read(path)
                 if m.message_type == "demonstration/1"]
        if executed_plans:
            found += _executed(path)
        for d in found:
            if traits is None:
                traits, tasks = d["traits"], []
            elif d["traits"] != traits:
                raise ValueError(f"log {path}: a demonstration's traits differ from the "
                                 "first one's")
            tasks += [t for t in d["tasks"] if t not in tasks]
            demos.append({"species": d["species"], "assignment": d["assignment"]})
    if not demos:
        raise ValueError("no demonstrations in " + ", ".join(map(str, paths)))
    return {"traits": traits, "tasks": tasks, "demonstrations": demos}
