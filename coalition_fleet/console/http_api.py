"""The console's HTTP face: aiohttp on an event loop of its own, in front of a `Console`.

Why aiohttp and one loop: a page's event stream, a slow client or a body that never arrives
costs a coroutine and a descriptor, never a thread; the limits below keep even those bounded,
so a hostile local client cannot take descriptors from the Zenoh router that may share the
process (issue 15: ~960 held connections once stopped both).

Limits (`HttpLimits`, docs/console.md "Limits"):
- connections: at most `max_connections`, and never more than half the descriptors the
  process may open.  At the limit a newcomer takes the place of the oldest connection that is
  not in a request (one still sending its headers, or idle between requests); if every
  connection is in a request, the newcomer gets 503 and is closed.  So slow clients cannot
  shut a page out, and requests in flight are never cut;
- a connection must complete its request line and headers within `header_timeout_s`, and an
  idle kept-alive one is closed after it too (aiohttp's keep-alive timer, armed at accept);
- a POST body: at most `max_body` bytes, read within `body_timeout_s`;
- event streams: at most `max_streams`, and three quarters of the connections; all share one
  encoded snapshot per version, and one encoded delta per pair of versions (the last
  HISTORY snapshots are kept for them);
- demonstrations: `demonstrations_at_once` in flight (each asks the coordinator), others 503;
- task requests (submit, cancel): `task_requests_per_s` a second, in bursts of as many,
  others 429; `task_requests_at_once` in flight (each is a query to the coordinator, which
  checks it and rations requests of its own), others 503.
"""

from __future__ import annotations

import asyncio
import json
import logging
import resource
import socket
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from aiohttp import web

from coalition_fleet.console import deltas

if TYPE_CHECKING:
    from coalition_fleet.console.server import Console

log = logging.getLogger("coalition_fleet.console.http_api")
STREAM_EVERY_S = 0.1  # at most ten updates a second per page
HISTORY = 16  # snapshots kept for deltas; a page further behind gets a whole snapshot
KEEPALIVE_COMMENT_S = 15.0  # a comment on an idle stream keeps proxies from timing it out
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml"}
HEADERS = {"Cache-Control": "no-store", "X-Content-Type-Options": "nosniff",
           "Content-Security-Policy": "default-src 'self'"}
BUSY = (b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n"
        b"Connection: close\r\nContent-Length: 42\r\n\r\n"
        b'{"error": "too many connections, retry"}\r\n')


@dataclass(frozen=True)
class HttpLimits:
    """What one console's HTTP server holds at most (module docstring)."""

    max_connections: int = 4096
    max_streams: int = 2500
    header_timeout_s: float = 10.0
    body_timeout_s: float = 5.0
    max_body: int = 64 * 1024
    demonstrations_at_once: int = 4
    task_requests_per_s: float = 5.0
    task_requests_at_once: int = 4


def connection_limit(wanted: int) -> int:
    """`wanted`, but at most half of this process's descriptor limit (the rest stay for the
    Zenoh session or router and the files of the process)."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    return max(1, min(wanted, soft // 2)) if soft != resource.RLIM_INFINITY else wanted


def raise_descriptor_limit(wanted: int = 65536) -> int:
    """Raise this process's soft descriptor limit towards its hard one (a server's usual
    first step: many systems start processes at 1,024 while allowing far more); returns it."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = wanted if hard == resource.RLIM_INFINITY else min(wanted, hard)
    if soft != resource.RLIM_INFINITY and soft < target:
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
        soft = target
    return soft


class Unanswered(Exception):
    """No coordinator answered a task request (none is up, or it is too busy to): 503."""


class _Refusal(asyncio.Protocol):
    """A connection over the limit: one 503 and the socket is closed, nothing is read."""

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        transport.write(BUSY)  # type: ignore[attr-defined]
        transport.close()


class _Connection(web.RequestHandler):
    """aiohttp's handler of one connection, reported to the HttpApi as it opens and closes:
    counted when it is created, so a burst accepted in one turn of the loop counts too."""

    def __init__(self, api: HttpApi, manager: web.Server, **kwargs) -> None:
        super().__init__(manager, **kwargs)
        self.api = api
        self.evicted = False  # possibly before its connection_made: closed there
        api._idle[self] = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)
        if self.evicted:
            transport.close()

    def force_close(self) -> None:
        """aiohttp's keep-alive timer only stops the handler; the socket must close too."""
        super().force_close()
        if self.transport is not None:
            self.transport.close()

    def connection_lost(self, exc: BaseException | None) -> None:
        self.api._idle.pop(self, None)
        self.api._busy.discard(self)
        super().connection_lost(exc)


class HttpApi:
    """Serves one console on (host, port): the page, its snapshot, its event stream and the
    demonstration route (routes in coalition_fleet.console.server's docstring)."""

    def __init__(self, console: Console, host: str, port: int,
                 limits: HttpLimits | None = None) -> None:
        self.console = console
        self.host, self.port = host, port
        self.limits = limits or HttpLimits()
        self.refused_connections = 0  # 503 at accept: every connection was in a request
        self.evicted_connections = 0  # closed to make room: they were in no request
        self.streams = 0
        # the open connections: in no request (oldest idle first), or in one
        self._idle: dict[_Connection, None] = {}
        self._busy: set[_Connection] = set()
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._changed: asyncio.Event | None = None
        self._wake_pending = False
        self._encoded: tuple[int, bytes] = (-1, b"")
        self._history: OrderedDict[int, dict] = OrderedDict()  # version → snapshot
        self._deltas: dict[tuple[int, int], bytes] = {}  # (from, to) → encoded delta
        self._failure: BaseException | None = None
        self.clock = time.monotonic  # the task requests' bucket's (a test may hold it still)
        self.task_allowance = self.limits.task_requests_per_s  # a token bucket (the loop's)
        self._task_allowed_at = self.clock()

    # ------------------------------------------------------------------ lifecycle
    def bind(self) -> int:
        """Take the port now, so that a taken one fails before anything else is opened."""
        sock = socket.create_server((self.host, self.port), backlog=512)
        sock.setblocking(False)
        self._sock, self.port = sock, sock.getsockname()[1]
        return self.port

    def start(self) -> None:
        if self._sock is None:
            self.bind()
        self._loop = asyncio.new_event_loop()
        ready = threading.Event()
        self._thread = threading.Thread(target=self._serve, args=(ready,), daemon=True,
                                        name="console-http")
        self._thread.start()
        ready.wait()
        if self._failure is not None:
            raise self._failure

    def close(self) -> None:
        loop = self._loop
        if loop is None or self._thread is None:
            if self._sock is not None:
                self._sock.close()
            return
        if loop.is_running():
            asyncio.run_coroutine_threadsafe(self._shutdown(), loop).result(timeout=10)
            loop.call_soon_threadsafe(loop.stop)
        self._thread.join(timeout=10)
        self._loop = self._thread = None

    def changed(self) -> None:
        """From any thread: the console's state moved on (coalesced: one wake-up per turn of
        the loop however many changes came)."""
        loop = self._loop
        if loop is None or self._wake_pending:
            return
        self._wake_pending = True
        try:
            loop.call_soon_threadsafe(self._wake)
        except RuntimeError:  # the loop closed
            pass

    def _wake(self) -> None:
        self._wake_pending = False
        if self._changed is not None:
            self._changed.set()
            self._changed = asyncio.Event()  # waiters hold the old, set one

    # ------------------------------------------------------------------ the loop's thread
    def _serve(self, ready: threading.Event) -> None:
        loop = self._loop
        assert loop is not None and self._sock is not None
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._setup())
        except BaseException as exc:  # noqa: BLE001 (handed to start's caller)
            self._failure = exc
            ready.set()
            loop.close()
            return
        ready.set()
        try:
            loop.run_forever()
        finally:
            loop.close()

    async def _setup(self) -> None:
        self._changed = asyncio.Event()
        lim = self.limits
        self._demonstrating = asyncio.Semaphore(lim.demonstrations_at_once)
        app = web.Application(client_max_size=lim.max_body, middlewares=[self._guard])
        app.router.add_get("/api/state", self._state)
        app.router.add_get("/api/events", self._events)
        self._tasking = asyncio.Semaphore(lim.task_requests_at_once)
        app.router.add_post("/api/demonstration", self._demonstration)
        app.router.add_post("/api/tasks", self._submit_task)
        app.router.add_post("/api/tasks/cancel", self._cancel_task)
        app.router.add_get("/{name:[^/]*}", self._asset)
        self._runner = web.AppRunner(app, access_log=None, shutdown_timeout=1.0,
                                     handler_cancellation=True,
                                     keepalive_timeout=lim.header_timeout_s)
        await self._runner.setup()
        server = self._runner.server
        assert server is not None
        self.connection_limit = limit = connection_limit(lim.max_connections)
        self.stream_limit = min(lim.max_streams, limit * 3 // 4)

        loop = asyncio.get_running_loop()

        def accept() -> asyncio.Protocol:
            if len(self._idle) + len(self._busy) >= limit and not self._evict():
                self.refused_connections += 1
                return _Refusal()
            return _Connection(self, server, loop=loop, keepalive_timeout=lim.header_timeout_s,
                               access_log=None)

        self._server = await loop.create_server(accept, sock=self._sock, backlog=512)

    def _evict(self) -> bool:
        """Close the connection longest in no request, if there is one."""
        if not self._idle:
            return False
        oldest = next(iter(self._idle))
        del self._idle[oldest]  # its place goes to the newcomer now
        oldest.evicted = True
        oldest.force_close()
        self.evicted_connections += 1
        return True

    async def _shutdown(self) -> None:
        self._server.close()
        if self._changed is not None:
            self._changed.set()  # streams see the console stopping
        await self._runner.cleanup()

    # ------------------------------------------------------------------ requests
    @web.middleware
    async def _guard(self, request: web.Request, handler) -> web.StreamResponse:
        """DNS rebinding: a page whose own name resolves to 127.0.0.1 names itself in Host;
        only our own address (or localhost) is served.  Every reply gets HEADERS."""
        hosts = {f"{self.host}:{self.port}", f"localhost:{self.port}",
                 f"127.0.0.1:{self.port}"}
        if request.headers.get("Host") not in hosts:
            return self._json(403, {"error": "requests for another host are not accepted"})
        conn = request.protocol
        if conn in self._idle:  # open, and not evicted meanwhile
            del self._idle[conn]
            self._busy.add(conn)
        try:
            response = await handler(request)
        except web.HTTPException as exc:
            reason = exc.reason if exc.status != 404 else f"no {request.path}"
            return self._json(exc.status, {"error": reason})
        finally:
            if conn in self._busy:  # still open: idle again, the newest idle
                self._busy.discard(conn)
                self._idle[conn] = None
        response.headers.update(HEADERS)
        return response

    @staticmethod
    def _json(code: int, obj) -> web.Response:
        return web.Response(status=code, body=json.dumps(obj, default=float).encode(),
                            content_type="application/json", headers=HEADERS)

    def _snapshot(self) -> tuple[int, bytes]:
        """The snapshot, encoded once per version for every page that asks (and kept, the
        last HISTORY of them, for the deltas of pages that have an older one)."""
        version = self.console.version
        if self._encoded[0] != version:
            snap = self.console.snapshot()
            self._encoded = (snap["version"], json.dumps(snap, default=float).encode())
            self._history[snap["version"]] = snap
            while len(self._history) > HISTORY:
                gone, _ = self._history.popitem(last=False)
                for pair in [p for p in self._deltas if p[0] == gone]:
                    del self._deltas[pair]
        return self._encoded

    def _delta(self, since: int) -> tuple[int, bytes, bool]:
        """(version, data, whole) for a page that has version `since`: the delta from it, or
        the whole snapshot when `since` is no longer kept.  Each delta is computed once for
        every page at the same version.  A delta with nothing in it is still sent (some
        forty bytes): the page's next delta starts from its version."""
        version, data = self._snapshot()
        if since not in self._history:
            return version, data, True
        pair = (since, version)
        if pair not in self._deltas:
            d = deltas.diff(self._history[since], self._history[version])
            self._deltas[pair] = json.dumps(d, default=float).encode()
        return version, self._deltas[pair], False

    async def _state(self, request: web.Request) -> web.Response:
        return web.Response(body=self._snapshot()[1], content_type="application/json")

    async def _asset(self, request: web.Request) -> web.Response:
        name = request.match_info["name"] or "index.html"
        assets: Path = self.console.assets
        served = {p.name for p in assets.iterdir() if p.suffix in CONTENT_TYPES}
        if name not in served:  # only the page's own files, never a path
            return self._json(404, {"error": f"no {request.path}"})
        return web.Response(body=(assets / name).read_bytes(),
                            headers={"Content-Type": CONTENT_TYPES[Path(name).suffix]})

    async def _events(self, request: web.Request) -> web.StreamResponse:
        if self.streams >= self.stream_limit:
            return self._json(503, {"error": f"at most {self.stream_limit} event streams"})
        self.streams += 1
        try:
            response = web.StreamResponse(headers={"Content-Type": "text/event-stream",
                                                   **HEADERS})
            await response.prepare(request)
            seen = -1
            while not self.console.stopped:
                changed = self._changed
                assert changed is not None
                if self.console.version == seen:
                    try:
                        await asyncio.wait_for(changed.wait(), KEEPALIVE_COMMENT_S)
                    except TimeoutError:
                        await response.write(b": still here\n\n")
                    continue
                seen = await self._send(response, seen)
                await asyncio.sleep(STREAM_EVERY_S)
            # stopping: the last state (a coordinator seen stopping, say), then a `closed`
            # event, so the page shows a console that stopped, not one it cannot reach
            if self.console.version != seen:
                await self._send(response, seen)
            await response.write(b"event: closed\ndata: {}\n\n")
            return response
        except ConnectionResetError:  # the page went away
            return web.Response()
        finally:
            self.streams -= 1

    async def _send(self, response: web.StreamResponse, seen: int) -> int:
        """What a page at version `seen` lacks (a delta, or a snapshot); its new version."""
        version, data, whole = self._delta(seen)
        await response.write((b"event: snapshot\ndata: " if whole
                              else b"event: delta\ndata: ") + data + b"\n\n")
        return version

    def _foreign(self, request: web.Request) -> web.Response | None:
        """A POST from another site's page (its `Origin` is not ours): 403, or None."""
        host = request.headers.get("Host")
        origin = request.headers.get("Origin")
        if origin is not None and origin != f"http://{host}":
            return self._json(403, {"error": f"requests from {origin} are not accepted"})
        return None

    async def _body(self, request: web.Request):
        """A POST's JSON body, bounded before it is read (ValueError, one line)."""
        lim = self.limits
        if not 0 < (request.content_length or 0) <= lim.max_body:
            raise ValueError(f"a body of 1 to {lim.max_body} bytes is needed")
        try:
            raw = await asyncio.wait_for(request.read(), lim.body_timeout_s)
        except TimeoutError:
            raise ValueError(f"the body did not arrive within {lim.body_timeout_s:g} s") \
                from None
        try:
            return json.loads(raw)
        except RecursionError:
            raise ValueError("the body is nested too deeply") from None

    async def _demonstration(self, request: web.Request) -> web.Response:
        foreign = self._foreign(request)
        if foreign is not None:
            return foreign
        try:
            body = await self._body(request)
            if self._demonstrating.locked():
                return self._json(503, {"error": "busy with other demonstrations, retry"})
            async with self._demonstrating:  # the coordinator is asked: not on the loop
                reply = await asyncio.get_running_loop().run_in_executor(
                    None, self.console.demonstrate, body)
        except (ValueError, TypeError, KeyError) as exc:
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            self.console.refuse("console/demonstration", reason)
            return self._json(400, {"error": reason})
        return self._json(200, reply)

    async def _submit_task(self, request: web.Request) -> web.Response:
        return await self._task_request(request, "console/tasks", self.console.submit_task)

    async def _cancel_task(self, request: web.Request) -> web.Response:
        return await self._task_request(request, "console/tasks/cancel",
                                        self.console.cancel_task)

    def _take_allowance(self) -> bool:
        """One task request's token, if the bucket (task_requests_per_s) has one."""
        rate = self.limits.task_requests_per_s
        now = self.clock()
        self.task_allowance = min(rate, self.task_allowance +
                                  max(0.0, now - self._task_allowed_at) * rate)
        self._task_allowed_at = now
        if self.task_allowance < 1.0:
            return False
        self.task_allowance -= 1.0
        return True

    async def _task_request(self, request: web.Request, key: str, send) -> web.Response:
        """A submit or cancel: checked here for origin, size, rate and load, then sent to
        the coordinator as a query (`send`, on an executor thread: it waits for the reply);
        200 and the task's task_state/1, or its one-line refusal: 400 the coordinator's (or
        a bad body), 429 too many, 503 busy or no coordinator.  Refusals are counted."""
        foreign = self._foreign(request)
        if foreign is not None:
            return foreign
        code = 400
        try:
            if request.content_type != "application/json":
                raise ValueError("a task request's Content-Type is application/json")
            if not self._take_allowance():
                code = 429
                raise ValueError(f"at most {self.limits.task_requests_per_s:g} task requests "
                                 "a second, retry")
            body = await self._body(request)
            if self._tasking.locked():
                code = 503
                raise ValueError("busy with other task requests, retry")
            async with self._tasking:
                reply = await asyncio.get_running_loop().run_in_executor(None, send, body)
        except Unanswered as exc:
            code, reason = 503, str(exc)
        except (ValueError, TypeError, KeyError) as exc:
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        else:
            return self._json(200, reply)
        self.console.refuse(key, reason)
        return self._json(code, {"error": reason})
