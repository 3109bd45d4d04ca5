"""The operator console: a page on 127.0.0.1 that shows a fleet live from the bus, and takes
demonstrations from the operator.

A Zenoh client session follows the fleet (liveliness, advertisements, plans, coalitions, the
task set, mission events, demonstrations) and asks the coordinator for its status and its
strategy library; an HTTP server (aiohttp on one event loop, `http_api`, with bounded
connections, bodies and streams) serves the page from `operator/` and pushes a snapshot to
every page that opens, then only what changes, with server-sent events.
No CDN, no build step: the page is plain HTML, CSS and JavaScript.

    GET  /                  the page (operator/index.html, app.js, style.css)
    GET  /api/state         the snapshot (JSON)
    GET  /api/events        server-sent events: a `snapshot` event, then `delta` events
                            (console/deltas.py), at most ten a second
    POST /api/demonstration {"assignment": {task: {species: count}}, "operator": "..."}
    POST /api/tasks         a task request (schemas/task-request.schema.json), sent as a
                            query to the coordinator's `coordinator/tasks/submit`
    POST /api/tasks/cancel  {"name": TASK}, to `coordinator/tasks/cancel`

The task routes only carry requests to the coordinator's task service and its one-line
refusals back: the task book, its checks and its ids are the coordinator's alone.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from collections import deque
from collections.abc import Sequence
from importlib import resources
from pathlib import Path

import scipy.cluster.hierarchy as sch
import zenoh
from coalition_agent import client_config
from coalition_agent.inbox import Closed, Inbox
from coalition_agent.messages import (
    Advertisement,
    Demonstration,
    Explanation,
    Mission,
    Plan,
    Pose,
    TaskSet,
    TaskState,
)

from coalition_fleet.allocation.documents import one_line
from coalition_fleet.allocation.documents import schema as document_schema
from coalition_fleet.console.deltas import TIMELINE
from coalition_fleet.console.demonstration import demonstration_message
from coalition_fleet.console.http_api import HttpApi, HttpLimits, Unanswered
from coalition_fleet.protocol import Inbound, Keys, Rejected, Rejections, encode

log = logging.getLogger("coalition_fleet.console.server")
STATUS_EVERY_S = 1.0
MAX_AGENTS = 10_000  # rows in the fleet table (a fleet file's most); newcomers beyond: refused
POSE_FIELDS = ("lat", "lon", "alt", "heading_deg", "speed_m_s")
MISSION_EVENTS = ("online", "lost", "accepted", "cleared", "refused", "failed")
MAX_QUEUED = 100_000  # what the Zenoh callbacks received, waiting for the console's thread
MAX_TASK_LIVES = 1_000  # tasks whose life is kept (the live ones, then the newest ended)
TASK_QUERY_S = 5.0  # a task request's wait for the coordinator's answer
ENDED = ("completed", "failed", "cancelled")


def task_service() -> dict:
    """What the page's task form offers, read from the service's own schema
    (schemas/task-request.schema.json): its priorities and default, so a priority added to
    the schema appears in the form with no change to the page; its bounds, as hints."""
    props = document_schema("task-request")["properties"]
    priority = props["priority"]
    return {"priorities": list(priority["enum"]),
            "default_priority": priority.get("default", priority["enum"][0]),
            "max_strategies": props["strategies"]["maxItems"],
            "name_pattern": props["name"]["pattern"]}


def life_text(msg: dict) -> str:
    """A task's change of state in a line, with the times that matter: how long it waited
    (queued → active) or ran (→ completed, failed, cancelled)."""
    state, name = msg["state"], msg["task"]
    text = f"{name} {state}"
    if state == "active":
        text += ": " + (", ".join(msg["coalition"]) or "-")
        if msg.get("started") is not None and msg.get("submitted") is not None:
            text += f" (after {max(0.0, msg['started'] - msg['submitted']):.1f} s queued)"
    elif state in ENDED and msg.get("ended") is not None:
        since = msg.get("started") if msg.get("started") is not None else msg.get("submitted")
        ran = "active" if msg.get("started") is not None else "queued"
        if since is not None:
            text += f" after {max(0.0, msg['ended'] - since):.1f} s {ran}"
    elif state == "queued" and msg.get("source") == "request":
        text += f" (priority {msg.get('priority')})"
    why = msg.get("why") or ""
    return text + (f": {why}" if why and state != "active" else "")


def assets_dir() -> Path:
    """operator/ (shipped inside the package as coalition_fleet/web)."""
    return Path(str(resources.files("coalition_fleet.console") / "web"))


def dendrogram_layout(info: dict | None) -> dict | None:
    """scipy's dendrogram coordinates of one task's learning record (None: nothing to draw)."""
    if not info or info.get("linkage") is None:
        return None
    labels = [str(i) for i in info.get("demonstrations", [])]
    d = sch.dendrogram(info["linkage"], no_plot=True, labels=labels or None,
                       color_threshold=info.get("cut", 0.0))
    return {"icoord": d["icoord"], "dcoord": d["dcoord"], "labels": d["ivl"],
            "cut": info.get("cut", 0.0)}


class Console:
    """One fleet's console (see the module docstring); `url` once started."""

    def __init__(self, fleet: str, connect: Sequence[str] = ("tcp/127.0.0.1:7447",), *,
                 host: str = "127.0.0.1", port: int = 0, config: zenoh.Config | None = None,
                 assets: Path | None = None, limits: HttpLimits | None = None) -> None:
        self.keys = Keys(fleet)
        self.limits = limits
        self.config = config or client_config(connect)
        self.host, self.port = host, port
        self.assets = Path(assets) if assets else assets_dir()
        self.rejections = Rejections()
        self._lock = threading.Lock()
        self.inbound = Inbound(self.keys, self.rejections, lock=self._lock)
        self._stop = threading.Event()
        self.version = 0
        self.status: dict | None = None
        self.status_at = 0.0
        self.status_missed = False  # the last status asked for got no answer
        self.coordinators: set[str] = set()  # candidates' liveliness tokens (candidacy.py)
        self.coordinator_seen = False  # a coordinator was up once: gone now is "stopped"
        self._news = threading.Condition()  # notified on each change (`wait_for`)
        self.library: dict | None = None
        self.agents: dict[str, dict] = {}
        self.vehicles: dict[str, dict] = {}
        self.plan: dict | None = None
        self.task_set: dict | None = None
        self.task_lives: dict[str, dict] = {}  # task → its latest task_state/1 (JSON shapes)
        self.task_service = task_service()
        self.timeline: deque[dict] = deque(maxlen=TIMELINE)
        self._seq = 0  # the timeline's entries are numbered, so a page can be sent new ones
        self.progress: dict[str, float] = {}  # task → progress (the coordinator's status)
        self.demonstrations = 0
        self._inbox = Inbox(MAX_QUEUED)  # what the Zenoh callbacks received; full: dropped
        self._poses: dict[str, bytes] = {}  # key → its latest pose, not yet applied
        self._poses_woken = False  # _apply_poses is queued
        self._poses_lock = threading.Lock()
        self.session: zenoh.Session | None = None
        self.http: HttpApi | None = None

    # ------------------------------------------------------------------ lifecycle
    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def start(self) -> Console:
        # the port first: a taken one must fail before a Zenoh session exists to be left open
        self.http = HttpApi(self, self.host, self.port, self.limits)
        self.port = self.http.bind()
        try:
            s = self.session = zenoh.open(self.config)
        except zenoh.ZError:
            self.http.close()
            raise
        base, put = self.keys.base, self._inbox.put

        def on_sample(sample) -> None:
            key = str(sample.key_expr)
            if key.endswith("/pose"):  # many, and each replaces the last: a mailbox
                self._post_pose(key, sample.payload.to_bytes())
            else:
                put((self._on_sample, key, sample.payload.to_bytes(),
                     sample.kind == zenoh.SampleKind.PUT))

        # the callbacks only enqueue: the console's own thread decodes and applies (_run)
        self._subs = [
            s.declare_subscriber(f"{base}/**", on_sample),
            s.liveliness().declare_subscriber(self.keys.agents("alive"), lambda sample: put(
                (self._on_alive, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)),
                history=True),
            # every coordinator, leading or standing by, holds a token of its own here: its
            # going is seen at once, not when its status stops answering
            s.liveliness().declare_subscriber(self.keys.coordinator("candidate/*"),
                                              lambda sample: put((
                                                  self._on_coordinator, str(sample.key_expr),
                                                  sample.kind == zenoh.SampleKind.PUT)),
                                              history=True)]
        self.http.start()
        self._threads = [threading.Thread(target=self._run, daemon=True, name="console"),
                         threading.Thread(target=self._poll, daemon=True, name="console-poll")]
        for t in self._threads:
            t.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._inbox.close()
        if self.http is not None:
            self.http.close()  # event streams end
        for t in getattr(self, "_threads", []):
            t.join(timeout=5)
        if self.session is not None:
            self.session.close()
            self.session = None

    @property
    def dropped(self) -> int:
        """Samples lost because the console's thread was MAX_QUEUED behind."""
        return self._inbox.dropped

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def __enter__(self) -> Console:
        return self if self.session is not None else self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ the bus
    def _changed(self, kind: str | None = None, text: str = "", **about: str) -> None:
        """The state moved on; with `kind`, an entry on the timeline (`about`: fields the
        page marks it with, a task entry's task and state)."""
        with self._lock:
            if kind:
                self._seq += 1
                self.timeline.append({"seq": self._seq, "t": time.time(), "kind": kind,
                                      "text": text, **about})
            self.version += 1
        with self._news:
            self._news.notify_all()
        if self.http is not None:
            self.http.changed()

    def wait_for(self, condition, timeout: float) -> bool:
        """Wait until `condition(snapshot)` holds (checked on each change), at most
        `timeout` seconds; whether it held.  The demo waits so for its console to have seen
        the coordinator stop before it closes the console, so pages are told."""
        with self._news:
            return self._news.wait_for(lambda: condition(self.snapshot()), timeout)

    def _on_coordinator(self, key: str, online: bool) -> None:
        name = key.rsplit("/", 1)[-1]
        with self._lock:
            if online:
                self.coordinators.add(name)
                self.coordinator_seen = True
            else:
                self.coordinators.discard(name)
        self._changed()

    def _on_alive(self, key: str, online: bool) -> None:
        aid = self.keys.agent_id(key)
        if aid is None:
            return
        with self._lock:
            if aid not in self.agents and len(self.agents) >= MAX_AGENTS:
                self.rejections.add(self.keys.agent(aid, "alive"), f"more than {MAX_AGENTS} agents")
                return
            a = self.agents.setdefault(aid, {"id": aid, "species": None, "traits": {}})
            was = a.get("online")
            a["online"], a["since"] = online, time.time()
        if was != online:
            self._changed("join" if online else "loss",
                          f"{aid} {'joined' if online else 'lost'}")

    def _on_sample(self, key: str, payload: bytes, put: bool) -> None:
        if not put:  # a delete carries no message
            return
        msg = self.inbound.accept(key, payload)  # checked, the key says who; or counted
        if isinstance(msg, Rejected):
            return
        handler = {"advertisement/1": self._on_advert, "plan/1": self._on_plan,
                   "explanation/1": self._on_explanation,
                   "task_set/1": self._on_tasks, "task_state/1": self._on_task_state,
                   "mission/1": self._on_mission,
                   "demonstration/1": self._on_demonstration}.get(msg.TAG)
        if handler is not None:
            handler(msg)

    def _on_advert(self, msg: Advertisement) -> None:
        aid, traits = msg.id, dict(msg.traits)
        with self._lock:
            if aid not in self.agents and len(self.agents) >= MAX_AGENTS:
                self.rejections.add(self.keys.agent(aid, "advertisement"),
                                    f"more than {MAX_AGENTS} agents")
                return
            a = self.agents.setdefault(aid, {"id": aid, "online": None})
            before = a.get("traits")
            if a.get("species") == msg.species and before == traits:
                return  # the periodic repeat
            a.update(species=msg.species, traits=traits, aerial=msg.mavlink is not None)
        if before:
            changes = ", ".join(f"{t} {before.get(t)}→{v}" for t, v in traits.items()
                                if before.get(t) != v)
            self._changed("traits", f"{aid} traits changed: {changes}")
        else:
            self._changed()

    def _post_pose(self, key: str, payload: bytes) -> None:
        """A Zenoh callback: keep the latest pose per key (at most MAX_AGENTS keys), and
        wake the console's thread when the mailbox was empty.  So poses never queue up
        behind each other, nor delay a robot's loss or a plan, however many robots move."""
        with self._poses_lock:
            if key not in self._poses and len(self._poses) >= MAX_AGENTS:
                return  # more keys than agents at once: dropped (the next pose heals it)
            self._poses[key] = payload
            wake, self._poses_woken = not self._poses_woken, True
        if wake and not self._inbox.put((self._apply_poses,)):  # full: the next pose wakes it
            with self._poses_lock:
                self._poses_woken = False

    def _apply_poses(self) -> None:
        with self._poses_lock:
            poses, self._poses, self._poses_woken = self._poses, {}, False
        changed = False
        for key, payload in poses.items():
            msg = self.inbound.accept(key, payload)  # any key ending in /pose comes here
            if isinstance(msg, Rejected):
                continue
            if not isinstance(msg, Pose):
                self.refuse(key, f"{msg.TAG} on a pose key")
                continue
            with self._lock:
                a = self.agents.get(msg.agent)  # an unknown one shows up by presence first
                if a is not None:
                    a["pose"] = {k: getattr(msg, k) for k in POSE_FIELDS
                                 if getattr(msg, k) is not None}
                    changed = True
        if changed:
            self._changed()

    def _on_plan(self, msg: Plan) -> None:
        with self._lock:
            self.plan = msg.to_message()  # kept as JSON's shapes, for the page
        relaxed = ", relaxed" if msg.relaxed else ""
        self._changed("replan", f"plan {msg.plan}: {msg.status}{relaxed}"
                      + (f" ({msg.reason})" if msg.reason else ""))

    def _on_explanation(self, msg: Explanation) -> None:
        """The explanation of a plan follows the plan: shown with it if it is still shown."""
        with self._lock:
            if self.plan is None or self.plan.get("plan") != msg.plan:
                return
            self.plan = dict(self.plan, explanation=dict(msg.explanation))
        self._changed()

    def _on_tasks(self, msg: TaskSet) -> None:
        with self._lock:
            self.task_set = msg.to_message()
        self._changed("tasks", "tasks: " + ", ".join(f"{t['name']} ({t['state']})"
                                                      for t in msg.tasks))

    def _on_task_state(self, msg: TaskState) -> None:
        """A task's life changed (task_state/1): kept per task, and on the timeline."""
        doc = msg.to_message()
        with self._lock:
            if self.task_lives.get(msg.task) == doc:
                return  # the same again (a status poll may have brought it first)
            self._keep_life(doc)
        self._changed("task", life_text(doc), task=doc["task"], state=doc["state"])

    def _keep_life(self, doc: dict) -> None:
        """Under the lock: `doc` is its task's latest life; at most MAX_TASK_LIVES kept, the
        oldest ended ones forgotten first."""
        self.task_lives.pop(doc["task"], None)
        self.task_lives[doc["task"]] = doc  # newest last
        while len(self.task_lives) > MAX_TASK_LIVES:
            gone = next((n for n, d in self.task_lives.items() if d["state"] in ENDED),
                        next(iter(self.task_lives)))
            del self.task_lives[gone]

    def _on_mission(self, msg: Mission) -> None:
        aid, state = msg.agent, msg.state
        with self._lock:
            v = self.vehicles.setdefault(aid, {})
            if state in ("online", "lost"):
                v["link"] = state
            elif state in ("current", "reached"):
                v[state] = msg.seq
            else:
                v["mission"] = {"plan": msg.plan, "task": msg.task, "state": state,
                                "result": msg.result, "detail": msg.detail or ""}
                if state in ("accepted", "cleared"):
                    v["current"] = v["reached"] = None
        if state in ("online", "lost"):
            self._changed("mission", f"{aid}: vehicle {state}")
        elif state in MISSION_EVENTS:
            task = f" for {msg.task}" if msg.task else ""
            why = msg.result or msg.detail or ""
            why = f" ({why})" if why and state in ("refused", "failed") else ""
            self._changed("mission", f"{aid}: mission{task} {state}{why}")
        else:
            self._changed()  # progress: shown in the fleet table, not the timeline

    def _on_demonstration(self, msg: Demonstration) -> None:
        with self._lock:
            self.demonstrations += 1
        who = f" by {msg.operator}" if msg.operator else ""
        self._changed("demonstration", f"demonstration{who} for "
                      + ", ".join(sorted(msg.assignment)))

    def _ask(self, leaf: str, timeout: float = 2.0) -> dict | None:
        if self.session is None:
            return None
        for r in self.session.get(self.keys.coordinator(leaf), timeout=timeout):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
        return None

    def _run(self) -> None:
        """The console's thread: applies what the bus delivered and what the poller asked."""
        while not self._stop.is_set():
            try:
                handler, *args = self._inbox.get()
            except Closed:
                return
            handler(*args)

    def _poll(self) -> None:
        """Every `STATUS_EVERY_S`, the coordinator's status (vehicles' link state, the team
        as it groups it) and, once, its strategy library: asked on a thread of its own, so a
        silent coordinator delays no bus news, and applied by `_run`."""
        period = 0.0  # at once, then every period
        while not self._stop.wait(period):
            period = STATUS_EVERY_S
            try:
                status = self._ask("status")
                library = self._ask("strategies") if self.library is None and status else None
            except zenoh.ZError:  # closing
                return
            except ValueError as exc:
                log.warning("coordinator reply: %s", exc)
                continue
            self._inbox.put((self._on_status, status, library))

    def _on_status(self, status: dict | None, library: dict | None) -> None:
        with self._lock:
            self.status_missed = status is None
            if status is not None:
                self.status, self.status_at = status, time.time()
                self.coordinator_seen = True
                for aid, v in status.get("vehicles", {}).items():
                    self.vehicles.setdefault(aid, {}).update(
                        link=v["link"], mission=v["mission"], current=v["current"],
                        reached=v["reached"], position=v.get("position"),
                        items=v.get("items", []))
                self.progress = dict(status.get("progress", {}))
                for doc in status.get("task_book", []):  # lives begun before the console
                    if isinstance(doc, dict) and isinstance(doc.get("task"), str) and \
                            doc["task"] not in self.task_lives:
                        self._keep_life(dict(doc))
            if library is not None:
                library["dendrograms"] = {
                    t: dendrogram_layout(d) for t, d in
                    library.get("learning", {}).get("dendrograms", {}).items()}
                self.library = library
        self._changed()

    # ------------------------------------------------------------------ what the page gets
    def snapshot(self) -> dict:
        with self._lock:
            status = self.status or {}
            agents = []
            for aid in sorted(self.agents):
                a = dict(self.agents[aid])
                v = self.vehicles.get(aid)  # copied: a kept snapshot must never change
                a["vehicle"] = dict(v) if v is not None else None
                agents.append(a)
            plan = self.plan or {}
            state = self._coordinator_state()
            return {
                "fleet": self.keys.fleet, "version": self.version,
                "coordinator": state == "up", "coordinator_state": state,
                "traits": status.get("traits", []), "team": status.get("team", {}),
                "team_traits": status.get("team_traits", {}),
                "tasks": (self.task_set or {}).get("tasks")
                or [{"name": t, "state": "active", "location": {}}
                    for t in status.get("tasks", [])],
                "agents": agents,
                "plan": {k: plan.get(k) for k in ("plan", "status", "relaxed", "objective",
                                                  "reason", "solve_time_s", "idle")},
                "coalitions": plan.get("coalitions", []),
                "explanation": plan.get("explanation"),
                "library": self.library,
                "progress": dict(self.progress),
                "timeline": list(self.timeline),
                "demonstrations": self.demonstrations,
                "task_lives": sorted(self.task_lives.values(), key=lambda d: d["task"]),
                "task_service": self.task_service,
                "rejections": self.rejections.total + status.get("rejections", {}).get(
                    "total", 0),
                # robots of an older protocol, told which one the fleet speaks (the status)
                "outdated": dict(status.get("protocol", {}).get("outdated", {})),
            }

    def _coordinator_state(self) -> str:
        """up: a coordinator holds its candidate token, or answered the last status asked
        (before its token is seen); stopped: one was up, and neither holds now; none: never
        seen.  A busy coordinator keeps its token, so a slow status reply is not a stop."""
        recent = not self.status_missed and \
            time.time() - self.status_at < 3 * STATUS_EVERY_S + 2
        if self.coordinators or recent:
            return "up"
        return "stopped" if self.coordinator_seen else "none"

    def refuse(self, key: str, reason: str) -> None:
        """Count a refused input (shown in the snapshot's `rejections`)."""
        with self._lock:
            self.rejections.add(key, reason)

    def demonstrate(self, body: dict) -> dict:
        """Publish the operator's demonstration for the live team; ValueError if it does not
        fit (the team is asked for afresh, so the counts are checked against who is there)."""
        if not isinstance(body, dict):
            raise ValueError("expected a JSON object")
        operator = body.get("operator") or None
        if operator is not None and (not isinstance(operator, str) or len(operator) > 64):
            raise ValueError("operator must be a name of at most 64 characters")
        status = self._ask("status")
        if status is None:
            raise ValueError(f"no coordinator answers for fleet {self.keys.fleet!r}")
        msg = demonstration_message(status, body.get("assignment"), operator)
        self.session.put(self.keys.operator("demonstration"), encode(msg))
        return {"ok": True, "tasks": sorted(msg["assignment"]),
                "key": self.keys.operator("demonstration")}

    def submit_task(self, body) -> dict:
        """Send a task request (task_request/1, the page's form) to the coordinator's
        `coordinator/tasks/submit`; the task's task_state/1 as accepted.  The coordinator
        checks it: its refusal comes back as a ValueError of one line.  A request without an
        id gets one here (the page sends its own, so a repeated click is the same task)."""
        if not isinstance(body, dict):
            raise ValueError("a task request is a JSON object")
        doc = dict(body)
        if doc.get("request_id") is None:
            doc["request_id"] = uuid.uuid4().hex
        return self._task_query("tasks/submit", doc)

    def cancel_task(self, body) -> dict:
        """Ask the coordinator to cancel a task ({"name": TASK}); its task_state/1."""
        if not isinstance(body, dict) or set(body) != {"name"} or \
                not isinstance(body["name"], str):
            raise ValueError('a cancel request is {"name": TASK}')
        return self._task_query("tasks/cancel", {"name": body["name"]})

    def _task_query(self, leaf: str, doc: dict) -> dict:
        session = self.session
        if session is None:
            raise Unanswered("the console is not on the bus")
        payload = json.dumps(doc).encode()
        try:
            replies = session.get(self.keys.coordinator(leaf), payload=payload,
                                  timeout=TASK_QUERY_S)
            for r in replies:
                if r.ok is not None:
                    return json.loads(r.ok.payload.to_bytes())
                reason = r.err.payload.to_bytes().decode(errors="replace")
                raise ValueError(one_line(reason)[:300] or "refused")
        except zenoh.ZError as exc:  # the console is closing
            raise Unanswered(f"the console's session: {one_line(str(exc))}") from None
        raise Unanswered(f"no coordinator answers for fleet {self.keys.fleet!r}")

