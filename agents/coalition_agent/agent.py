"""`FleetAgent`: one robot on the bus (docs/sdk.md)."""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable, Sequence

import msgpack
import zenoh

from .assignments import assignment_problem
from .config import client_config
from .inbox import Closed, Empty, Inbox
from .keys import Keys, check_name
from .messages import REGISTRY, Assignment, Refusal
from .version import PROTOCOL

log = logging.getLogger("coalition_agent")
STATES = ("underway", "completed", "failed")
MAX_REFUSAL_BYTES = REGISTRY["refusal/1"].limit  # a refusal/1 is small; bigger is not read
MAX_ASSIGNMENT_BYTES = REGISTRY["assignment/1"].limit
MAX_INBOX = 10_000  # what arrived and what was asked for, waiting for the agent's thread
POSE_PERIOD_S = 0.5  # poses leave at most twice a second; a faster caller's latest one wins
# acks and statuses leave at least this far apart, each: the secure router drops a robot's
# acks or statuses closer than 10 ms apart (examples/security, downsampling at 100 Hz), and
# an event dropped would be lost, so the SDK keeps well clear of that
EVENT_GAP_S = 0.05
NO_COORDINATOR_S = 5.0  # a robot that sees no coordinator of its fleet this long says so


def _within(value: float, name: str, lo: float, hi: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(f"{name} must be a number in [{lo:g}, {hi:g}], got {value!r:.40}")
    return v


class FleetAgent:
    """One robot on the bus.

    `on_assignment(assignment)` is called with each new assignment, an `Assignment` record
    (`coalition_agent.messages`: `.plan`, `.task`, None when released, …).
    `on_refusal(refusal)` is called when the coordinator refuses this robot's advertisement
    (a `Refusal`: `.reason`, and the `.traits` an advertisement must give); the last one is
    also in `refusal` (None once an assignment arrives) and logged as a warning.  Records
    still read as the dicts they were until 2026-12-25 (`a["task"]`), for one release.
    Both run on the agent's own thread, never on Zenoh's: the Zenoh callbacks only put what
    arrives on a bounded `Inbox` (`inbox_size`, MAX_INBOX by default; beyond it, dropped
    and counted in `dropped`), so a slow callback delays this robot's later messages but
    never the bus.  The same thread advertises every `advertise_every_s` seconds.
    """

    def __init__(self, fleet: str, agent_id: str, species: str, traits: dict[str, float], *,
                 connect: Sequence[str] = ("tcp/127.0.0.1:7447",),
                 config: zenoh.Config | None = None,
                 mavlink: dict | None = None,
                 on_assignment: Callable[[Assignment], None] | None = None,
                 on_refusal: Callable[[Refusal], None] | None = None,
                 advertise_every_s: float = 2.0, auto_ack: bool = True,
                 inbox_size: int = MAX_INBOX,
                 no_coordinator_s: float = NO_COORDINATOR_S) -> None:
        self.keys = Keys(fleet)
        self.id = check_name(agent_id, "agent id")
        self.species = check_name(species, "species")
        self.traits = {k: float(v) for k, v in traits.items()}
        self.mavlink = mavlink
        self.on_assignment = on_assignment
        self.on_refusal = on_refusal
        self.advertise_every_s = advertise_every_s
        self.auto_ack = auto_ack
        self._config = config or client_config(connect)
        self._where = "the routers of its zenoh configuration" if config is not None \
            else ", ".join(connect)
        self.no_coordinator_s = no_coordinator_s
        self.coordinator_up = False  # a coordinator of this fleet holds coordinator/alive
        self._alone_since = 0.0  # monotonic: since when no coordinator has been seen
        self._alone_said = False  # the warning for this absence is logged
        self._lock = threading.RLock()
        self._nonce = f"{os.getpid()}-{time.monotonic_ns()}"  # tells a restart from a repeat
        self._stop = threading.Event()
        self._inbox = Inbox(inbox_size)
        self._thread: threading.Thread | None = None
        self._pose: dict | None = None  # the latest pose asked for, not yet sent
        self._pose_sent = -math.inf  # when the last pose left (monotonic)
        self._events_lock = threading.Lock()  # acks and statuses: paced (_put_event)
        self._events_sent: dict[int, float] = {}
        self.assignment: Assignment | None = None
        self.refusal: Refusal | None = None  # why the coordinator last refused us (class doc)
        self.session: zenoh.Session | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> FleetAgent:
        self.session = zenoh.open(self._config)
        s = self.session
        self._token = s.liveliness().declare_token(self.keys.agent(self.id, "alive"))
        self._advert = s.declare_publisher(self.keys.agent(self.id, "advertisement"),
                                           congestion_control=zenoh.CongestionControl.BLOCK)
        self._ack = s.declare_publisher(self.keys.agent(self.id, "ack"),
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        self._status = s.declare_publisher(self.keys.agent(self.id, "status"),
                                           congestion_control=zenoh.CongestionControl.BLOCK)
        # a pose is soon outdated by the next: never worth blocking for
        self._pose_pub = s.declare_publisher(self.keys.agent(self.id, "pose"),
                                             congestion_control=zenoh.CongestionControl.DROP)
        put = self._inbox.put  # the callbacks only enqueue (no Zenoh call inside them)
        self._sub = s.declare_subscriber(
            self.keys.agent(self.id, "assignment"),
            lambda sample: put(("assignment", sample.payload.to_bytes())))
        self._refusals = s.declare_subscriber(
            self.keys.agent(self.id, "refusal"),
            lambda sample: put(("refusal", sample.payload.to_bytes())))
        # a coordinator (re)starting or taking over hears from us at once, not in 2 s; one
        # that is up already is asked for (not the subscriber's history: its sample would
        # look like a newcomer, and the robot would advertise twice at start), and tells the
        # robot it is not alone (None: present, no news to advertise on)
        self._alone_since = time.monotonic()
        self._coordinators = s.liveliness().declare_subscriber(
            self.keys.coordinator("alive"),
            lambda sample: put(("coordinator", sample.kind == zenoh.SampleKind.PUT)))
        s.liveliness().get(self.keys.coordinator("alive"), lambda reply: put(
            ("coordinator", None)) if reply.ok is not None else None, timeout=10)
        self.advertise()
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"agent-{self.id}")
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._inbox.close()  # the thread does what was queued, then ends
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5)
        if self.session is not None:
            self.session.close()  # undeclares the token: the coordinator sees us leave
            self.session = None

    @property
    def dropped(self) -> int:
        """What arrived (or was asked for) while the agent's inbox was full, and was lost."""
        return self._inbox.dropped

    def __enter__(self) -> FleetAgent:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self) -> None:
        """The agent's own thread: assignments, advertisements asked for, coordinators
        appearing and the periodic advertisement, in order; what was asked for before
        `close()` is still sent."""
        every = self.advertise_every_s if self.advertise_every_s > 0 else None
        due = time.monotonic() + every if every else None
        while True:
            pose_due = self._pose_sent + POSE_PERIOD_S if self._pose is not None else None
            alone_due = None if self.coordinator_up or self._alone_said \
                else self._alone_since + self.no_coordinator_s
            wake = min((t for t in (due, pose_due, alone_due) if t is not None), default=None)
            try:
                item = self._inbox.get(timeout=None if wake is None
                                       else max(0.0, wake - time.monotonic()))
            except Empty:
                item = ("tick",)
            except Closed:  # close(): everything before is done
                return
            try:
                now = time.monotonic()
                if item[0] == "tick" and due is not None and now >= due:
                    item, due = ("advertise",), now + every  # time to advertise
                if self._pose is not None and now >= self._pose_sent + POSE_PERIOD_S:
                    self._send_pose(now)
                if alone_due is not None and now >= alone_due and not self.coordinator_up:
                    self._say_alone()
                if item[0] == "coordinator":
                    self._coordinator(item[1], now)
                if item[0] == "advertise" or item[0] == "coordinator" and item[1] is True:
                    self._advertise_now()
                elif item[0] == "refusal":
                    self._refused(item[1])
                elif item[0] == "assignment":
                    self._assigned(item[1])
            except zenoh.ZError:  # the session closed under us: we are stopping
                return
            except Exception:  # no message may stop this thread
                log.exception("agent %s: message not handled", self.id)

    def _coordinator(self, up: bool | None, now: float) -> None:
        """A coordinator of the fleet appeared (the first of several; None: one was there
        when the robot started), or the last went."""
        up = up is not False
        if up and self._alone_said:
            log.info("agent %s: a coordinator of fleet %r is up", self.id, self.keys.fleet)
        self.coordinator_up = up
        if not up:
            self._alone_since, self._alone_said = now, False

    def _say_alone(self) -> None:
        """Once per absence: a robot waiting in silence looked like a robot that works."""
        self._alone_said = True
        log.warning("agent %s: no coordinator of fleet %r seen in %g s on %s: is one running "
                    "for this fleet (coalition-fleet coordinator --fleet %s ..., docs/sdk.md), "
                    "and is the fleet name right?", self.id, self.keys.fleet,
                    self.no_coordinator_s, self._where, self.keys.fleet)

    # ------------------------------------------------------------------ what we say
    def _put(self, publisher, message: dict) -> None:
        try:
            publisher.put(msgpack.packb(message, use_bin_type=True))
        except zenoh.ZError:  # the session closed under a late callback: we are leaving
            if not self._stop.is_set():
                raise

    def _put_event(self, publisher, message: dict) -> None:
        """An ack or a status: at least EVENT_GAP_S after the last one on its key (the
        caller waits the rest), so that no router's rate limit drops it."""
        with self._events_lock:
            last = self._events_sent.get(id(publisher), -math.inf)
            wait = last + EVENT_GAP_S - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            self._put(publisher, message)
            self._events_sent[id(publisher)] = time.monotonic()

    def advertise(self) -> None:
        """Advertise now (on the agent's thread, which sends every advertisement, so they
        leave in the order they were asked for and never an older one last; with the inbox
        full, the periodic advertisement is the next)."""
        self._inbox.put(("advertise",))

    def advertisement(self) -> dict:
        """The advertisement/1 message this agent sends now (traits, what it holds)."""
        with self._lock:  # a consistent snapshot
            msg = {"schema": "advertisement/1", "id": self.id, "species": self.species,
                   "traits": dict(self.traits), "session": self._nonce, "protocol": PROTOCOL}
            if self.mavlink:
                msg["mavlink"] = dict(self.mavlink)
            a = self.assignment
            if a is not None:  # what we hold: a new coordinator keeps us on it if it can
                msg["holds"] = {"epoch": int(a.get("epoch", 0)), "plan": int(a["plan"]),
                                "task": a.get("task")}
        return msg

    def _advertise_now(self) -> None:
        self._put(self._advert, self.advertisement())  # no lock held while sending

    def update_traits(self, **traits: float) -> None:
        """Change traits at run time (a drained battery, a failed sensor) and re-advertise."""
        with self._lock:
            self.traits.update({k: float(v) for k, v in traits.items()})
        self.advertise()

    def ack(self, state: str = "accepted") -> None:
        a = self.assignment
        if a is None:
            return
        msg = {"schema": "ack/1", "plan": int(a["plan"]), "agent": self.id,
               "task": a.get("task"), "state": state}
        if isinstance(a.get("epoch"), int):  # whose assignment: (epoch, plan) names it
            msg["epoch"] = a["epoch"]
        self._put_event(self._ack, msg)

    def release(self) -> None:
        """Give the assignment back (the robot cannot do it)."""
        self.ack("released")

    def report(self, state: str, detail: str = "", progress: float | None = None) -> None:
        """Report the assigned task's status: underway, completed or failed; `progress`
        (0 to 1) is how much of its own share of the task this robot has done, given once it
        is on site: the coordinator shows a task's progress when its whole coalition gives
        one."""
        if state not in STATES:
            raise ValueError(f"state must be one of {', '.join(STATES)}")
        if progress is not None:
            progress = _within(progress, "progress", 0.0, 1.0)
        a = self.assignment
        if a is None or a.get("task") is None:
            raise ValueError("no task assigned")
        msg = {"schema": "task_status/1", "agent": self.id, "task": a["task"], "state": state}
        if detail:
            msg["detail"] = detail[:1024]
        if progress is not None:
            msg["progress"] = progress
        self._put_event(self._status, msg)

    # ------------------------------------------------------------------ what we hear
    def report_pose(self, lat: float, lon: float, alt: float = 0.0, *,
                    heading_deg: float | None = None, speed_m_s: float | None = None) -> None:
        """Say where the robot is: WGS 84 degrees, metres above home, heading clockwise from
        north, ground speed (a `pose/1` on `agent/<shard>/<id>/pose`).  Call it as often as the
        robot's localisation updates: poses leave at most every POSE_PERIOD_S, the latest one
        when it is due, so a 100 Hz loop costs the bus 2 Hz.  ValueError out of range."""
        msg = {"schema": "pose/1", "agent": self.id,
               "lat": _within(lat, "lat", -90.0, 90.0), "lon": _within(lon, "lon", -180.0, 180.0),
               "alt": _within(alt, "alt", -1000.0, 100000.0)}
        if heading_deg is not None:
            msg["heading_deg"] = _within(heading_deg, "heading_deg", 0.0, 360.0) % 360.0
        if speed_m_s is not None:
            msg["speed_m_s"] = _within(speed_m_s, "speed_m_s", 0.0, 1000.0)
        with self._lock:
            first = self._pose is None
            self._pose = msg
        if first:
            self._inbox.put(("tick",))  # the agent's thread sends it, now or when due

    def _send_pose(self, now: float) -> None:
        with self._lock:
            msg, self._pose = self._pose, None
        self._pose_sent = now
        if msg is not None:
            self._put(self._pose_pub, msg)

    def _assigned(self, payload: bytes) -> None:
        if len(payload) > MAX_ASSIGNMENT_BYTES:
            log.warning("agent %s: assignment ignored: over %d bytes", self.id,
                        MAX_ASSIGNMENT_BYTES)
            return
        try:
            msg = msgpack.unpackb(payload, raw=False)
        except Exception:
            return
        why = assignment_problem(msg, self.id)
        if why is None:
            try:
                msg = Assignment.from_message(msg)
            except ValueError as exc:
                why = str(exc)
        if why is not None:
            log.warning("agent %s: assignment ignored: %s", self.id, why)
            return
        order = (msg.get("epoch", 0), msg["plan"])
        with self._lock:
            if self.assignment is not None and order < (self.assignment.get("epoch", 0),
                                                        self.assignment["plan"]):
                return  # older than what we hold: delivered late
            self.assignment = msg
            self.refusal = None  # on the team after all
        self.assigned_at = time.monotonic()
        if self.auto_ack:
            self.ack()
        self._advertise_now()  # what we hold now, for a coordinator that takes over
        if self.on_assignment is not None:
            try:
                self.on_assignment(msg)
            except Exception:  # the robot's bug: logged, and the next assignment still comes
                log.exception("agent %s: on_assignment failed", self.id)

    def _refused(self, payload: bytes) -> None:
        if len(payload) > MAX_REFUSAL_BYTES:
            return
        try:
            msg = msgpack.unpackb(payload, raw=False)
        except Exception:
            return
        try:
            msg = Refusal.from_message(msg)
        except ValueError:
            msg = None
        if msg is None or msg.agent != self.id:
            log.warning("agent %s: malformed refusal ignored", self.id)
            return
        self.refusal = msg
        log.warning("agent %s: advertisement refused by the coordinator: %s (an "
                    "advertisement must give the traits %s)", self.id, msg["reason"][:300],
                    ", ".join(map(str, msg.get("traits", [])))[:600])
        if self.on_refusal is not None:
            try:
                self.on_refusal(msg)
            except Exception:  # the robot's bug: logged, like on_assignment's
                log.exception("agent %s: on_refusal failed", self.id)
