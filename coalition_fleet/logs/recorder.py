"""Flight recorder: every message of a fleet's bus into MCAP files that open in Foxglove.

One channel per key expression (topic = the key), the message type's JSON Schema registered
with schema encoding `jsonschema`, messages re-encoded as `json`.  Presence changes
(liveliness) are written as `presence/1` messages on the agent's `.../alive` key.  Every
robot's `pose/1` and every task site of a `task_set/1` is also written as a
`foxglove.LocationFix` on `/fleet/<fleet>/robot/<id>/location` or
`/fleet/<fleet>/task/<name>/location` (`coalition_fleet.location_fix`, the same messages the
live Foxglove server sends), so the log draws on Foxglove's Map panel.  Files are
chunked and zstd-compressed; they rotate by size or duration, and when one holds
MAX_CHANNELS channels (MCAP's ids are 16 bits); metadata records name the
fleet, the software version and whatever the caller adds (strategy library, task set).

A file is finished (summary and index written) by `close()`.  If the process dies first,
every chunk already written is still readable by the standard streaming readers, and
`coalition_fleet.logs.reading.recover` rewrites what survived into a well-formed file.
Durability: the header and metadata are written and fsynced when a file opens, and the
chunk in progress is closed, written and fsynced at most `flush_s` (default 1 s) after its
first message, or when it reaches CHUNK_BYTES.  A killed recorder (SIGKILL, power loss once
the fsync returned) loses at most the last `flush_s` of messages (issue 16).

A write that fails (a full disk, a quota, a file too large) stops the recording: the error
is handed once to `on_error` (or logged, without one), `error` holds it as one line, later
messages are counted in `dropped` and not written, and what the file already holds stays
readable (`recover` rewrites it whole).  The CLI's `record` then exits 2; a coordinator that records
notes it in its status and plans on.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import zenoh
from coalition_agent.inbox import Closed, Empty, Inbox
from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer
from mcap.writer import CompressionType, Writer

from coalition_fleet import __version__, location_fix
from coalition_fleet.allocation.documents import bundled
from coalition_fleet.location_fix import Located
from coalition_fleet.protocol import MESSAGES, Inbound, Keys, Rejected, Rejections, message_type

log = logging.getLogger("coalition_fleet.logs.recorder")
CHUNK_BYTES = 64 * 1024  # a chunk is what survives a crash: keep them small
FLUSH_S = 1.0  # ... and it is closed this long after its first message at the latest
LOCATED = frozenset({"pose/1", "task_set/1"})  # messages that also say where things are
MAX_QUEUED = 100_000  # samples waiting for the writer thread; beyond: dropped, counted
# channels in one file: MCAP's channel ids are uint16 (65,535), and 40,000 made-up ids' poses
# once passed that, so that every new topic failed (7,286 tracebacks, nothing more recorded).
# A file that has this many goes on in the next file (`channel_rotations`)
MAX_CHANNELS = 60_000
MCAP_MAGIC = b"\x89MCAP0\r\n"  # a file's first and last bytes (the MCAP spec)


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
        self.unflushed = 0  # messages written since the last flush
        self.first_unflushed = 0.0  # when the first of them was written (monotonic)
        self.good = 0  # the file's length as of the last flush: whole records up to there
        self.flush()  # the header and metadata are on disk before the first message

    def full_for(self, topic: str, max_channels: int = MAX_CHANNELS) -> bool:
        """Whether `topic` would need a channel this file has no room for."""
        return topic not in self._channels and len(self._channels) >= max_channels

    def flush(self) -> None:
        """Close the chunk in progress and put everything written so far on disk: a reader
        (or `recover`) of a killed recorder's file gets every message up to here."""
        self._writer.flush()
        self._file.flush()
        os.fsync(self._file.fileno())
        self.unflushed = 0
        self.good = self._file.tell()

    def write(self, key: str, tag: str, message: dict, log_time_ns: int,
              data: bytes | None = None) -> bytes:
        """Log one message (or its already encoded JSON `data`); returns the JSON bytes."""
        kind = MESSAGES[tag]
        return self._write(key, kind, kind, {"message_type": tag}, message, log_time_ns, data)

    def write_located(self, located: Located, log_time_ns: int) -> bytes:
        """Log one LocationFix on its own topic (`coalition_fleet.location_fix`), under the
        schema name Foxglove's Map panel looks for."""
        return self._write(located.topic, location_fix.SCHEMA_NAME, location_fix.KIND,
                           {"message_type": location_fix.SCHEMA_NAME,
                            "source": located.source}, located.message, log_time_ns)

    def _write(self, topic: str, schema_name: str, kind: str, metadata: dict[str, str],
               message: dict, log_time_ns: int, data: bytes | None = None) -> bytes:
        if schema_name not in self._schemas:
            self._schemas[schema_name] = self._writer.register_schema(
                name=schema_name, encoding="jsonschema",
                data=json.dumps(bundled(kind)).encode())  # self-contained: no file beside
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schemas[schema_name],
                metadata=metadata)
        if data is None:
            data = json.dumps(message, separators=(",", ":")).encode()
        self._writer.add_message(self._channels[topic], log_time=log_time_ns, data=data,
                                 publish_time=log_time_ns)
        if not self.unflushed:
            self.first_unflushed = time.monotonic()
        self.unflushed += 1
        self.messages += 1
        self.bytes += len(data)
        return data

    def close(self) -> None:
        self._writer.finish()
        self._file.close()

    def abandon(self) -> None:
        """Close the file after a failed write, as a file the mcap library opens: cut back
        to the last flush (whole chunks), then a DataEnd, a Footer without a summary and the
        closing magic, in the room the cut freed.  A file cut mid-chunk opened in `log info`
        and `log recover` only, not in the mcap library (issue 39).  If even that tail does
        not fit, the file stays cut at the last flush (`recover` still reads it)."""
        try:
            self._file.close()
        except OSError:
            pass  # the buffered tail cannot be written either
        builder = RecordBuilder()
        DataEnd(data_section_crc=0).write(builder)
        Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
        tail = builder.end() + MCAP_MAGIC
        try:
            fd = os.open(self.path, os.O_WRONLY)
        except OSError:
            return
        try:
            os.ftruncate(fd, self.good)
            os.pwrite(fd, tail, self.good)
            os.fsync(fd)
        except OSError:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, self.good)
        finally:
            os.close(fd)


class Recorder:
    """Subscribe to one fleet's keys and write them to MCAP (see module docstring)."""

    def __init__(self, session: zenoh.Session, fleet: str, out: str | Path, *,
                 rotate_bytes: int | None = None, rotate_s: float | None = None,
                 metadata: dict[str, dict[str, str]] | None = None,
                 on_error: Callable[[str], None] | None = None,
                 flush_s: float = FLUSH_S, max_channels: int = MAX_CHANNELS) -> None:
        if not 0.0 < flush_s <= 3600.0:
            raise ValueError(f"flush period must be in (0, 3600] s, got {flush_s:g}")
        self.session = session
        self.flush_s = flush_s
        self.keys = Keys(fleet)
        self.out = Path(out)
        self.rotate_bytes, self.rotate_s = rotate_bytes, rotate_s
        if not 1 <= max_channels <= MAX_CHANNELS:
            raise ValueError(f"max_channels must be 1 to {MAX_CHANNELS}, got {max_channels}")
        self.max_channels = max_channels
        self.channel_rotations = 0  # files ended because they had max_channels channels
        self.metadata = {"fleet": {"name": fleet, "software": f"coalition-fleet {__version__}"},
                         **(metadata or {})}
        self.rejections = Rejections()
        self.inbound = Inbound(self.keys, self.rejections)  # used by the writer thread only
        self.files: list[Path] = []
        self._lock = threading.Lock()
        self._log: McapLog | None = None
        self._subs: list = []
        self._last: dict[str, tuple[bytes, bytes]] = {}  # key → (last payload, its JSON)
        self._inbox = Inbox(MAX_QUEUED)  # what the callbacks received, in order
        self.recorded: dict[str, int] = {}  # message type → messages written (all files)
        self._writer: threading.Thread | None = None
        self.on_error = on_error
        self.error: str | None = None  # why recording stopped (one line), None while it runs
        self.dropped = 0  # messages received after it stopped
        self._book: tuple[tuple[int, int], bytes] | None = None  # the newest task_book/1

    def _path(self) -> Path:
        if not self.rotate_bytes and not self.rotate_s and not self.files:
            return self.out  # a single file, until it runs out of channels
        return self.out.with_name(f"{self.out.stem}-{len(self.files):04d}{self.out.suffix}")

    def start(self) -> Recorder:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._open()
        base, put = self.keys.base, self._inbox.put
        # the callbacks only stamp the time and enqueue; the writer thread checks, encodes,
        # compresses and writes
        self._writer = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._writer.start()
        self._subs = [
            self.session.declare_subscriber(f"{base}/**", lambda sample: put(
                (self._on_sample, str(sample.key_expr), sample.payload.to_bytes(),
                 sample.kind == zenoh.SampleKind.PUT, time.time_ns()))),
            self.session.liveliness().declare_subscriber(
                self.keys.agents("alive"), lambda sample: put(
                    (self._on_presence, str(sample.key_expr),
                     sample.kind == zenoh.SampleKind.PUT, time.time_ns())), history=True),
            # the task book's copy of last resort (docs/protocol.md, "Durable tasks")
            self.session.declare_queryable(self.keys.book, lambda query: put(
                (self._on_book_query, query))),
        ]
        return self

    def _run(self) -> None:
        while True:
            try:
                item = self._inbox.get(timeout=self._until_flush())
            except Empty:
                item = ()
            except Closed:  # close(): everything received before is written
                return
            if item:
                handler, *args = item
                try:
                    handler(*args)
                except Exception:  # one message must not stop the log
                    log.exception("recording failed")
            self._flush_if_due()

    def _until_flush(self) -> float | None:
        """How long the writer may wait for the next message (None: until one comes)."""
        lg = self._log
        if lg is None or not lg.unflushed:
            return None
        return max(0.0, lg.first_unflushed + self.flush_s - time.monotonic())

    def _flush_if_due(self) -> None:
        with self._lock:
            lg = self._log
            if lg is None or not lg.unflushed or \
                    time.monotonic() < lg.first_unflushed + self.flush_s:
                return
            try:
                lg.flush()
            except OSError as exc:
                self._stopped(exc)

    def _open(self) -> None:
        path = self._path()
        self._log = McapLog(path, self.metadata)
        self.files.append(path)

    def _room_for(self, topic: str) -> None:
        """Go on in a new file if this one has no channel left for `topic`."""
        if self._log.full_for(topic, self.max_channels):
            self._log.close()
            self._open()
            self.channel_rotations += 1

    def _rotate_if_due(self) -> None:
        lg = self._log
        if (self.rotate_bytes and lg.bytes >= self.rotate_bytes) or \
                (self.rotate_s and time.monotonic() - lg.opened >= self.rotate_s):
            lg.close()
            self._open()

    def record(self, key: str, tag: str, message: dict | None, data: bytes | None = None,
               at_ns: int | None = None) -> bytes | None:
        """Write one message, logged at `at_ns` (when it was received; default now)."""
        with self._lock:
            if self.error is not None:
                self.dropped += 1
                return None
            if self._log is None:
                return None
            try:
                self._room_for(key)
                out = self._log.write(key, tag, message, at_ns or time.time_ns(), data)
                self.recorded[tag] = self.recorded.get(tag, 0) + 1
                self._rotate_if_due()
            except OSError as exc:
                self._stopped(exc)
                return None
            return out

    def record_located(self, located: list[Located], at_ns: int) -> None:
        """Write LocationFix messages (a robot's, or a task set's sites), logged at `at_ns`."""
        with self._lock:
            if self.error is not None:
                self.dropped += len(located)
                return
            for one in located:
                if self._log is None:
                    return
                try:
                    self._room_for(one.topic)
                    self._log.write_located(one, at_ns)
                    self.recorded[location_fix.SCHEMA_NAME] = \
                        self.recorded.get(location_fix.SCHEMA_NAME, 0) + 1
                    self._rotate_if_due()
                except OSError as exc:
                    self._stopped(exc)
                    return

    def _locate(self, key: str, tag: str, msg: dict, at_ns: int) -> list[Located]:
        """The LocationFix messages a pose or a task set implies (others: none); a task site
        the map cannot place is left out, counted as a rejection."""
        if tag == "pose/1":
            agent = self.keys.agent_id(key)
            return [location_fix.from_pose(self.keys.fleet, agent, msg, at_ns, key)]
        if tag != "task_set/1":
            return []
        out = []
        for task in msg["tasks"]:
            try:
                one = location_fix.site(self.keys.fleet, task, at_ns, key)
            except ValueError as exc:
                self.rejections.add(key, str(exc))
                continue
            if one is not None:
                out.append(one)
        return out

    def _stopped(self, exc: OSError) -> None:
        """A write failed: stop, once, keeping what the file holds (module docstring)."""
        where = self._log.path if self._log is not None else self.out
        kept = sum(self.recorded.values())
        self.error = (f"recording stopped: cannot write {where}: {exc.strerror or exc} "
                      f"({kept} messages recorded before)")
        self.dropped += 1
        if self._log is not None:
            self._log.abandon()
            self._log = None
        if self.on_error is not None:  # the owner reports it (once)
            self.on_error(self.error)
        else:
            log.error("%s", self.error)

    def _on_sample(self, key: str, payload: bytes, put: bool, at_ns: int) -> None:
        if not put:  # a delete carries no message
            return
        last = self._last.get(key)
        if last is not None and last[0] == payload:  # a repeat: checked and encoded before
            tag = message_type(key)
            if self.record(key, tag, None, last[1], at_ns) is not None and tag in LOCATED:
                self.record_located(self._locate(key, tag, json.loads(last[1]), at_ns), at_ns)
            return
        got = self.inbound.accept(key, payload)  # the log keeps what the bus meant, counted
        if isinstance(got, Rejected):  # not its garbage
            return
        tag, msg = got.TAG, got.to_message()
        if tag == "task_book/1":
            stamp = (msg["epoch"], msg["seq"])
            if self._book is None or stamp > self._book[0]:
                self._book = (stamp, payload)
        data = self.record(key, tag, msg, at_ns=at_ns)
        if data is not None:
            self._last[key] = (payload, data)
            if tag in LOCATED:
                self.record_located(self._locate(key, tag, msg, at_ns), at_ns)

    def _on_book_query(self, query) -> None:
        """A starting coordinator asks for the task book: the newest one heard, as it came
        (none heard yet: no reply, and the coordinator hears from the others)."""
        book = self._book
        try:
            with query:
                if book is not None:
                    query.reply(query.key_expr, book[1])
        except zenoh.ZError as exc:  # the querier left, or we are closing
            log.debug("task book reply not sent: %s", exc)

    def _on_presence(self, key: str, alive: bool, at_ns: int) -> None:
        aid = self.keys.agent_id(key)
        if aid is None:
            return
        self.record(key, "presence/1", {"schema": "presence/1", "agent": aid, "alive": alive},
                    at_ns=at_ns)

    def last(self, key: str) -> dict | None:
        """The last message written on `key` (None before any): what the log has reached."""
        entry = self._last.get(key)
        return json.loads(entry[1]) if entry else None

    @property
    def overflowed(self) -> int:
        """Samples lost because the writer thread was MAX_QUEUED behind (not in the log)."""
        return self._inbox.dropped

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
        if self._writer is not None:  # what was received is written before the file ends
            self._inbox.close()
            self._writer.join(timeout=30)
            self._writer = None
        with self._lock:
            if self._log is not None:
                try:
                    self._log.close()
                except OSError as exc:  # the summary did not fit: the chunks stay readable
                    self._stopped(exc)
                self._log = None
