"""The console's HTTP server under hostile local clients (issue 15, finding 7): slow clients,
bodies that never come, deep JSON, thousands of event streams, the localhost origin; the
console and the Zenoh router beside it in the same process must keep serving."""

from __future__ import annotations

import json
import resource
import select
import socket
import subprocess
import sys
import time

import msgpack
import pytest
import zenoh
from coalition_agent import client_config
from support.fleet import ARRIVAL_QUIET_S, ROOT, free_port, subscribed, wait
from support.fleet import SITED_TASKS as TASKS

from coalition_fleet.console.http_api import HttpLimits
from coalition_fleet.console.server import Console
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.demo import robotarium_library
from coalition_fleet.protocol import Keys

LIBRARY = robotarium_library()
KEYS = Keys("robotarium")


@pytest.fixture
def bus():
    """A coordinator with its embedded router, in this process like the console."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([ep]), debounce_s=0.02,
                     settle_quiet_s=ARRIVAL_QUIET_S):
        yield ep


def http(console: Console, method: str, path: str, body: bytes = b"",
         headers: dict[str, str] | None = None) -> tuple[int, dict]:
    """One request on a fresh connection; (status, JSON body)."""
    head = {"Host": f"127.0.0.1:{console.port}", "Content-Length": str(len(body)),
            "Connection": "close", **(headers or {})}
    with socket.create_connection(("127.0.0.1", console.port), timeout=30) as s:
        s.sendall(f"{method} {path} HTTP/1.1\r\n".encode()
                  + "".join(f"{k}: {v}\r\n" for k, v in head.items()).encode() + b"\r\n" + body)
        reply = b""
        while chunk := s.recv(1 << 16):
            reply += chunk
    status = int(reply.split(b" ", 2)[1])
    return status, json.loads(reply.split(b"\r\n\r\n", 1)[1] or b"null")


def line_from(proc: subprocess.Popen, timeout: float = 120.0) -> str:
    """The child's next line; a child that says nothing fails the test instead of hanging it."""
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    assert ready, f"no line from {proc.args} in {timeout} s"
    return proc.stdout.readline().strip()


def closed_by_peer(s: socket.socket) -> bool:
    try:
        return s.recv(1) == b""
    except (ConnectionResetError, TimeoutError):
        return True


@pytest.mark.slow
def test_slow_clients_lost_bodies_and_deep_json_leave_the_console_and_router_serving(bus):
    limits = HttpLimits(max_connections=64, header_timeout_s=1.0, body_timeout_s=1.0)
    with Console("robotarium", [bus], limits=limits) as console:
        # 300 slow-loris connections: request lines that never end, far over the 64 allowed
        loris = []
        for _ in range(300):
            s = socket.create_connection(("127.0.0.1", console.port))
            s.sendall(b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1")
            loris.append(s)
        status, state = http(console, "GET", "/api/state")
        assert status == 200 and state["fleet"] == "robotarium"
        # the limit held: newcomers took the places of connections in no request (how many
        # depends on how many the 1 s header timeout had closed first)
        assert console.http.evicted_connections >= 1
        assert len(console.http._idle) + len(console.http._busy) <= 64
        # the newest of them are closed by the header timeout, not left open
        for s in loris[-10:]:
            s.settimeout(30)
            assert closed_by_peer(s)
        for s in loris:
            s.close()

        # a body that is declared but never sent: a one-line refusal once the timeout passes
        with socket.create_connection(("127.0.0.1", console.port), timeout=30) as s:
            s.sendall(f"POST /api/demonstration HTTP/1.1\r\nHost: 127.0.0.1:{console.port}\r\n"
                      "Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n{".encode())
            reply = s.recv(1 << 16)
        assert b" 400 " in reply.split(b"\r\n", 1)[0] and b"did not arrive" in reply

        # 60,000 levels of JSON: refused in one line, no RecursionError
        status, reply = http(console, "POST", "/api/demonstration", b"[" * 60_000)
        assert status == 400 and reply["error"] == "the body is nested too deeply"
        status, reply = http(console, "POST", "/api/demonstration", b"x" * (64 * 1024 + 1))
        assert status == 400 and "bytes" in reply["error"]

        # a page opened as http://localhost:PORT may post (the refusal is about the counts)
        local = {"Host": f"localhost:{console.port}", "Origin": f"http://localhost:{console.port}"}
        body = json.dumps({"assignment": {"move_debris": {"ground": 999}}}).encode()
        status, reply = http(console, "POST", "/api/demonstration", body, local)
        assert status == 400, reply
        status, _ = http(console, "POST", "/api/demonstration", body,
                         {"Origin": "http://evil.example"})
        assert status == 403
        assert console.rejections.total == 4  # the lost body, the depth, the size, the counts

        # the router beside the console still takes new sessions
        with zenoh.open(client_config([bus])) as s:
            assert subscribed(s, KEYS.agent("ground-1", "advertisement"))


@pytest.mark.slow
def test_two_thousand_event_streams_each_get_every_change_and_the_console_serves_on(bus):
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and hard < 6000:
        pytest.skip(f"2,000 streams need 6,000 descriptors; this machine allows {hard}")
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, 6000), hard))
    try:
        with Console("robotarium", [bus]) as console, \
                zenoh.open(client_config([bus])) as robot:
            crowd = subprocess.Popen(
                [sys.executable, str(ROOT / "tests/support/event_streams.py"), "127.0.0.1",
                 str(console.port), "2000"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                text=True)
            try:
                assert line_from(crowd) == "min 1"  # every stream has its first snapshot
                cpu = time.process_time()
                assert console.http.streams == 2000
                status, _ = http(console, "GET", "/api/state")
                assert status == 200
                # one change: a robot comes; every stream must be sent the new snapshot
                version = console.version
                robot.put(KEYS.agent("ground-1", "advertisement"), msgpack.packb(
                    {"schema": "advertisement/1", "id": "ground-1", "species": "ground",
                     "traits": {"payload_lb": 10.0}}))
                assert wait(lambda: console.version > version)
                assert line_from(crowd) == "min 2"  # every stream has been sent the change
                print(f"console process CPU while 2,000 streams got one change: "
                      f"{time.process_time() - cpu:.2f} s")
            finally:
                crowd.kill()
                crowd.wait()
            with zenoh.open(client_config([bus])) as s:  # the router still serves
                assert subscribed(s, KEYS.agent("ground-2", "advertisement"))
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
