"""The coordinator daemon: a thin shell around the functional core (core.py).

    for event in inbox:
        for command in core.handle(event, now, wall):
            shell.run(command)

The shell holds what touches the world: the Zenoh sessions (sessions.py), the subscriptions,
the `Outbox` (publishers and the fan-out order), the `Candidacy` (leadership on the bus), the
MAVLink bridge, the searches' threads and the workers (workers.py).  Zenoh callbacks, the
bridge and the searches only put what they received on one inbox, bounded in items and in
bytes (robots' messages rationed per robot before they are queued, rations.py; the
coordinator's own business, queries and presence among it, in a lane taken first); the event thread
decodes and checks bus input (the inbound pipeline: key → agent, size, schema, identity),
turns it into typed events, asks the core, and runs its commands.  A `Tick` comes when the
core's next timer is due (`core.due`): the debounce, the settle bound, the planning budget,
a refused vehicle's retry.  No Zenoh or socket call is made while a lock is held, and none
inside a Zenoh callback.  Key expressions and payloads: docs/protocol.md.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace

import zenoh
from coalition_agent.inbox import Closed, Empty, Inbox

from coalition_fleet.allocation.anytime import AnytimeSolve
from coalition_fleet.allocation.model import StrategyLibrary
from coalition_fleet.coordinator import commands as cmd
from coalition_fleet.coordinator import events as ev
from coalition_fleet.coordinator import queries
from coalition_fleet.coordinator.answers import Queryables
from coalition_fleet.coordinator.candidacy import Candidacy
from coalition_fleet.coordinator.config import CoordinatorConfig
from coalition_fleet.coordinator.core import CoordinatorCore
from coalition_fleet.coordinator.membership import MAX_AGENTS, WAITING_S, Registry
from coalition_fleet.coordinator.outbox import Outbox
from coalition_fleet.coordinator.planning import PlanRecord
from coalition_fleet.coordinator.rations import Rations
from coalition_fleet.coordinator.sessions import publishing_config, router_config
from coalition_fleet.coordinator.tunnels import Tunnels
from coalition_fleet.coordinator.versions import Versions, older_advertisement_key
from coalition_fleet.coordinator.workers import (
    SOLVE_LIMIT_S,
    Explainer,
    Landing,
    SolveWorker,
)
from coalition_fleet.fleets import TaskSpec
from coalition_fleet.mavlink.bridge import MavlinkBridge
from coalition_fleet.protocol import Inbound, Rejected, Rejections, check_name, decode, encode

log = logging.getLogger("coalition_fleet.coordinator")
__all__ = ["Coordinator", "CoordinatorConfig", "PlanRecord", "router_config", "SOLVE_LIMIT_S"]
TASK_LEAVES = ("tasks/submit", "tasks/cancel")  # answered by the core, by a command
RESERVE = 10_000  # inbox room beyond max_queued for what is not bus input (the urgent lane)
MAX_QUEUED_BYTES = 32 * 1024 * 1024  # bus input waiting, in bytes (payload, key, ITEM_BYTES)
ITEM_BYTES = 200  # what a queued message costs beside its payload and key (tuple, objects)
REFUSAL_CREDIT = 4096  # refusals may send this many bytes more than robots' keys brought
FOREIGN_NOTE_S = 5.0  # "two leaders" goes on the timeline at most this often
MAX_BATCH = 1000  # inbox items handled before a due timer is served regardless
_TAGS = {"advertisement": "advertisement/1", "ack": "ack/1", "status": "task_status/1"}


class Tally:
    """A counter that Zenoh's callback threads may add to."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.value = 0

    def add(self, n: int = 1) -> None:
        with self._lock:
            self.value += n


class Coordinator:
    """One fleet's coordinator on the bus (module docstring).  Settings are a
    `CoordinatorConfig` (`settings=`), or its fields as keywords."""

    def __init__(self, fleet: str, tasks: Sequence[TaskSpec], library: StrategyLibrary,
                 config: zenoh.Config | None = None, *,
                 settings: CoordinatorConfig | None = None,
                 species: dict[str, dict[str, float]] | None = None, **overrides) -> None:
        self.settings = replace(settings or CoordinatorConfig(), **overrides)
        self.core = CoordinatorCore(fleet, tasks, library, self.settings, species=species)
        self.keys, self.library, self.traits = self.core.keys, library, tuple(library.traits)
        self.config = config or router_config()
        self.bridge = MavlinkBridge(lambda e: self._urgent(("vehicle", e)),
                                    lost_after_s=self.settings.mavlink_lost_after_s)
        self.tunnels = Tunnels(self.keys)  # links carried over Zenoh: their local ends
        # bus input beyond max_queued items or MAX_QUEUED_BYTES is dropped and counted (a
        # robot's next repeat brings it back); the rest (presence, queries, searches,
        # vehicles, calls) has RESERVE more room, in the lane taken first
        self._inbox = Inbox(self.settings.max_queued, MAX_QUEUED_BYTES, urgent_size=RESERVE)
        self._present: set[str] = set()  # ids whose token is up (the event thread keeps it)
        self.rations = Rations(self._present)
        self._bytes_in, self._refusal_bytes, self._refusals_unsent = Tally(), 0, 0
        self._foreign_plans, self._foreign_noted = Tally(), -FOREIGN_NOTE_S
        # what comes off the bus, checked once; its rejections are the core's count
        self.inbound = Inbound(self.keys, self.core.fleet.rejections)
        self.versions = Versions(self.traits)  # robots of an older protocol: told (versions.py)
        self._applied: dict[str, bytes] = {}  # agent → last accepted advertisement payload
        self._repeats = Tally()
        self._searches: dict[int, AnytimeSolve] = {}
        self._lock = threading.Lock()  # guards what other threads read: plan, events
        self.plan = PlanRecord()
        self.events: list[tuple[float, str]] = []
        self.session: zenoh.Session | None = None
        self._publishing: zenoh.Session | None = None  # publishing_config; else session
        self._landing: Landing | None = None  # robots' keys held at our router
        self._landing_swept = 0.0
        self._expired = 0
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Coordinator:
        s = self.session = zenoh.open(self.config)
        pconfig = publishing_config(self.config)
        if pconfig is not None:
            try:
                self._publishing = zenoh.open(pconfig)
                self._landing = Landing(self._publishing, self.keys, MAX_AGENTS)
            except zenoh.ZError as exc:  # published on the main session instead
                log.warning("no publishing session (%s): publishing on the main one", exc)
        k, put = self.keys, self._urgent
        self.outbox = Outbox(self._publishing or s, k)
        self.tunnels.session = self._publishing or s
        self.queryables = Queryables(s, k, put)
        applied, rations, inbox = self._applied, self.rations, self._inbox

        def on_message(sample) -> None:
            """Only enqueue.  Periodic repeats of an accepted advertisement stop here (a
            byte comparison); then the sender's ration (rations.py), then the inbox's bound
            in items and bytes: what is beyond them is dropped and counted, unread, so a
            flood costs bounded memory, and a robot's next repeat brings an advertisement
            back."""
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            aid, size = k.agent_id(key), len(payload)
            self._bytes_in.add(size)
            if applied.get(aid) == payload:
                self._repeats.add()
            elif rations.allow(aid, key.rsplit("/", 1)[-1], size, time.monotonic()):
                inbox.put(("message", key, payload), size + len(key) + ITEM_BYTES)

        def on_plan(sample) -> None:
            """A plan/1 that is not ours, heard while we lead: another coordinator leads
            too (a split, or a stranger where there is no access control).  Counted, and
            noted on the timeline, so that two leaders are seen within a plan's round trip;
            the re-stamp rule decides which one robots follow."""
            if not self.core.election.leading or self.outbox.mine(sample.payload.to_bytes()):
                return
            self._foreign_plans.add()
            now = time.monotonic()
            if now >= self._foreign_noted + FOREIGN_NOTE_S:
                self._foreign_noted = now
                put(("event", ev.Noted("a plan from another coordinator: two leaders")))

        def on_token(kind: str) -> Callable:
            return lambda sample: put((kind, str(sample.key_expr),
                                       sample.kind == zenoh.SampleKind.PUT))

        # durable tasks: every coordinator keeps the leader's task book and answers for it;
        # a starting one asks for the newest that a standby or the recorder keeps, before
        # it answers for one itself (docs/protocol.md, "Durable tasks")
        def on_book(sample) -> None:
            """Only enqueue, as bus input (bounded in items and bytes: a flood of books is
            dropped and counted; the leader's next change publishes its book again)."""
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            self._bytes_in.add(len(payload))
            inbox.put(("book", key, payload), len(payload) + len(key) + ITEM_BYTES)

        book = s.declare_subscriber(k.book, on_book)
        for reply in s.get(k.book, timeout=self.settings.verify_s):
            if reply.ok is not None:
                self._take(("book", k.book, reply.ok.payload.to_bytes()))
        # what robots send comes in on the publishing session, which holds no liveliness
        # tokens (sessions.publishing_config says why)
        d = self._publishing or s
        self._subs = [
            s.liveliness().declare_subscriber(k.agents("alive"), on_token("alive"),
                                              history=True),
            *(d.declare_subscriber(k.agents(leaf), on_message) for leaf in _TAGS),
            d.declare_subscriber(older_advertisement_key(k.fleet), on_message),  # protocol 1
            s.liveliness().declare_subscriber(k.coordinator("candidate/*"),
                                              on_token("candidate"), history=True),
            book, s.declare_queryable(k.book, lambda query: put(("query", "book", query))),
            s.declare_subscriber(k.plan, on_plan),
        ]
        self._book = s.declare_publisher(k.book, congestion_control=zenoh.CongestionControl.BLOCK,
                                         priority=zenoh.Priority.INTERACTIVE_HIGH)
        e = self.core.election
        e.name = f"{e.epoch}-{s.zid()}-{threading.get_ident() % 10**6}"
        e.patience_ns = int((self.settings.verify_s + 1.0) * 1e9)  # a verification and more
        self.candidacy = Candidacy(s, k, e.name, self.settings.verify_s,
                                   lambda n, r: put(("event", ev.CandidateVerified(n, r))))
        # who else stands, verified before the first election (on this thread)
        for name in self.candidacy.others():
            self._feed(ev.CandidateSeen(name, True), verify_now=True)
        self._solver = SolveWorker(lambda key, why: put(("event", ev.Rejected(key, why))))
        self._explainer = Explainer(lambda n, x: put(("event", ev.Explained(n, x))))
        self._feed(ev.Started())
        self._thread = threading.Thread(target=self._run, daemon=True, name="coordinator")
        self._thread.start()
        return self

    def close(self) -> None:
        self._inbox.close()  # the event thread takes what is queued, then ends
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
        for job in self._searches.values():  # a search still running stops at its next node
            job.cancel()
        for worker in ("_solver", "_explainer", "candidacy"):
            if hasattr(self, worker):
                getattr(self, worker).close()
        self.bridge.close()
        self.tunnels.close()
        for name in ("_landing", "_publishing", "session"):
            thing = getattr(self, name)
            if thing is not None:
                thing.close()
                setattr(self, name, None)

    def _urgent(self, item: tuple) -> bool:
        """Queue what is not a robot's message: in the lane taken first."""
        return self._inbox.put(item, urgent=True)

    def __enter__(self) -> Coordinator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ for other threads
    def _call(self, fn: Callable[[], object], timeout: float = 30.0):
        """Run `fn` on the event thread (or here, when that is not running) and return it."""
        if self._thread is None or threading.current_thread() is self._thread:
            return fn()
        box: dict = {}
        done = threading.Event()

        def job() -> None:
            try:
                box["value"] = fn()
            except BaseException as exc:  # handed back to the caller
                box["error"] = exc
            done.set()

        self._urgent(("call", job))
        if not done.wait(timeout):
            raise TimeoutError("the coordinator's event thread did not answer")
        if "error" in box:
            raise box["error"]
        return box.get("value")

    def status(self) -> dict:
        """Role, team, agents, vehicles, rejections and recent events (coordinator/status)."""
        return self._call(self._status)

    def set_tasks(self, tasks: Sequence[TaskSpec]) -> None:
        """Replace the task set (e.g. TASKS.toml edited); tasks need library strategies
        (ValueError here, from the core, if one has none)."""
        self._call(lambda: self._feed(ev.TasksChanged(tuple(tasks))))

    def note(self, text: str) -> None:
        """Add an event to the coordinator's timeline (the demo's own actions, say)."""
        self._urgent(("event", ev.Noted(text)))

    @property
    def registry(self) -> Registry:
        """A copy of the live registry (all admitted agents)."""
        def copy() -> Registry:
            reg = self.core.fleet.members.registry
            return reg.snapshot(reg.agents)
        return self._call(copy)

    @property
    def alive(self) -> set[str]:
        return self._call(lambda: set(self.core.fleet.members.alive))

    @property
    def acks(self) -> dict[str, int]:
        return self._call(lambda: dict(self.core.fleet.members.acks))

    @property
    def rejections(self) -> Rejections:
        r = self.core.fleet.rejections
        return self._call(lambda: Rejections(dict(r.counts), list(r.recent)))

    @property
    def finished(self) -> dict[str, str]:
        return self._call(lambda: dict(self.core.fleet.finished))

    @property
    def tasks(self) -> list[TaskSpec]:
        return list(self.core.fleet.tasks)

    @property
    def adverts_seen(self) -> int:
        """Advertisements taken off the bus: applied, or recognised as repeats."""
        return self.core.fleet.applied_adverts + self._repeats.value

    @property
    def plans_made(self) -> int:
        return self.core.planner.plans_made

    @property
    def election(self):
        return self.core.election

    @property
    def leading(self) -> bool:
        return self.core.election.leading

    @property
    def epoch(self) -> int:
        return self.core.election.epoch

    @property
    def candidates(self) -> set[str]:
        return self._call(lambda: set(self.core.election.candidates))

    # ------------------------------------------------------------------ the event thread
    def _run(self) -> None:
        """The loop: each inbox item becomes an event for the core; a `Tick` when a timer
        is due and the inbox is empty, or after MAX_BATCH items, so that a burst is planned
        for once, after it, and a flood cannot hold planning off."""
        batch = 0
        while True:
            now = time.monotonic()
            due = self.core.due(now)
            if due is not None and due <= now and (batch >= MAX_BATCH or not self._inbox):
                batch = 0
                item = ("event", ev.Tick())
            else:
                try:
                    item = self._inbox.get(timeout=None if due is None else max(0.0, due - now))
                    batch += 1
                except Empty:
                    continue
                except Closed:
                    return
            try:
                self._take(item)
            except Exception:  # one bad event, or a planning bug, must not stop the daemon
                log.exception("coordinator event %s failed", item[0])

    def _take(self, item: tuple) -> None:
        """One inbox item: bus input and news become events for the core."""
        kind = item[0]
        if kind == "event":
            self._feed(item[1])
        elif kind == "message":
            self._feed(self._inbound(item[1], item[2]))
        elif kind == "alive":
            aid = self.keys.agent_id(item[1])
            if aid is not None:
                if item[2]:
                    self._present.add(aid)
                else:
                    self._present.discard(aid)
                if self._landing is not None:
                    self._landing.present(aid, item[2])
                self._feed(ev.Presence(aid, item[2]))
                if not item[2]:
                    self.versions.gone(aid)
        elif kind == "candidate":
            self._feed(ev.CandidateSeen(item[1].rsplit("/", 1)[-1], item[2]))
        elif kind == "vehicle":
            self._feed(ev.VehicleNews(item[1], self.bridge.states().get(item[1].agent, {})))
        elif kind == "search":
            job = self._searches.get(item[1])
            if job is not None:
                if job.done:
                    del self._searches[item[1]]
                self._feed(ev.SearchUpdate(item[1], job.best, job.result, job.error))
        elif kind == "book":
            try:
                self._feed(ev.BookHeard(decode(item[2], "task_book/1")))
            except ValueError as exc:
                self._feed(ev.Rejected(item[1], str(exc)))
        elif kind == "query":
            self._answer(item[1], item[2])
        elif kind == "call":
            item[1]()

    def _inbound(self, key: str, payload: bytes) -> ev.Event:
        """An agent's message on its own key → a typed event, or a rejection (counted by
        `Inbound`: key, size, schema, identity, docs/protocol.md "Keys")."""
        got = self.inbound.accept(key, payload)
        e = self.core.election
        if isinstance(got, Rejected):
            self._tell(self.versions.older_key(self.keys.fleet, key, e.leading, e.epoch,
                                               time.monotonic()))
            return ev.Rejected(got.key, got.reason, got.agent, got.tag == "advertisement/1",
                               counted=True)
        aid = self.keys.agent_id(key)
        m, advert = self.core.fleet.members, got.TAG == "advertisement/1"
        if self._landing is not None and (aid in m.alive or advert):
            self._landing.sent(aid, key.rsplit("/", 1)[-1])  # its key held at our router
        if advert:
            self._tell(self.versions.advertised(aid, got, self.keys.agent(aid, "refusal"),
                                                e.leading, e.epoch, time.monotonic()))
            return ev.Advertised(aid, got, payload)
        return ev.Acked(aid, got) if got.TAG == "ack/1" else ev.Reported(aid, got)

    def _tell(self, notice: tuple[str, dict] | None) -> None:
        """A notice to a robot of an older protocol or a wrong shard, on its own layout's
        refusal key."""
        if notice is not None:
            key, message = notice
            self.outbox.refusal(message["agent"], message, key=key)

    def _feed(self, event: ev.Event, verify_now: bool = False) -> None:
        for command in self.core.handle(event, time.monotonic(), time.time()):
            self._do(command, verify_now)
        self._after(event)

    def _after(self, event: ev.Event) -> None:
        """What the shell keeps of the core's state: the repeat filter, the timeline and the
        keys held at the router."""
        f = self.core.fleet
        if isinstance(event, ev.Advertised | ev.Presence):
            aid = event.agent
            accepted = f.members.last_advert.get(aid)
            if accepted is None:
                self._applied.pop(aid, None)
            else:
                self._applied[aid] = accepted
            now = time.monotonic()
            if self._landing is not None and f.members.expired != self._expired and \
                    now >= self._landing_swept + WAITING_S:
                self._expired, self._landing_swept = f.members.expired, now
                self._landing.keep(f.members.alive | set(f.members.waiting))
        if self.events is not f.events:  # the core replaces its timeline, never edits it
            with self._lock:
                self.events = f.events

    # ------------------------------------------------------------------ commands
    def _do(self, c: cmd.Command, verify_now: bool = False) -> None:
        match c:
            case cmd.Publish():
                with self._lock:  # queries answer from this plan from now on
                    self.plan = c.record
                self.outbox.plan(c)
            case cmd.PublishExplanation(record, message):
                with self._lock:
                    self.plan = record
                self.outbox.put(self.keys.explanation, message)
            case cmd.Explain(number, make):
                self._explainer.submit(number, make)
            case cmd.Solve(ticket, ctx, limit):
                job = AnytimeSolve(ctx.team.Q, ctx.team.N, ctx.Y, "auto", limit,
                                   on_change=lambda: self._urgent(("search", ticket)),
                                   **ctx.program())
                self._searches[ticket] = job
                job.start()
            case cmd.Cancel(ticket):
                job = self._searches.pop(ticket, None)
                if job is not None:
                    job.cancel()
            case cmd.Refuse(agent, message):
                # bytes out on refusals stay within the bytes robots' keys brought in
                # (REFUSAL_CREDIT more): no amplification, whatever ids are made up
                size = self.outbox.refusal(agent, message,
                                           self._bytes_in.value + REFUSAL_CREDIT -
                                           self._refusal_bytes)
                if size is None:
                    self._refusals_unsent += 1
                else:
                    self._refusal_bytes += size
            case cmd.Announce(agent, message):
                self.outbox.put(self.keys.agent(agent, "mission"), message)
            case cmd.Attach(agent, system, component, endpoint):
                try:
                    self.bridge.attach(agent, system, component,
                                       self.tunnels.endpoint(agent, endpoint))
                except (ValueError, OSError) as exc:  # e.g. a host that does not resolve
                    self._urgent(("event", ev.VehicleUnreachable(agent, str(exc))))
                self.tunnels.sweep(set(self.bridge.link_stats()))
            case cmd.Detach(agent, clear_first):
                self.bridge.detach(agent, clear_first)
                self.tunnels.sweep(set(self.bridge.link_stats()))
            case cmd.Mission(agent, number, task, site):
                self.bridge.assign(agent, number, task, dict(site) if site else None)
            case cmd.Verify(name):
                if verify_now:
                    self._feed(ev.CandidateVerified(name, self.candidacy.verify(name)))
                else:
                    self.candidacy.verify_later(name)
            case cmd.Lead():
                self.queryables.declare()
            case cmd.StandBy(agents):
                self._stand_by(agents)
            case cmd.TaskState(message):
                self.outbox.put(self.keys.task_state(message["task"]), message)
            case cmd.PublishBook(message):  # on the session that answers the request next
                try:
                    self._book.put(encode(dict(message)))
                except (zenoh.ZError, ValueError) as exc:  # closing; too large (bounded)
                    log.warning("task book not published: %s", exc)
            case cmd.Answer(handle, document, error):
                self.queryables.reply(handle, document, error)

    def _stand_by(self, agents: tuple[str, ...]) -> None:
        self.queryables.undeclare()
        for aid in agents:
            self.bridge.detach(aid, clear_first=False)  # one ground station per vehicle
        self.tunnels.sweep(set(self.bridge.link_stats()))
        log.warning("fleet %s: another coordinator leads; standing by", self.keys.fleet)

    # ------------------------------------------------------------------ queries
    def _status(self) -> dict:
        out = self.core.status(self.bridge.states(), self.bridge.link_stats())
        m = self.core.fleet.members
        box, rationed = self._inbox, self.rations.counts()
        out["adverts"] = {"applied": self.core.fleet.applied_adverts,
                          "repeats": self._repeats.value,
                          "dropped_in_floods": box.dropped + sum(rationed.values()),
                          "waiting": len(m.waiting), "expired_unpresent": m.expired}
        out["protocol"] = self.versions.status()
        r = self.core.fleet.refusals
        out["inbound"] = {"queued": box.ordinary, "queued_bytes": box.bytes,
                          "max_queued": box.maxsize, "max_queued_bytes": box.max_bytes,
                          "dropped_full": box.dropped, "dropped_full_bytes": box.dropped_bytes,
                          "rationed": rationed, "bytes_in": self._bytes_in.value}
        out["outbound"] = {"refusals": {"sent": r.sent, "over_budget": r.over_budget,
                                        "unsent_for_bytes": self._refusals_unsent,
                                        "bytes_out": self._refusal_bytes},
                           "unsendable": dict(self.outbox.unsendable),
                           "foreign_plans": self._foreign_plans.value}
        return out

    def _answer(self, leaf: str, query) -> None:
        f, key = self.core.fleet, str(query.key_expr)  # before the reply drops the query
        if leaf == "book":
            self.queryables.reply_book(query, self.core.book_document)
            return
        if leaf in TASK_LEAVES:  # the core decides; the answer is one of its commands
            document, error = self.queryables.request(query)
            requester = key[len(self.keys.coordinator(leaf)) + 1:]
            if error is None and requester:
                try:
                    check_name(requester, "requester")
                except ValueError as exc:
                    error = str(exc)
            if error is not None:
                self.queryables.reply(query, None, error)
                self._feed(ev.Rejected(key, error))
            elif leaf == "tasks/submit":
                self._feed(ev.TaskSubmitted(document, query, requester))
            else:
                self._feed(ev.TaskCancelRequested(document, query))
            return
        refused = self.queryables.answer(
            leaf, query, status=self._status, plan=queries.plan(self.plan),
            task_set=lambda: queries.task_set(list(f.tasks), f.finished),
            library=f.library, solver=self._solver)  # with the requested tasks' strategies
        if refused:
            self._feed(ev.Rejected(key, refused))
