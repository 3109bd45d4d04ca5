"""The coordinator's MAVLink bridge: each aerial unit's assignment as a mission on its
autopilot, and the autopilot's heartbeat as the unit's liveness.

One link (a pymavlink connection and a thread) per endpoint, shared by the vehicles behind
it (a MAVLink router may serve many system ids on one port).  The thread sends the ground
station's HEARTBEAT at 1 Hz, watches each vehicle's heartbeat (a vehicle silent for
`lost_after_s` is lost), uploads the latest wanted mission of each online vehicle (the newest
wins; an identical one is not sent again) and reports MISSION_CURRENT and
MISSION_ITEM_REACHED.  What happens is told through `on_event`; no Zenoh here.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from .mavlink import (
    GCS_SYSTEM,
    ITEM_TIMEOUT_S,
    RETRIES,
    Item,
    UploadError,
    check_endpoint,
    clear,
    connect,
    mav,
    mission_for,
    result_name,
    upload,
)

log = logging.getLogger("coalition_fleet.bridge")
HEARTBEAT_S = 1.0
LOST_AFTER_S = 3.0  # three missed heartbeats
REPLAN_GRACE_S = 1.0


@dataclass(frozen=True)
class MissionEvent:
    """Something a vehicle did: online, lost, accepted, cleared, refused, failed, current,
    reached."""

    agent: str
    kind: str
    plan: int | None = None
    task: str | None = None
    seq: int | None = None
    result: str | None = None  # the MAV_MISSION_RESULT name of an acknowledgement
    detail: str = ""


@dataclass
class _Vehicle:
    agent: str
    system: int
    component: int
    endpoint: str
    attached_at: float = field(default_factory=time.monotonic)
    last_heartbeat: float | None = None
    online: bool | None = None  # None: not heard yet
    wanted: tuple[int, str | None, tuple[Item, ...]] | None = None  # (plan, task, items)
    tried: tuple | None = None  # the `wanted` last attempted, whatever came of it
    holds: tuple[Item, ...] | None = None  # the mission it acknowledged (None: unknown)
    state: str = "none"  # none, uploading, accepted, cleared, refused, failed
    result: str | None = None
    detail: str = ""
    current: int | None = None
    reached: int | None = None
    leaving: bool = False
    hold_until: float = 0.0  # back from lost: let the coordinator's re-plan arrive first

    def summary(self) -> dict:
        now = time.monotonic()
        return {"system": self.system, "component": self.component, "endpoint": self.endpoint,
                "link": {None: "waiting", True: "online", False: "lost"}[self.online],
                "heartbeat_age_s": None if self.last_heartbeat is None
                else round(now - self.last_heartbeat, 3),
                "mission": {"plan": self.wanted[0] if self.wanted else None,
                            "task": self.wanted[1] if self.wanted else None,
                            "state": self.state, "result": self.result,
                            "detail": self.detail},
                "current": self.current, "reached": self.reached}


class _Lost(Exception):
    """The vehicle being talked to went silent: abandon the transfer."""


class _Link:
    def __init__(self, bridge: MavlinkBridge, endpoint: str) -> None:
        self.bridge, self.endpoint = bridge, endpoint
        self.conn = connect(endpoint)
        self.vehicles: dict[str, _Vehicle] = {}
        self._last_beat = 0.0
        self._talking_to: _Vehicle | None = None
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True,
                                       name=f"mavlink {endpoint}")
        self.thread.start()

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=10)
        self.conn.close()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._observe(None)
                job = self._next_job()
                if job is not None:
                    self._transfer(job)
                else:
                    self._observe(self.conn.recv_match(blocking=True, timeout=0.05))
            except _Lost:
                pass
            except OSError as exc:  # the socket went away under us (closing, or no route)
                if self._stop.wait(0.5):
                    return
                log.warning("MAVLink link %s: %s", self.endpoint, exc)
            except Exception:
                log.exception("MAVLink link %s", self.endpoint)
                self._stop.wait(0.5)

    def _next_job(self) -> _Vehicle | None:
        b = self.bridge
        with b.lock:
            for aid, v in list(self.vehicles.items()):
                if v.leaving and (not v.online or v.wanted == v.tried):
                    del self.vehicles[aid]  # cleared (or unreachable): forget it
                    continue
                if v.online and v.wanted is not None and v.wanted != v.tried and \
                        time.monotonic() >= v.hold_until:
                    if v.wanted[2] == v.holds:  # it already flies exactly this
                        v.tried = v.wanted
                        continue
                    v.tried, v.state = v.wanted, "uploading"
                    return v
        return None

    def _transfer(self, v: _Vehicle) -> None:
        plan, task, items = v.tried
        b = self.bridge
        self._talking_to = v
        try:
            if items:
                code = upload(self.conn, list(items), v.system, v.component, b.timeout_s,
                              b.retries, self._observe)
            else:
                code = clear(self.conn, v.system, v.component, b.timeout_s, b.retries,
                             self._observe)
        except (UploadError, _Lost) as exc:
            detail = "vehicle lost during the transfer" if isinstance(exc, _Lost) else str(exc)
            with b.lock:
                v.state, v.result, v.detail, v.holds = "failed", None, detail, None
            b.emit(MissionEvent(v.agent, "failed", plan, task, detail=detail))
            return
        finally:
            self._talking_to = None
        name = result_name(code)
        with b.lock:
            if code == mav.MAV_MISSION_ACCEPTED:
                v.holds, v.current, v.reached = items, None, None
                v.state = "accepted" if items else "cleared"
                v.detail = ""
            else:
                v.state, v.detail = "refused", f"vehicle answered {name}"
            v.result = name
        b.emit(MissionEvent(v.agent, v.state, plan, task, result=name, detail=v.detail))

    def _observe(self, msg) -> None:
        """Every message and quiet slice: heartbeats out, liveness, mission progress."""
        b = self.bridge
        now = time.monotonic()
        events: list[MissionEvent] = []
        if now - self._last_beat >= b.heartbeat_s:
            self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                         mav.MAV_STATE_ACTIVE)
            self._last_beat = now
        kind = msg.get_type() if msg is not None else None
        with b.lock:
            for v in self.vehicles.values():
                if msg is not None and msg.get_srcSystem() == v.system and \
                        v.component in (0, msg.get_srcComponent()):
                    if kind == "HEARTBEAT" and msg.type != mav.MAV_TYPE_GCS:
                        v.last_heartbeat = now
                        if v.online is not True:
                            if v.online is False:  # back: send it what it should fly, once
                                v.tried, v.hold_until = None, now + REPLAN_GRACE_S  # re-planned
                            v.online = True
                            events.append(MissionEvent(v.agent, "online"))
                    elif kind == "MISSION_CURRENT" and v.holds and msg.seq != v.current:
                        v.current = int(msg.seq)
                        events.append(self._progress(v, "current", v.current))
                    elif kind == "MISSION_ITEM_REACHED" and v.holds and msg.seq != v.reached:
                        v.reached = int(msg.seq)
                        events.append(self._progress(v, "reached", v.reached))
                if v.online is not False and \
                        now - (v.last_heartbeat or v.attached_at) > b.lost_after_s:
                    v.online = False
                    events.append(MissionEvent(
                        v.agent, "lost", detail=f"no heartbeat for {b.lost_after_s:g} s"))
        for e in events:
            b.emit(e)
        t = self._talking_to
        if t is not None and t.online is False:
            raise _Lost

    @staticmethod
    def _progress(v: _Vehicle, kind: str, seq: int) -> MissionEvent:
        plan, task = (v.wanted[0], v.wanted[1]) if v.wanted else (None, None)
        return MissionEvent(v.agent, kind, plan, task, seq=seq)


class MavlinkBridge:
    """Missions for the aerial units of one coordinator (see the module docstring)."""

    def __init__(self, on_event: Callable[[MissionEvent], None] | None = None, *,
                 heartbeat_s: float = HEARTBEAT_S, lost_after_s: float = LOST_AFTER_S,
                 timeout_s: float = ITEM_TIMEOUT_S, retries: int = RETRIES,
                 loiter_s: float = 60.0) -> None:
        self.on_event = on_event
        self.heartbeat_s, self.lost_after_s = heartbeat_s, lost_after_s
        self.timeout_s, self.retries, self.loiter_s = timeout_s, retries, loiter_s
        self.lock = threading.RLock()
        self.links: dict[str, _Link] = {}
        self.where: dict[str, str] = {}  # agent → its link's endpoint

    def emit(self, event: MissionEvent) -> None:
        if self.on_event is not None:
            try:
                self.on_event(event)
            except Exception:
                log.exception("mission event handler failed on %s", event)

    def check(self, agent: str, system: int, component: int, endpoint: str) -> str:
        """The endpoint, normalised; ValueError (one line) if `agent` cannot have this
        vehicle: a bad endpoint, the ground station's id, or another agent's vehicle."""
        endpoint = check_endpoint(endpoint)
        if system == GCS_SYSTEM:
            raise ValueError(f"MAVLink system id {system} is the ground station's")
        with self.lock:
            shared = self.links.get(endpoint)
            for other in shared.vehicles.values() if shared else ():
                if other.agent != agent and not other.leaving and \
                        (other.system, other.component) == (system, component):
                    raise ValueError(f"MAVLink vehicle {system}:{component} at {endpoint} is "
                                     f"already agent {other.agent!r}")
        return endpoint

    def attach(self, agent: str, system: int, component: int, endpoint: str) -> None:
        """Start talking to an agent's vehicle (idempotent; a new address moves it)."""
        endpoint = self.check(agent, system, component, endpoint)
        with self.lock:
            link = self.links.get(self.where.get(agent, ""))
            old = link.vehicles.get(agent) if link else None
            if old is not None and not old.leaving and \
                    (old.system, old.component, old.endpoint) == (system, component, endpoint):
                return
            if old is not None:
                self.detach(agent, clear_first=False)
            if endpoint not in self.links:
                self.links[endpoint] = _Link(self, endpoint)
            self.links[endpoint].vehicles[agent] = _Vehicle(agent, system, component, endpoint)
            self.where[agent] = endpoint

    def assign(self, agent: str, plan: int, task: str | None,
               location: dict[str, float] | None) -> None:
        """The mission `agent` should fly for `task` (None, or no location: none)."""
        items = tuple(mission_for(location, self.loiter_s)) if task else ()
        with self.lock:
            v = self._vehicle(agent)
            if v is None:
                return
            if v.wanted is not None and v.wanted[1:] == (task, items):
                return  # the same mission: nothing to send
            v.wanted = (plan, task, items)

    def detach(self, agent: str, clear_first: bool = True) -> None:
        """Stop talking to an agent's vehicle, clearing its mission first if it answers."""
        with self.lock:
            v = self._vehicle(agent)
            if v is None:
                return
            self.where.pop(agent, None)
            if clear_first and v.online:
                v.wanted, v.leaving = ((v.wanted or (0,))[0], None, ()), True
            else:
                del self.links[v.endpoint].vehicles[agent]

    def _vehicle(self, agent: str) -> _Vehicle | None:
        link = self.links.get(self.where.get(agent, ""))
        return link.vehicles.get(agent) if link else None

    def online(self, agent: str) -> bool | None:
        with self.lock:
            v = self._vehicle(agent)
            return v.online if v else None

    def states(self) -> dict[str, dict]:
        """Each attached vehicle's link and mission state (for the coordinator's status)."""
        with self.lock:
            return {a: link.vehicles[a].summary() for link in self.links.values()
                    for a in sorted(link.vehicles)}

    def close(self) -> None:
        with self.lock:
            links, self.links = list(self.links.values()), {}
            self.where.clear()
        for link in links:
            link.close()
