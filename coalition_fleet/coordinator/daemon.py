"""The coordinator daemon: Zenoh wired to the coordinator's collaborators.

- `Membership` (membership.py): who is in the fleet and who can be planned for;
- `Election` (leadership.py): whether this coordinator leads;
- planning.py: from the team, the tasks and the library to a plan (pure);
- queries.py: what the queryables answer;
- workers.py: ad-hoc solves and explanations, each on a bounded thread of its own;
- `MavlinkBridge`: missions for aerial units, their heartbeats.

Zenoh callbacks (and the MAVLink links' and searches' threads) only put what they received on
one queue.  One event thread takes it from there: it updates the membership, runs the
election, plans when the fleet changed (debounced, so a burst of joins or losses costs one
or two solves), publishes, and answers queries.  No Zenoh or socket call is made while a
lock is held; the one lock guards what other threads read (the plan record, the events).
Key expressions and payloads: docs/protocol.md.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import zenoh
from coalition_agent import client_config, load_config

from coalition_fleet.allocation.anytime import AnytimeSolve
from coalition_fleet.allocation.explain import explain
from coalition_fleet.allocation.model import StrategyLibrary
from coalition_fleet.allocation.solver import Incumbent
from coalition_fleet.coordinator import planning, queries
from coalition_fleet.coordinator.leadership import Election
from coalition_fleet.coordinator.membership import (
    MAX_AGENTS,
    MAX_TRAIT,
    WAITING_S,
    Agent,
    Membership,
    Registry,
)
from coalition_fleet.coordinator.planning import Context, PlanRecord
from coalition_fleet.coordinator.refusals import Refusals, refusal_message
from coalition_fleet.coordinator.workers import (
    SOLVE_LIMIT_S,
    Explainer,
    Landing,
    SolveWorker,
    reply_json,
)
from coalition_fleet.fleets import TaskSpec
from coalition_fleet.mavlink.bridge import LOST_AFTER_S, MavlinkBridge, MissionEvent
from coalition_fleet.protocol import Keys, Rejections, decode, encode, message_type

log = logging.getLogger("coalition_fleet.coordinator")
SETTLE_S = 3.0  # a new leader waits at most this for every present agent to advertise
VERIFY_S = 2.0  # a candidate's key must answer within this to count (leadership.py)
MAX_PENDING_CANDIDATES = 16  # verifications in flight; more tokens at once are not asked
SETTLE_QUIET_S = 1.0  # ... and for this long without a newcomer (robots reconnect one by one)
PLANNING_BUDGET_S = 0.25  # a plan goes out within this, the best found so far if not proved
IMPROVE_THRESHOLD = 0.01  # a later, better allocation moves robots only if it gains this much
REFUSAL_RETRY_S = 30.0  # a unit whose autopilot refused its mission is tried again after this
KEEP_REASONS = 50  # reasons kept for the next plan (a standby hears events but never plans)
MAX_QUEUED = 100_000  # events waiting for the event thread; more advertisements are dropped
__all__ = ["Coordinator", "PlanRecord", "router_config", "SOLVE_LIMIT_S"]


def router_config(listen: Sequence[str] = ("tcp/127.0.0.1:7447",),
                  connect: Sequence[str] = (), config_file: str | None = None) -> zenoh.Config:
    """The coordinator's session: by default an embedded router on `listen`, so nothing else
    has to run; `connect` joins other routers; a zenoh JSON5 file overrides everything."""
    if config_file:
        return load_config(config_file)  # checked first: zenoh's parser can crash
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


def publishing_config(config: zenoh.Config) -> zenoh.Config | None:
    """A client configuration for the session the coordinator publishes on: connected to its
    own embedded router (its first plain TCP listen endpoint, over loopback), or, for a
    coordinator that is a client, to the routers it connects to.  None where that is not
    plain (a peer, no plain TCP endpoint, credentials, access control): the coordinator then
    publishes on its main session.

    Why a session of its own: a session that holds many liveliness tokens (the main one
    subscribes to every robot's) spends time in proportion to them on each new key it
    declares or puts on; under `agent/` that is every robot's assignment key.  Measured with
    5,000 robots: a publisher declared in 857 µs there, in 86 µs from a client of the same
    router; at 10,000 the first plan's 10,000 assignments took minutes (docs/reliability.md,
    "Ten thousand robots").  The same holds for each sample received on a key the session
    has not declared, so what robots send (advertisements, acknowledgements, status) is
    subscribed to on this session too, which also holds each present robot's keys
    (`workers.Landing`)."""
    try:
        mode = json.loads(config.get_json("mode"))
        endpoints = json.loads(config.get_json(
            "listen/endpoints" if mode == "router" else "connect/endpoints"))
        user = json.loads(config.get_json("transport/auth/usrpwd/user"))
        acl = json.loads(config.get_json("access_control/enabled"))
    except (zenoh.ZError, ValueError, TypeError):
        return None
    if mode not in ("router", "client") or user or acl or not isinstance(endpoints, list):
        return None
    plain = []
    for ep in endpoints:
        proto, _, address = str(ep).partition("/")
        host, _, port = address.rpartition(":")
        if proto != "tcp" or not port.isdigit() or port == "0" or "#" in ep or "?" in ep:
            continue
        plain.append(f"tcp/{ {'0.0.0.0': '127.0.0.1', '[::]': '[::1]'}.get(host, host)}:{port}")
    if not plain:
        return None
    # a router's own endpoint (one); a client's routers, as the coordinator connects to them
    out = client_config(plain[:1] if mode == "router" else plain)
    try:  # in the same Zenoh namespace, or what it publishes would reach no one of its own
        namespace = json.loads(config.get_json("namespace"))
    except (zenoh.ZError, ValueError, TypeError):
        namespace = None
    if namespace:
        out.insert_json5("namespace", json.dumps(namespace))
    return out


# declared publishers kept (an assignment and a mission key per agent, the fleet's own keys):
# robots that come and go under new ids must not grow the table for ever
MAX_PUBLISHERS = 2 * MAX_AGENTS + 1024


class Tally:
    """A counter that Zenoh's callback threads may add to."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.value = 0

    def add(self) -> None:
        with self._lock:
            self.value += 1


@dataclass
class _Pending:
    """An improving plan's search, still running, and the incumbent that was published."""

    job: AnytimeSolve
    context: Context
    published: Incumbent


_STOP = ("stop",)


class Coordinator:
    """One fleet's coordinator (see module docstring)."""

    def __init__(self, fleet: str, tasks: Sequence[TaskSpec], library: StrategyLibrary,
                 config: zenoh.Config | None = None, *, grouping: str = "species",
                 debounce_s: float = 0.05, time_limit_s: float = 2.0,
                 planning_budget_s: float = PLANNING_BUDGET_S,
                 improve_threshold: float = IMPROVE_THRESHOLD,
                 explain_alternatives: bool = True,
                 mavlink_lost_after_s: float = LOST_AFTER_S,
                 refusal_retry_s: float = REFUSAL_RETRY_S,
                 settle_s: float = SETTLE_S, settle_quiet_s: float = SETTLE_QUIET_S,
                 species: dict[str, dict[str, float]] | None = None) -> None:
        self.keys = Keys(fleet)
        self.library = library
        self.traits = tuple(library.traits)
        self.tasks = self._checked(tasks)
        self.config = config or router_config()
        self.debounce_s = debounce_s
        self.time_limit_s = time_limit_s
        self.planning_budget_s = planning_budget_s
        self.improve_threshold = improve_threshold
        self.explain_alternatives = explain_alternatives
        self.refusal_retry_s = refusal_retry_s
        self.settle_s = settle_s
        self.settle_quiet_s = settle_quiet_s
        # collaborators
        # species: name → reference traits, from configuration (None: each species' first
        # member sets its reference)
        self.members = Membership.of(self.traits, grouping, species)
        self.election = Election()
        self.bridge = MavlinkBridge(lambda e: self._events.put(("vehicle", e)),
                                    lost_after_s=mavlink_lost_after_s)
        # owned by the event thread
        self._events: queue.Queue = queue.Queue()
        self._why: list[str] = []  # what changed since the last plan
        self._rejections = Rejections()
        self._refusals = Refusals()  # which refused robots to tell, and when
        self._progress: dict[str, tuple[str, float]] = {}  # agent → (task, progress reported)
        # agent → the task it was last told, kept after it is lost (its last report counts)
        self._last_task: dict[str, str] = {}
        self.finished: dict[str, str] = {}  # task → completed | failed (out of the task set)
        self.mission_errors = 0
        self._applied_adverts = 0  # advertisements the event thread took (load measures)
        self._repeats = Tally()  # periodic repeats dropped in the callback
        self._dropped = Tally()  # advertisements dropped in a flood
        self.plans_made = 0
        self._led_plans = 0  # plans published since this coordinator last took the lead
        self.led_at: float | None = None
        self._last_arrival = 0.0  # when an agent's presence last appeared (monotonic)
        self._last_plan = -np.inf
        self._pending: _Pending | None = None  # the search behind the last, improving plan
        self._solving: AnytimeSolve | None = None  # the newest search started
        self._sent: dict[str, planning.Sent] = {}  # agent → what it was last told it holds
        self._told: set[str] = set()  # agents this coordinator has sent an assignment to
        self._resend: set[str] = set()  # agents to tell again (restarted processes)
        self._published_tasks: dict | None = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._queryables: list = []
        # read by other threads (guarded by the lock; each is replaced whole)
        self._lock = threading.Lock()
        self.plan = PlanRecord()
        self.events: list[tuple[float, str]] = []
        self.session: zenoh.Session | None = None
        self._publishing: zenoh.Session | None = None  # publishing_config; else self.session
        self._landing: Landing | None = None  # robots' keys held at our router (publishing)
        self._landing_swept = 0.0  # when agents without a token were last released from it
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def _checked(self, tasks: Sequence[TaskSpec]) -> list[TaskSpec]:
        names = {t.name for t in self.library.tasks}
        unknown = [t.name for t in tasks if t.name not in names]
        if unknown:
            raise ValueError(f"tasks {unknown} have no strategies in the library")
        return list(tasks)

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
        k, put = self.keys, self._events.put

        def on_sample(kind: str) -> Callable:
            return lambda sample: put((kind, str(sample.key_expr), sample.payload.to_bytes()))

        applied = self.members.last_advert  # written by the event thread only

        def on_advert(sample) -> None:
            """Periodic repeats of an applied advertisement stop here (a byte comparison);
            past MAX_QUEUED events an advertisement is dropped and counted: a flood costs
            bounded memory, and the agent's next repeat brings it back."""
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            if applied.get(k.agent_id(key)) == payload:
                self._repeats.add()
            elif self._events.qsize() >= MAX_QUEUED:
                self._dropped.add()
            else:
                put(("advert", key, payload))

        def on_token(kind: str) -> Callable:
            return lambda sample: put((kind, str(sample.key_expr),
                                       sample.kind == zenoh.SampleKind.PUT))

        # what robots send comes in on the publishing session, which holds no liveliness
        # tokens: a session computes the route of each sample on a key it has not declared
        # in time proportional to the keys it holds under agent/, and the main session holds
        # every robot's token (docs/reliability.md, "Ten thousand robots"); that session
        # also holds each present robot's keys (`Landing`)
        d = self._publishing or s
        self._subs = [
            s.liveliness().declare_subscriber(k.agents("alive"), on_token("alive"),
                                              history=True),
            d.declare_subscriber(k.agents("advertisement"), on_advert),
            d.declare_subscriber(k.agents("ack"), on_sample("ack")),
            d.declare_subscriber(k.agents("status"), on_sample("status")),
            s.liveliness().declare_subscriber(k.coordinator("candidate/*"),
                                              on_token("candidate"), history=True),
        ]
        e = self.election
        e.name = f"{e.epoch}-{s.zid()}-{threading.get_ident() % 10**6}"
        mine = k.coordinator(f"candidate/{e.name}")
        # the answer that verifies this candidacy (leadership.py): a constant, given in the
        # callback itself, so that two coordinators starting at once verify each other
        self._candidate_queryable = s.declare_queryable(
            mine, lambda query: query.reply(query.key_expr, b""))
        self._candidacy = s.liveliness().declare_token(mine)
        self._token = s.liveliness().declare_token(k.coordinator("alive"))  # agents re-advertise
        # who else is standing, asked outright: the subscriber's history may come later,
        # and a younger coordinator must not lead (and publish) even for a moment
        for reply in s.liveliness().get(k.coordinator("candidate/*"), timeout=2.0):
            if reply.ok is not None:
                name = str(reply.ok.key_expr).rsplit("/", 1)[-1]
                if self.election.seen(name, True):
                    self.election.verified(name, self._verify(name))
        self._solver = SolveWorker(lambda key, why: put(("reject", key, why)))
        self._explainer = Explainer(lambda n, e: put(("explained", n, e)))
        self._mark("coordinator started")
        self._elect()
        self._thread = threading.Thread(target=self._run, daemon=True, name="coordinator")
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._events.put(_STOP)
        job = self._solving
        if job is not None:  # a search still running stops at its next node
            job.cancel()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
        for worker in ("_solver", "_explainer"):
            if hasattr(self, worker):
                getattr(self, worker).close()
        self.bridge.close()
        if self._landing is not None:
            self._landing.close()
            self._landing = None
        if self._publishing is not None:
            self._publishing.close()
            self._publishing = None
        if self.session is not None:
            self.session.close()
            self.session = None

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

        self._events.put(("call", job))
        if not done.wait(timeout):
            raise TimeoutError("the coordinator's event thread did not answer")
        if "error" in box:
            raise box["error"]
        return box.get("value")

    def status(self) -> dict:
        """Role, team, agents, vehicles, rejections and recent events (coordinator/status)."""
        return self._call(self._status)

    def set_tasks(self, tasks: Sequence[TaskSpec]) -> None:
        """Replace the task set (e.g. TASKS.toml edited); tasks need library strategies."""
        tasks = self._checked(tasks)
        self._call(lambda: self._set_tasks(tasks))

    def note(self, text: str) -> None:
        """Add an event to the coordinator's timeline (the demo's own actions, say)."""
        self._event(text)

    @property
    def registry(self) -> Registry:
        """A copy of the live registry (all admitted agents)."""
        return self._call(lambda: self.members.registry.snapshot(self.members.registry.agents))

    @property
    def alive(self) -> set[str]:
        return self._call(lambda: set(self.members.alive))

    @property
    def acks(self) -> dict[str, int]:
        return self._call(lambda: dict(self.members.acks))

    @property
    def rejections(self) -> Rejections:
        return self._call(lambda: Rejections(dict(self._rejections.counts),
                                             list(self._rejections.recent)))

    @property
    def adverts_seen(self) -> int:
        """Advertisements taken off the bus: applied, or recognised as repeats."""
        return self._applied_adverts + self._repeats.value

    @property
    def leading(self) -> bool:
        return self.election.leading

    @property
    def epoch(self) -> int:
        return self.election.epoch

    @property
    def candidates(self) -> set[str]:
        return self._call(lambda: set(self.election.candidates))

    def active_tasks(self) -> list[TaskSpec]:
        return [t for t in self.tasks if t.name not in self.finished]

    # ------------------------------------------------------------------ the event thread
    def _run(self) -> None:
        while True:
            try:
                ev = self._events.get(timeout=self._timeout())
            except queue.Empty:
                ev = None
            while ev is not None:  # everything queued, then one look at planning
                if ev is _STOP:
                    return
                self._handle_safely(ev)
                try:
                    ev = self._events.get_nowait()
                except queue.Empty:
                    ev = None
            try:
                self._retry_refused()
                self._step()
            except Exception:  # a planning bug must not kill the daemon
                log.exception("planning failed")

    def _handle_safely(self, ev: tuple) -> None:
        try:
            self._handlers[ev[0]](self, *ev[1:])
        except Exception:  # one bad event must not stop the rest
            log.exception("coordinator event %s failed", ev[0])

    def _timeout(self) -> float | None:
        """Seconds until the event thread has something to do unprompted, or None."""
        now = time.monotonic()
        due = [at - now for _, at in self.members.mission_refused.values()]
        if self._why and self.election.leading:
            due.append(self._last_plan + self.debounce_s - now)
            if not self._led_plans:  # the settle bound, or the quiet time if still to come
                quiet = self._last_arrival + self.settle_quiet_s
                bound = (self.led_at or now) + self.settle_s
                due.append((min(quiet, bound) if quiet > now else bound) - now)
        return max(0.0, min(due)) if due else None

    def _step(self) -> None:
        """Plan, if the fleet changed and planning is due; or settle an improving plan."""
        if not self.election.leading:
            self._drop_pending()  # a standby publishes nothing
            del self._why[:-KEEP_REASONS]
            return
        now = time.monotonic()
        if self._why:
            if now < self._last_plan + self.debounce_s or not self._settled(now):
                return
            self._drop_pending()  # the team or the tasks changed: that search is moot
            self._replan()
            self._last_plan = time.monotonic()
        elif self._pending is not None and self._pending.job.done:
            self._conclude()

    def _settled(self, now: float) -> bool:
        """A new leader's first plan waits (at most `settle_s`) until every agent present has
        advertised and none has come for `settle_quiet_s`, so it is made for the whole team
        and keeps agents where they are.  The quiet time matters after a restart with the
        embedded router: robots reconnect one by one, and each had advertised by the time
        the next came, so first plans covered 1-4 of 10-12 robots (issue 15)."""
        if self._led_plans or now >= (self.led_at or now) + self.settle_s:
            return True
        m = self.members
        if not m.alive:  # nobody yet: an empty first plan would end the wait for the fleet
            return False
        return m.alive <= set(m.adverts) and now >= self._last_arrival + self.settle_quiet_s

    # ------------------------------------------------------------------ events
    def _reject(self, key: str, reason: str) -> None:
        self._rejections.add(str(key), reason)
        log.warning("rejected %s: %s", key, reason)
        if message_type(key) == "advertisement/1":
            self._refuse(self.keys.agent_id(key), reason)

    def _refuse(self, aid: str, reason: str) -> None:
        """Tell a robot that its advertisement was refused, and what one must contain, on
        its own key (the key's agent: identity is the key's, never the payload's)."""
        if not self.election.leading or self.session is None or \
                not self._refusals.due(aid, reason, time.monotonic()):
            return
        m = self.members.registry
        msg = refusal_message(aid, self.election.epoch, reason, self.traits, MAX_TRAIT,
                              sorted(m.reference) if m.configured else None)
        try:  # not a cached publisher: made-up ids must not grow the coordinator
            (self._publishing or self.session).put(self.keys.agent(aid, "refusal"), encode(msg),
                             congestion_control=zenoh.CongestionControl.DROP)
        except (zenoh.ZError, ValueError) as exc:  # closing; an id no key can carry
            log.debug("refusal to %s not sent: %s", aid, exc)

    def _event(self, text: str) -> None:
        with self._lock:
            self.events = (self.events + [(time.time(), text)])[-200:]

    def _mark(self, why: str) -> None:
        """Something the plan depends on changed: plan again."""
        self._why.append(why)
        self._event(why)

    def _on_alive(self, key: str, present: bool) -> None:
        aid = self.keys.agent_id(key)
        if aid is None:
            return
        if self._landing is not None:
            self._landing.present(aid, present)
        if present:
            self._last_arrival = time.monotonic()
            agent = self.members.appeared(aid)
            if agent is not None:
                self._admit(agent, f"agent {aid} joined")
            return
        self.bridge.detach(aid)  # its mission is cleared if the vehicle still answers
        if self.members.vanished(aid):
            self._mark(f"agent {aid} lost")

    def _admit(self, agent: Agent, why: str) -> None:
        member = agent.id in self.members.registry.agents
        try:
            changed = self.members.admit(agent)
        except ValueError as exc:
            self._reject(self.keys.agent(agent.id, "advertisement"), str(exc))
            if member:  # its changed traits no longer fit: it left the team
                self._mark(f"agent {agent.id} refused")
            return
        if changed:
            self._mark(why)
        self._attach_vehicle(agent)

    def _attach_vehicle(self, agent: Agent) -> None:
        if not self.election.leading:
            return  # only the leader talks to vehicles
        m = agent.mavlink
        if m is None:  # (no longer) a vehicle: nothing to wait for
            self.bridge.detach(agent.id)
            self.members.vehicle_lost.discard(agent.id)
            self.members.mission_refused.pop(agent.id, None)
            return
        try:
            self.bridge.attach(agent.id, m["system"], m["component"], m["endpoint"])
        except (ValueError, OSError) as exc:  # e.g. a host that does not resolve
            self._reject(self.keys.agent(agent.id, "advertisement"), str(exc))
            self.members.vehicle_lost.add(agent.id)  # it cannot be sent missions

    def _on_advert(self, key: str, payload: bytes) -> None:
        aid = self._agent_of(key)
        if aid is None:
            return
        self._applied_adverts += 1
        m = self.members
        if m.repeat(aid, payload):  # the periodic repeat: already applied
            return
        try:
            msg = decode(payload, "advertisement/1")
        except ValueError as exc:
            self._reject(key, str(exc))
            return
        if msg["id"] != aid:
            self._reject(key, f"advertisement for {msg['id']!r} on {aid!r}'s key")
            return
        mav = msg.get("mavlink")
        if mav is not None:
            try:
                self.bridge.check(aid, mav["system"], mav["component"], mav["endpoint"])
            except ValueError as exc:
                self._reject(key, str(exc))
                return
        agent = Agent(aid, msg["species"], {t: float(v) for t, v in msg["traits"].items()}, mav)
        if m.restarted(aid, msg.get("session")):
            self._resend.add(aid)  # the same id in a new process: tell it again
            self._mark(f"agent {aid} restarted")
        known = aid in m.registry.agents
        held = msg.get("holds")
        expired = m.expired
        m.advertised(agent, held.get("task") if held else None, time.monotonic())
        if self._landing is not None:  # its keys held at our router (workers.Landing)
            now = time.monotonic()
            if m.expired != expired and now >= self._landing_swept + WAITING_S:
                self._landing_swept = now  # advertisements without a token: let them go
                self._landing.keep(m.alive | set(m.waiting))
            if aid in m.alive or aid in m.waiting:
                self._landing.sent(aid, "advertisement")
        if aid in m.alive:
            self._admit(agent, f"agent {aid} {'changed traits' if known else 'joined'}")
        if m.registry.agents.get(aid) == agent:
            m.last_advert[aid] = payload  # accepted: repeats of it can skip checks
            self._refusals.accepted(aid)

    def _agent_of(self, key: str) -> str | None:
        """The agent a key belongs to; None, rejected and counted, for a key that names none
        (a shard that is not the id's, docs/protocol.md, "Keys"), before any decoding."""
        aid = self.keys.agent_id(key)
        if aid is None:
            self._reject(key, f"{key} is no agent's key in fleet {self.keys.fleet!r}")
        return aid

    def _from_agent(self, key: str, payload: bytes, tag: str) -> tuple[str, dict] | None:
        """(agent id, message) of an agent's own message; None (rejected, counted) for a
        malformed one or one about another agent than the key's."""
        aid = self._agent_of(key)
        if aid is None:
            return None
        try:
            msg = decode(payload, tag)
        except ValueError as exc:
            self._reject(key, str(exc))
            return None
        if msg["agent"] != aid:
            self._reject(key, f"{tag} for {msg['agent']!r} on {aid!r}'s key")
            return None
        if self._landing is not None and aid in self.members.alive:
            self._landing.sent(aid, key.rsplit("/", 1)[-1])  # its key held at our router
        return aid, msg

    def _on_ack(self, key: str, payload: bytes) -> None:
        got = self._from_agent(key, payload, "ack/1")
        if got is None:
            return
        aid, msg = got
        if msg.get("epoch", self.election.epoch) != self.election.epoch:
            log.debug("ack from %s for another coordinator's epoch", aid)
            return  # about an earlier coordinator's (or leader's) assignment
        held = self._sent.get(aid, (None,))[0]
        if msg.get("task") != held:  # about an assignment since replaced: nothing to do
            log.debug("stale ack from %s for %r (holds %r)", aid, msg.get("task"), held)
            return
        if msg["state"] == "accepted":
            self.members.acks[aid] = msg["plan"]
        elif held is not None and aid not in self.members.released:
            self.members.released.add(aid)
            self._mark(f"agent {aid} released its assignment")

    def _on_status(self, key: str, payload: bytes) -> None:
        got = self._from_agent(key, payload, "task_status/1")
        if got is None:
            return
        aid, msg = got
        task = msg["task"]
        if task not in {t.name for t in self.tasks}:
            self._reject(key, f"status for unknown task {task!r}")
            return
        if self._sent.get(aid, (None,))[0] != task:
            if not self.members.available(aid):  # planned around: stale news, not bad ...
                if not (msg["state"] in ("completed", "failed") and
                        self._last_task.get(aid) == task):
                    log.debug("status from %s, planned around, for %r", aid, task)
                    return
                # ... except the last word of a robot that finished its task and left: the
                # report and the robot's leaving race, and its leaving may come first
            else:
                self._reject(key, f"status for task {task!r}, which {aid!r} is not assigned to")
                return
        if msg.get("progress") is not None:
            self._progress[aid] = (task, float(msg["progress"]))
        if msg["state"] in ("completed", "failed") and task not in self.finished:
            self.finished[task] = msg["state"]
            self._mark(f"task {task} {msg['state']} (reported by {msg['agent']})")

    def _on_candidate(self, key: str, present: bool) -> None:
        name = key.rsplit("/", 1)[-1]
        if self.election.seen(name, present):  # asked on a thread of its own: one RTT
            if len(self.election.pending) > MAX_PENDING_CANDIDATES:
                self.election.verified(name, None)  # a flood of tokens: not worth asking
            else:
                threading.Thread(target=lambda: self._events.put(
                    ("verified", name, self._verify(name))), daemon=True,
                    name="verify-candidate").start()
        self._elect(joined=present and name != self.election.name)

    def _on_verified(self, name: str, replier: str | None) -> None:
        self.election.verified(name, replier)
        self._elect(joined=name in self.election.candidates)

    def _verify(self, name: str) -> str | None:
        """The session id that answers a query on candidate `name`'s key, or None."""
        session = self.session
        if session is None:
            return None
        try:
            for reply in session.get(self.keys.coordinator(f"candidate/{name}"),
                                     timeout=VERIFY_S):
                if reply.ok is not None and reply.replier_id is not None:
                    return str(getattr(reply.replier_id, "zid", reply.replier_id))
        except zenoh.ZError:  # the session is closing: nobody verified
            return None
        return None

    def _on_query(self, leaf: str, query) -> None:
        if leaf == "solve":  # slow: on the solve worker, which replies
            if not self._solver.submit(query):
                reason = "busy: the solve worker is full, try again later"
                self._reject(str(query.key_expr), reason)
                with query:
                    query.reply_err(reason.encode())
            return
        answer = {"status": self._status, "plan": lambda: queries.plan(self.plan),
                  "tasks": lambda: queries.task_set(self.tasks, self.finished),
                  "strategies": lambda: queries.strategies(self.library)}[leaf]
        with query:
            try:
                doc = answer()
                if doc is None:
                    query.reply_err(b"no plan yet")
                else:
                    reply_json(query, doc)
            except zenoh.ZError as exc:  # the querier left, or we are closing
                log.debug("reply to %s not sent: %s", leaf, exc)

    def _on_explained(self, number: int, explanation: dict) -> None:
        """An explanation is ready: into the plan record, and on the bus."""
        if number != self.plan.number or not self.election.leading:
            return  # a newer plan has replaced it (its own explanation follows)
        with self._lock:
            message = dict(self.plan.message or {}, explanation=explanation)
            self.plan = PlanRecord(self.plan.number, self.plan.assignments, message,
                                   self.plan.at)
        self._put(self.keys.explanation, {"schema": "explanation/1", "plan": number,
                                          "explanation": explanation})

    def _on_vehicle(self, e: MissionEvent) -> None:
        """A vehicle's news: on the bus, and into planning."""
        v = self.bridge.states().get(e.agent, {})
        msg = {"schema": "mission/1", "agent": e.agent, "state": e.kind, "plan": e.plan,
               "task": e.task, "seq": e.seq, "result": e.result, "detail": e.detail[:1024]}
        if v:
            msg.update(system=v["system"], component=v["component"])
        self._put(self.keys.agent(e.agent, "mission"), msg)
        m = self.members
        if e.agent not in m.registry.agents:
            return
        held = self._sent.get(e.agent, (None,))[0]
        if e.kind == "lost":
            log.warning("agent %s: MAVLink %s", e.agent, e.detail)
            if e.agent not in m.vehicle_lost:
                m.vehicle_lost.add(e.agent)
                self._mark(f"agent {e.agent}: vehicle lost ({e.detail})")
        elif e.kind == "online":  # a refusal stands until its retry time
            if e.agent in m.vehicle_lost:
                m.vehicle_lost.discard(e.agent)
                self._mark(f"agent {e.agent}: vehicle heartbeat back")
        elif e.kind in ("refused", "failed"):
            self.mission_errors += 1
            what = e.result or e.detail
            log.warning("agent %s: mission for %s %s: %s", e.agent, e.task, e.kind, what)
            text = f"agent {e.agent}: mission for {e.task or 'release'} {e.kind} ({what})"
            # a refused mission for the task it holds: plan around the unit
            if e.task is not None and e.task == held and e.agent not in m.mission_refused:
                m.mission_refused[e.agent] = (f"mission for {e.task} {e.kind}: {what}",
                                              time.monotonic() + self.refusal_retry_s)
                self._mark(text)
            else:
                self._event(text)
        elif e.kind in ("accepted", "cleared"):
            self._event(f"agent {e.agent}: mission {e.kind}"
                        + (f" for {e.task}" if e.task else ""))

    _handlers: dict[str, Callable] = {
        "alive": _on_alive, "advert": _on_advert, "ack": _on_ack, "status": _on_status,
        "candidate": _on_candidate, "verified": _on_verified, "query": _on_query,
        "explained": _on_explained,
        "vehicle": _on_vehicle,
        "reject": _reject,
        "wake": lambda self: None,  # a search found something or ended: look at planning
        "call": lambda self, job: job(),
    }

    def _retry_refused(self) -> None:
        """Units whose mission was refused are tried again after `refusal_retry_s` (a busy
        or not-yet-ready autopilot gets another chance; one that keeps refusing costs one
        attempt per period)."""
        now = time.monotonic()
        refused = self.members.mission_refused
        for aid in [a for a, (_, at) in refused.items() if at <= now]:
            del refused[aid]
            self._mark(f"agent {aid}: trying its vehicle again after a refused mission")

    def _set_tasks(self, tasks: list[TaskSpec]) -> None:
        old = [t.name for t in self.tasks]
        self.tasks = tasks
        self.finished = {k: v for k, v in self.finished.items() if k in {t.name for t in tasks}}
        if old != [t.name for t in tasks]:
            self._mark(f"task set changed: {', '.join(t.name for t in tasks)}")

    def _status(self) -> dict:
        out = queries.status(self.keys.fleet, self.election, self.members, self.plan,
                             self.traits, self.tasks, self.finished, self.bridge.states(),
                             self.bridge.link_stats(), self.mission_errors,
                             self._rejections, self.plans_made, self.events)
        out["adverts"] = {"applied": self._applied_adverts, "repeats": self._repeats.value,
                          "dropped_in_floods": self._dropped.value,
                          "waiting": len(self.members.waiting),
                          "expired_unpresent": self.members.expired}
        out["progress"] = planning.task_progress(self.plan.assignments, self._progress)
        return out

    # ------------------------------------------------------------------ leadership
    def _elect(self, joined: bool = False) -> None:
        if self.session is None or self._stop.is_set():
            return
        decision = self.election.decide(joined)
        if decision == "lead":
            self._take_lead()
        elif decision == "stand by":
            self._stand_by()
        elif decision == "re-stamp":
            self._resend |= set(self.members.registry.agents)
            # and whoever joins later (after a healed split, robots come back one by one):
            # every agent hears the new epoch once, idle ones too, so none is left holding
            # another coordinator's assignment
            self._told.clear()
            self._mark("another coordinator appeared: assignments re-stamped")

    def _take_lead(self) -> None:
        s, k = self.session, self.keys
        self.led_at = self._last_arrival = time.monotonic()
        self._told, self._sent = set(), {}  # everyone hears this leader's plan
        self._led_plans = 0
        self._published_tasks = None

        def on_query(leaf: str) -> Callable:
            return lambda query: self._events.put(("query", leaf, query))

        self._queryables = [s.declare_queryable(k.coordinator(leaf), on_query(leaf))
                            for leaf in ("status", "plan", "tasks", "strategies", "solve")]
        for agent in list(self.members.registry.agents.values()):
            self._attach_vehicle(agent)
        self._mark("leading the fleet")

    def _stand_by(self) -> None:
        for q in self._queryables:
            q.undeclare()
        self._queryables = []
        for aid in list(self.members.registry.agents):
            self.bridge.detach(aid, clear_first=False)  # one ground station per vehicle
        self._drop_pending()
        self._event("standing by: an older coordinator leads")
        log.warning("fleet %s: another coordinator leads; standing by", self.keys.fleet)

    # ------------------------------------------------------------------ planning
    def _replan(self) -> dict:
        why, self._why = self._why, []
        m = self.members
        reg = m.planned()
        before = dict(self.plan.assignments)
        if not self._led_plans:  # new leader: keep agents on what they say they hold
            before = {a: t for a, t in m.holds.items() if t is not None}
        resend, self._resend = self._resend, set()
        number = self.plan.number + 1
        ctx = planning.context(reg, self.active_tasks(), self.library, before)
        reason = "; ".join(why)
        t0 = time.perf_counter()
        final = None
        if ctx.team is None or not ctx.tasks:
            after, msg = planning.empty(number, reason, ctx)
        else:
            job = AnytimeSolve(ctx.team.Q, ctx.team.N, ctx.Y, "auto", self.time_limit_s,
                               on_change=lambda: self._events.put(("wake",)))
            self._solving = job
            job.start()
            self._await(job, self.planning_budget_s)
            if not job.done:  # at least one allocation to publish, unless there is none
                self._await(job, None, first=True)
            if self._stop.is_set() or not self.election.leading:
                job.cancel()  # closed or stood down meanwhile: a standby publishes nothing
                return {}
            if job.error is not None:
                raise job.error
            if job.done:
                final = job.result
                ctx = self._present(ctx, final)
                after, msg = planning.fill(number, reason, ctx, final, final.status)
            else:  # the best so far goes out now; the search goes on (_conclude)
                inc = job.best
                ctx = self._present(ctx, inc)
                after, msg = planning.fill(number, reason, ctx, inc, "improving")
                self._pending = _Pending(job, ctx, inc)
        msg["solve_time_s"] = time.perf_counter() - t0
        self._publish(number, after, msg, resend | set(reg.agents) - self._told, ctx, final)
        return msg

    def _present(self, ctx: Context, a) -> Context:
        """`ctx` without the agents lost while the search ran, where allocation `a` still
        fits those that remain (planning.without): a plan never names an agent already
        known gone when it can do without it.  The loss has queued a re-plan anyway."""
        gone = {aid for aid in ctx.agents if not self.members.available(aid)}
        return planning.without(ctx, gone, a.X) or ctx

    def _await(self, job: AnytimeSolve, timeout: float | None, first: bool = False) -> None:
        """Handle events while `job` searches, until it ends (or, with `first`, has an
        incumbent) or `timeout` passes.  Events are handled but nothing is planned."""
        deadline = np.inf if timeout is None else time.monotonic() + timeout
        while not (job.done or (first and job.best is not None)) and not self._stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                return
            try:
                ev = self._events.get(timeout=None if np.isinf(left) else left)
            except queue.Empty:
                return
            if ev is _STOP:
                self._events.put(_STOP)  # for the main loop, once we are out of here
                return
            self._handle_safely(ev)

    def _drop_pending(self) -> None:
        if self._pending is not None:
            self._pending.job.cancel()
            self._pending = None

    def _conclude(self) -> None:
        """The search behind an improving plan has ended: publish what it proved."""
        pending, self._pending = self._pending, None
        job, ctx, shown = pending.job, pending.context, pending.published
        if job.error is not None:
            raise job.error
        a = job.result
        number = self.plan.number + 1
        ctx.before = dict(self.plan.assignments)
        final, status, moved = planning.settle(shown, a, self.improve_threshold)
        if moved:
            reason = f"improved: objective {shown.objective:.6g} → {a.objective:.6g} ({a.status})"
        elif a.objective is not None:
            reason = (f"search ended ({a.status}); the published allocation is kept "
                      f"(objective {shown.objective:.6g}, best {a.objective:.6g})")
        else:
            reason = f"search ended ({a.status}); the published allocation is kept"
        ctx = self._present(ctx, final)
        after, msg = planning.fill(number, reason, ctx, final, status)
        msg["solve_time_s"] = a.solve_time_s
        self._publish(number, after, msg, set(), ctx, final)

    # ------------------------------------------------------------------ publishing
    def _put(self, key: str, message: dict) -> None:
        """Everything the coordinator publishes goes through one session, so in order: the
        plan before its assignments (the publishing session, see `publishing_config`)."""
        session = self._publishing or self.session
        if session is None:
            return
        p = self._pubs.get(key)
        try:
            if p is None:
                if len(self._pubs) >= MAX_PUBLISHERS:  # churn of ids: the oldest key goes
                    self._pubs.pop(next(iter(self._pubs))).undeclare()
                p = self._pubs[key] = session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK,
                    priority=zenoh.Priority.INTERACTIVE_HIGH)
            p.put(encode(message))
        except zenoh.ZError as exc:  # closing
            log.debug("not published on %s: %s", key, exc)

    def _publish(self, number: int, after: dict[str, str], msg: dict, resend: set[str],
                 ctx: Context, final) -> None:
        """The plan first, then the assignments it contains (to each agent whose task,
        strategy or coalition changed, or who must hear it again), the coalitions and the
        missions; the explanation follows from the explainer, never delaying any of them."""
        self._sent, tell = planning.dispatch(self._sent, after, msg, resend)
        with self._lock:  # queries answer from this plan from now on
            self.plan = PlanRecord(number, after, msg, time.time())
        self._put(self.keys.plan, msg)
        epoch = self.election.epoch
        where = {t.name: t.location for t in self.tasks}
        for aid, held in tell.items():
            self._progress.pop(aid, None)  # what it reported was for the task it held
            if held[0] is not None:
                self._last_task.pop(aid, None)  # newest last, so the oldest go first
                self._last_task[aid] = held[0]
                if len(self._last_task) > MAX_PUBLISHERS:  # ids churning: bounded
                    self._last_task.pop(next(iter(self._last_task)))
            elif self.members.available(aid):  # released while here: it holds nothing
                self._last_task.pop(aid, None)
            self._put(self.keys.agent(aid, "assignment"),
                      planning.assignment(epoch, number, aid, held, where.get(held[0])))
        for c in msg.get("coalitions", []):
            self._put(self.keys.task(c["task"]), c)
        self._send_missions(number, after)
        tasks = queries.task_set(self.tasks, self.finished)
        if tasks != self._published_tasks:  # the task set or a task's state changed
            self._put(self.keys.task_set, tasks)
            self._published_tasks = tasks
        if final is not None:
            self._explainer.submit(number, self._explanation(ctx, final))
        self._told |= set(tell)
        self.plans_made += 1
        self._led_plans += 1
        self._event(f"plan {number}: {msg['status']}, {len(tell)} agents told")

    def _explanation(self, ctx: Context, a) -> Callable[[], dict]:
        team = ctx.team
        if team is None:
            return lambda: {"summary": "no agents" if not ctx.agents else "no tasks"}
        return lambda: explain(team.Q, team.N, ctx.Y, a, [t.name for t in ctx.tasks],
                               list(self.traits), list(team.species),
                               max_alternatives=24 if self.explain_alternatives else 0)

    def _send_missions(self, number: int, after: dict[str, str]) -> None:
        """Every aerial unit's mission for its task in this plan (none: cleared); the bridge
        sends only what changed."""
        where = {t.name: t.location for t in self.tasks}
        for aid, agent in list(self.members.registry.agents.items()):
            if agent.mavlink:
                task = after.get(aid)
                self.bridge.assign(aid, number, task, where.get(task) if task else None)
