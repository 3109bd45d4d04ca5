"""Flight recorder: every message of a fleet's bus into MCAP files that open in Foxglove.

One channel per key expression (topic = the key), the message type's JSON Schema registered
with schema encoding `jsonschema`, messages re-encoded as `json`.  Presence changes
(liveliness) are written as `presence/1` messages on the agent's `.../alive` key.  Files are
chunked and zstd-compressed; they rotate by size or duration; metadata records name the
fleet, the software version and whatever the caller adds (strategy library, task set).

A file is finished (summary and index written) by `close()`.  If the process dies first,
every chunk already written is still readable by the standard streaming readers, and
`coalition_fleet.logs.recover` rewrites what survived into a well-formed file.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import msgpack
import zenoh
from mcap.writer import CompressionType, Writer

from . import __version__
from .documents import schema
from .protocol import MESSAGES, Keys, Rejections, decode

log = logging.getLogger("coalition_fleet.recorder")
CHUNK_BYTES = 64 * 1024  # a chunk is what survives a crash: keep them small


def message_type(key: str) -> str | None:
    """The message type a key carries (docs/protocol.md), or None for keys we do not log."""
    parts = str(key).split("/")
    leaf = parts[-1] if parts else ""
    if len(parts) >= 5 and parts[2] == "agent":
        return {"advertisement": "advertisement/1", "assignment": "assignment/1",
                "ack": "ack/1", "status": "task_status/1", "alive": "presence/1",
                "mission": "mission/1"}.get(leaf)
    if len(parts) >= 5 and parts[2] == "task" and leaf == "coalition":
        return "coalition/1"
    if len(parts) == 3 and leaf == "plan":
        return "plan/1"
    if len(parts) == 3 and leaf == "tasks":
        return "task_set/1"
    if len(parts) == 4 and parts[2] == "operator" and leaf == "demonstration":
        return "demonstration/1"
    return None


class McapLog:
    """One MCAP file being written: schemas and channels registered on first use."""

    def __init__(self, path: Path, metadata: dict[str, dict[str, str]]) -> None:
        self.path = path
        self._file = open(path, "wb")
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES,
                              compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"coalition-fleet {__version__}")
        for name, data in metadata.items():
            self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.bytes = 0
        self.opened = time.monotonic()

    def write(self, key: str, tag: str, message: dict, log_time_ns: int,
              data: bytes | None = None) -> bytes:
        """Log one message (or its already encoded JSON `data`); returns the JSON bytes."""
        kind = MESSAGES[tag]
        if kind not in self._schemas:
            self._schemas[kind] = self._writer.register_schema(
                name=kind, encoding="jsonschema", data=json.dumps(schema(kind)).encode())
        if key not in self._channels:
            self._channels[key] = self._writer.register_channel(
                topic=key, message_encoding="json", schema_id=self._schemas[kind],
                metadata={"message_type": tag})
        if data is None:
            data = json.dumps(message, separators=(",", ":")).encode()
        self._writer.add_message(self._channels[key], log_time=log_time_ns, data=data,
                                 publish_time=log_time_ns)
        self.messages += 1
        self.bytes += len(data)
        return data

    def close(self) -> None:
        self._writer.finish()
        self._file.close()


class Recorder:
    """Subscribe to one fleet's keys and write them to MCAP (see module docstring)."""

    def __init__(self, session: zenoh.Session, fleet: str, out: str | Path, *,
                 rotate_bytes: int | None = None, rotate_s: float | None = None,
                 metadata: dict[str, dict[str, str]] | None = None) -> None:
        self.session = session
        self.keys = Keys(fleet)
        self.out = Path(out)
        self.rotate_bytes, self.rotate_s = rotate_bytes, rotate_s
        self.metadata = {"fleet": {"name": fleet, "software": f"coalition-fleet {__version__}"},
                         **(metadata or {})}
        self.rejections = Rejections()
        self.files: list[Path] = []
        self._lock = threading.Lock()
        self._log: McapLog | None = None
        self._subs: list = []
        self._last: dict[str, tuple[bytes, bytes]] = {}  # key → (last payload, its JSON)

    def _path(self) -> Path:
        if not self.rotate_bytes and not self.rotate_s:
            return self.out
        return self.out.with_name(f"{self.out.stem}-{len(self.files):04d}{self.out.suffix}")

    def start(self) -> Recorder:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._open()
        base = self.keys.base
        self._subs = [
            self.session.declare_subscriber(f"{base}/**", self._on_sample),
            self.session.liveliness().declare_subscriber(self.keys.agents("alive"),
                                                         self._on_presence, history=True),
        ]
        return self

    def _open(self) -> None:
        path = self._path()
        self._log = McapLog(path, self.metadata)
        self.files.append(path)

    def _rotate_if_due(self) -> None:
        lg = self._log
        if (self.rotate_bytes and lg.bytes >= self.rotate_bytes) or \
                (self.rotate_s and time.monotonic() - lg.opened >= self.rotate_s):
            lg.close()
            self._open()

    def record(self, key: str, tag: str, message: dict | None, data: bytes | None = None
               ) -> bytes | None:
        with self._lock:
            if self._log is None:
                return None
            out = self._log.write(key, tag, message, time.time_ns(), data)
            self._rotate_if_due()
            return out

    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        tag = message_type(key)
        if tag is None or tag == "presence/1" or sample.kind != zenoh.SampleKind.PUT:
            return
        payload = sample.payload.to_bytes()
        last = self._last.get(key)
        if last is not None and last[0] == payload:  # a repeat: checked and encoded before
            self.record(key, tag, None, last[1])
            return
        try:
            msg = decode(payload, tag)
        except ValueError as exc:  # the log keeps what the bus meant, not its garbage
            self.rejections.add(key, str(exc))
            return
        except msgpack.ExtraData as exc:
            self.rejections.add(key, f"not msgpack: {exc}")
            return
        data = self.record(key, tag, msg)
        if data is not None:
            self._last[key] = (payload, data)

    def _on_presence(self, sample) -> None:
        key = str(sample.key_expr)
        aid = self.keys.agent_id(key)
        if aid is None:
            return
        self.record(key, "presence/1", {"schema": "presence/1", "agent": aid,
                                        "alive": sample.kind == zenoh.SampleKind.PUT})

    @property
    def messages(self) -> int:
        return self._log.messages if self._log else 0

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except zenoh.ZError:
                pass
        self._subs = []
        with self._lock:
            if self._log is not None:
                self._log.close()
                self._log = None
