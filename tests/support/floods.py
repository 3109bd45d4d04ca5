"""Floods from inside the permitted space (issue 39): a coordinator in a process of its own,
with the shipped secure router embedded, and robots that flood their own keys.

The coordinator runs apart so that its resident memory (`/proc/<pid>/status`) is its own;
the flooder runs apart so that it never waits for the measuring process's interpreter lock.
Used by tests/test_floods.py and benchmarks/floods.py.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[2]
HERE = ROOT / "examples" / "security"
FLEET = "robotarium"


def configure(tmp: Path, name: str, port: int, changes: dict | None = None) -> Path:
    """The shipped `name` (examples/security) as zenoh reads it, on `port`, in `tmp`, with
    `changes` (a path → a value) made."""
    c = zenoh.Config.from_file(str(HERE / name))
    endpoints = json.dumps([f"tcp/127.0.0.1:{port}"])
    if c.get_json("mode") == '"router"':
        c.insert_json5("listen/endpoints", endpoints)
        c.insert_json5("transport/auth/usrpwd/dictionary_file",
                       json.dumps(str(HERE / "credentials.txt")))
    else:
        c.insert_json5("connect/endpoints", endpoints)
    for path, value in (changes or {}).items():
        c.insert_json5(path, json.dumps(value))
    out = tmp / f"{port}-{name}"
    out.write_text(str(c))
    return out


def rss_kib(pid: int) -> tuple[int, int]:
    """(VmRSS, VmHWM) of `pid` in KiB: now and the peak."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        name, _, value = line.partition(":")
        if name in ("VmRSS", "VmHWM"):
            fields[name] = int(value.split()[0])
    return fields["VmRSS"], fields["VmHWM"]


def _coordinator(config_file: str, ready, stop) -> None:
    import logging

    from coalition_fleet.coordinator import Coordinator, router_config

    from .fleet import LIBRARY, TASKS
    logging.basicConfig(level=logging.ERROR)
    with Coordinator(FLEET, TASKS, LIBRARY, router_config(config_file=config_file),
                     debounce_s=0.02, settle_quiet_s=0.2):
        ready.set()
        stop.wait()


class CoordinatorProcess:
    """The real `Coordinator` with the shipped secure router.json5 embedded, in a process."""

    def __init__(self, tmp: Path, port: int, changes: dict | None = None) -> None:
        ctx = mp.get_context("spawn")
        self.ready, self.stop = ctx.Event(), ctx.Event()
        self.proc = ctx.Process(target=_coordinator, daemon=True, args=(
            str(configure(tmp, "router.json5", port, changes)), self.ready, self.stop))

    def start(self, timeout: float = 60.0) -> CoordinatorProcess:
        self.proc.start()
        if not self.ready.wait(timeout):
            raise RuntimeError("the coordinator did not start")
        return self

    def rss_kib(self) -> tuple[int, int]:
        return rss_kib(self.proc.pid)

    def close(self) -> None:
        self.stop.set()
        self.proc.join(20)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()


def _flood(config_file: str, keys: list[str], payloads: list[bytes], count: int,
           seconds: float | None, token: str | None, declare: bool, done) -> None:
    s = zenoh.open(zenoh.Config.from_file(config_file))
    alive = None
    try:
        if token is not None:  # present, as a robot is: its liveliness token up
            alive = s.liveliness().declare_token(token)  # kept: undeclared when dropped
            time.sleep(0.5)  # seen by the coordinator before the flood (a sender's pause)
        block = zenoh.CongestionControl.BLOCK
        if declare:
            puts = [s.declare_publisher(k, congestion_control=block).put for k in keys]
        else:  # a put on each key, undeclared (many keys: made-up ids)
            puts = [lambda p, k=k: s.put(k, p, congestion_control=block) for k in keys]
        end = None if seconds is None else time.monotonic() + seconds
        i = 0
        while i < count and (end is None or time.monotonic() < end):
            puts[i % len(puts)](payloads[i % len(payloads)])
            i += 1
        done.put(i)
        del alive
    finally:
        s.close()


def flood(config_file: Path, keys: list[str], payloads: list[bytes], count: int,
          seconds: float | None = None, token: str | None = None, declare: bool = True):
    """Start a process that puts `count` messages (or as many as it can in `seconds`),
    `payloads` in turn, on `keys` in turn, as fast as the link takes them (declared
    publishers, congestion control BLOCK: none is dropped on the sender's side); returns
    (process, queue): the queue gets the count once all were put.  `token`: a liveliness
    token the flooder declares first (a present robot floods)."""
    ctx = mp.get_context("spawn")
    done = ctx.Queue()
    proc = ctx.Process(target=_flood, daemon=True,
                       args=(str(config_file), keys, payloads, count, seconds, token, declare,
                             done))
    proc.start()
    return proc, done


def ask_status(session: zenoh.Session, key: str, timeout: float) -> tuple[dict | None, float]:
    """The coordinator's status and how long the answer took (None: none came)."""
    t0 = time.monotonic()
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes()), time.monotonic() - t0
    return None, time.monotonic() - t0
