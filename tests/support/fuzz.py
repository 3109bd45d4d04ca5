"""Building blocks for tests/test_fuzz.py: hostile values, document mutations, a TOML writer,
MCAP base logs, raw MAVLink frames and a time limit for code that might hang."""

from __future__ import annotations

import contextlib
import copy
import json
import math
import signal
import struct

from hypothesis import strategies as st

MAX_REASON = 500  # a "clear" reason fits on a terminal line or two, not a payload's worth

# ---------------------------------------------------------------------------- the property


def check_reason(exc: BaseException) -> str:
    """The reason of a rejection, asserted to be a ValueError with one non-empty, short line."""
    assert isinstance(exc, ValueError), f"{type(exc).__name__} escaped: {exc!r}"
    reason = str(exc)
    assert reason.strip(), f"empty reason: {exc!r}"
    assert len(reason.splitlines()) == 1, f"reason of several lines: {reason!r}"
    assert len(reason) <= MAX_REASON, f"reason of {len(reason)} characters: {reason[:200]!r}…"
    return reason


def outcome(call, *args, **kw):
    """(result, None) or (None, reason); any other exception fails the test."""
    try:
        return call(*args, **kw), None
    except ValueError as exc:
        return None, check_reason(exc)


class Hang(Exception):
    pass


@contextlib.contextmanager
def time_limit(seconds: float):
    """Fail (raise Hang) if the body runs longer than `seconds` (main thread only)."""
    def alarm(signum, frame):
        raise Hang(f"still running after {seconds} s")
    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# ---------------------------------------------------------------------------- hostile values

ODD_TEXT = st.sampled_from(["", " ", "a\nb", "line\r\n", "ground-1\n", "\u2028", "\x00",
                            "\x85", "ground", "x" * 5000, "é", "🛸", "schema", "'", '"', "\\",
                            "{}", "NaN", "coalition/1", "-1", "a" * 65])
ODD_NUMBERS = st.sampled_from([0, 1, -1, 2**31, 2**53 + 1, 2**63 - 1, 2**63, 2**64 - 1, -2**63,
                               -2**63 - 1, 10**30, 10**400, -10**400, 1e9, 1e9 + 1, 1e308,
                               -0.0, 5e-324, 0.5, float("nan"), float("inf"), float("-inf")])
SCALARS = st.one_of(st.none(), st.booleans(), st.integers(), ODD_NUMBERS,
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
                    ODD_TEXT)
JSON_VALUES = st.recursive(
    SCALARS, lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(st.one_of(st.text(max_size=8), ODD_TEXT), inner, max_size=4),
    max_leaves=12)


def nested(depth: int, leaf=None, as_dict: bool = False):
    out = leaf
    for _ in range(depth):
        out = {"a": out} if as_dict else [out]
    return out


# ---------------------------------------------------------------------------- mutations


def paths(doc, at=()):
    """Every position in a JSON-like document, as a tuple of keys from the root."""
    yield at
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from paths(v, at + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from paths(v, at + (i,))


def _get(doc, path):
    for k in path:
        doc = doc[k]
    return doc


OPS = ("drop", "replace", "add", "duplicate", "wrap", "empty", "swap_type", "touch")
TOUCHES = st.sampled_from(["\n", "\r\n", " ", "/", "*", "$", "\x00", "é", "\u2028", "-"])


def mutate(data, doc, values=JSON_VALUES, max_edits: int = 3):
    """A copy of `doc` with one to `max_edits` random edits, drawn from `data` (st.data())."""
    doc = copy.deepcopy(doc)
    for _ in range(data.draw(st.integers(1, max_edits), label="edits")):
        where = data.draw(st.sampled_from(list(paths(doc))), label="path")
        op = data.draw(st.sampled_from(OPS), label="op")
        if not where:  # the root itself
            if op in ("replace", "swap_type"):
                return data.draw(values, label="root")
            continue
        parent, key = _get(doc, where[:-1]), where[-1]
        old = parent[key]
        if op == "drop":
            del parent[key]
        elif op == "replace":
            parent[key] = data.draw(values, label="value")
        elif op == "add":
            if isinstance(old, dict):
                old[data.draw(st.text(max_size=8) | ODD_TEXT, label="key")] = \
                    data.draw(values, label="value")
            elif isinstance(old, list):
                old.insert(data.draw(st.integers(0, len(old)), label="at"),
                           data.draw(values, label="value"))
            else:
                parent[key] = data.draw(values, label="value")
        elif op == "duplicate" and isinstance(parent, list):
            parent.insert(key, copy.deepcopy(old))
        elif op == "wrap":
            parent[key] = [old] if data.draw(st.booleans(), label="list") else {"v": old}
        elif op == "empty":
            parent[key] = type(old)() if isinstance(old, list | dict | str) else None
        elif op == "touch" and isinstance(old, str):  # one character more, either end
            extra = data.draw(TOUCHES, label="touch")
            parent[key] = old + extra if data.draw(st.booleans(), label="end") else extra + old
        elif op == "swap_type":
            parent[key] = str(old) if not isinstance(old, str) else \
                (float(len(old)) if data.draw(st.booleans()) else [old])
    return doc


# ---------------------------------------------------------------------------- TOML


def toml_str(s: str) -> str:
    out = []
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return toml_str(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{toml_str(str(k))} = {toml_value(x)}" for k, x in v.items()) \
            + "}"
    if v is None:
        return '""'  # TOML has no null
    return v.isoformat()  # dates and times


def toml_document(doc) -> str:
    if not isinstance(doc, dict):
        doc = {"value": doc}
    return "\n".join(f"{toml_str(str(k))} = {toml_value(v)}" for k, v in doc.items()) + "\n"


# ---------------------------------------------------------------------------- MCAP


def write_log(path, messages, metadata, *, chunked: bool, compression) -> list[int]:
    """An MCAP log of `messages` (logs.LogMessage); returns each message record's end offset
    when unchunked (where a truncated copy must still yield it)."""
    from mcap.writer import Writer

    from coalition_fleet.allocation.documents import schema
    from coalition_fleet.protocol import MESSAGES

    ends = []
    with open(path, "wb") as f:
        w = Writer(f, compression=compression, use_chunking=chunked)
        w.start(profile="", library="fuzz")
        sids, cids = {}, {}
        for m in messages:
            kind = MESSAGES[m.message_type]
            if kind not in sids:
                sids[kind] = w.register_schema(kind, "jsonschema",
                                               json.dumps(schema(kind)).encode())
            if m.topic not in cids:
                cids[m.topic] = w.register_channel(m.topic, "json", sids[kind],
                                                   {"message_type": m.message_type})
            w.add_message(cids[m.topic], m.log_time_ns, json.dumps(m.data).encode(),
                          m.log_time_ns)
            ends.append(f.tell())
        for name, data in metadata.items():
            w.add_metadata(name, data)
        w.finish()
    return ends


def byte_edits(data, blob: bytes) -> bytes:
    """Random flips, truncation, insertions, deletions or overwrites of `blob`."""
    blob = bytearray(blob)
    for _ in range(data.draw(st.integers(1, 4), label="edits")):
        op = data.draw(st.sampled_from(["flip", "truncate", "insert", "delete", "overwrite"]),
                       label="op")
        at = data.draw(st.integers(0, max(len(blob) - 1, 0)), label="at")
        if op == "flip" and blob:
            blob[at] ^= data.draw(st.integers(1, 255), label="mask")
        elif op == "truncate":
            del blob[at:]
        elif op == "insert":
            blob[at:at] = data.draw(st.binary(min_size=1, max_size=32), label="bytes")
        elif op == "delete":
            del blob[at:at + data.draw(st.integers(1, 64), label="n")]
        elif op == "overwrite":
            chunk = data.draw(st.sampled_from([b"\xff" * 8, b"\x00" * 8, b"\x7f" * 4])
                              | st.binary(min_size=1, max_size=16), label="bytes")
            blob[at:at + len(chunk)] = chunk
    return bytes(blob)


# ---------------------------------------------------------------------------- MAVLink frames


def frame(mav, msgid: int, payload: bytes, system: int, component: int, *, seq: int = 0,
          version: int = 2, incompat: int = 0, crc_extra: int | None = None) -> bytes:
    """A MAVLink frame with a correct checksum (for ids the dialect knows) around any payload."""
    if crc_extra is None:
        cls = mav.mavlink_map.get(msgid)
        crc_extra = cls.crc_extra if cls is not None else 0
    if version == 1:
        header = struct.pack("<BBBBB", len(payload), seq, system, component, msgid & 0xFF)
        magic = b"\xfe"
    else:
        header = struct.pack("<BBBBBBHB", len(payload), incompat, 0, seq, system, component,
                             msgid & 0xFFFF, msgid >> 16)
        magic = b"\xfd"
    crc = mav.x25crc(header + payload)
    crc.accumulate(bytes([crc_extra]))
    return magic + header + payload + struct.pack("<H", crc.crc)


def random_frames(mav, systems, draw_data, avoid=lambda system, msgid: False) -> list[bytes]:
    """Packets a hostile or broken link might deliver: garbage, random payloads of every known
    message with good checksums, damaged and truncated frames, signed frames, MAVLink 1.
    Well-formed frames for which `avoid(system, msgid)` is true are left out."""
    d = draw_data
    ids = sorted(mav.mavlink_map)
    out = []
    for _ in range(d.draw(st.integers(1, 12), label="packets")):
        kind = d.draw(st.sampled_from(["garbage", "magic", "random", "damaged", "truncated",
                                       "signed", "v1", "unknown_id", "several"]), label="kind")
        system = d.draw(systems, label="system")
        component = d.draw(st.integers(0, 255), label="component")
        msgid = d.draw(st.sampled_from(ids), label="msgid")
        size = mav.mavlink_map[msgid].unpacker.size
        payload = d.draw(st.binary(max_size=size), label="payload")
        good = frame(mav, msgid, payload, system, component,
                     seq=d.draw(st.integers(0, 255), label="seq"))
        if avoid(system, msgid) and kind in ("random", "signed", "v1", "several"):
            continue
        if kind == "garbage":
            out.append(d.draw(st.binary(min_size=1, max_size=300), label="garbage"))
        elif kind == "magic":
            out.append(d.draw(st.sampled_from([b"\xfd", b"\xfe", b"\xfd\xff", b"\xfe\xff",
                                               b"\xfd\x00\x01"]), label="magic")
                       + d.draw(st.binary(max_size=40), label="rest"))
        elif kind == "random":
            out.append(good)
        elif kind == "damaged":
            at = d.draw(st.integers(0, len(good) - 1), label="at")
            out.append(good[:at] + bytes([good[at] ^ 0x5A]) + good[at + 1:])
        elif kind == "truncated":
            out.append(good[:d.draw(st.integers(1, len(good) - 1), label="cut")])
        elif kind == "signed":
            out.append(frame(mav, msgid, payload, system, component, incompat=1)
                       + d.draw(st.binary(min_size=0, max_size=13), label="signature"))
        elif kind == "v1" and msgid < 256:
            out.append(frame(mav, msgid, payload, system, component, version=1))
        elif kind == "unknown_id":
            out.append(frame(mav, d.draw(st.integers(0, 2**24 - 1), label="id"), payload,
                             system, component, crc_extra=d.draw(st.integers(0, 255))))
        elif kind == "several":
            out.append(good * d.draw(st.integers(2, 5), label="times"))
    return out
