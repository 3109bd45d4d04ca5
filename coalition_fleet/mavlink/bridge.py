"""The coordinator's MAVLink bridge: each aerial unit's assignment as a mission on its
autopilot, and the autopilot's heartbeat as the unit's liveness.

One link (a pymavlink connection and a thread) per endpoint, shared by the vehicles behind
it (a MAVLink router may serve many system ids on one port); a link whose last vehicle leaves
is closed.  The thread opens the connection itself (a slow `tcp:` connect never holds up the
caller), sends the ground station's HEARTBEAT at 1 Hz, watches each vehicle's autopilot
heartbeat (silent for `lost_after_s`, judged only when the socket has nothing more to read,
is lost) and its GLOBAL_POSITION_INT (the unit's position in `states()`), uploads the latest
wanted mission of each online vehicle (the newest wins; one the vehicle already holds is not
sent again, unless the vehicle is seen asking another ground station for a mission since;
busy answers are retried) and reports MISSION_CURRENT and MISSION_ITEM_REACHED.
What happens is told through `on_event`, from one dispatcher thread, so a slow handler never
delays a link.  No Zenoh here.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from coalition_fleet.mavlink import mission as ml
from coalition_fleet.mavlink.mission import Item, mav

log = logging.getLogger("coalition_fleet.mavlink.bridge")
HEARTBEAT_S = 1.0
LOST_AFTER_S = 3.0  # three missed heartbeats
REPLAN_GRACE_S = 1.0  # back from lost: time for the coordinator's re-plan to arrive
BUSY_RETRIES = (0.5, 1.0, 2.0)  # waits before trying a busy vehicle again
FOREIGN_GRACE_S = 1.0  # another ground station's upload seen: let it end, then send ours
MISSION = ml.MISSION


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


Wanted = tuple[int, str | None, tuple[Item, ...]]  # (plan, task, items)


@dataclass
class _Vehicle:
    agent: str
    system: int
    component: int
    endpoint: str
    attached_at: float = field(default_factory=time.monotonic)
    last_heartbeat: float | None = None
    online: bool | None = None  # None: not heard yet
    autopilot: int | None = None  # from its HEARTBEAT (ArduPilot keeps home at seq 0)
    wanted: Wanted | None = None
    tried: Wanted | None = None  # the `wanted` last attempted, whatever came of it
    holds: Wanted | None = None  # the mission it acknowledged (None: unknown)
    state: str = "none"  # of `tried`: none, uploading, accepted, cleared, refused, failed
    result: str | None = None
    detail: str = ""
    current: int | None = None
    reached: int | None = None
    leaving: bool = False
    hold_until: float = 0.0
    position: dict | None = None  # its GLOBAL_POSITION_INT: lat, lon (deg), alt (m, relative)

    def summary(self) -> dict:
        now = time.monotonic()
        tried, holds = self.tried or (None, None, ()), self.holds or (None, None, ())
        return {"system": self.system, "component": self.component, "endpoint": self.endpoint,
                "link": {None: "waiting", True: "online", False: "lost"}[self.online],
                "heartbeat_age_s": None if self.last_heartbeat is None
                else round(now - self.last_heartbeat, 3),
                "wanted_task": self.wanted[1] if self.wanted else None,
                "mission": {"plan": tried[0], "task": tried[1], "state": self.state,
                            "result": self.result, "detail": self.detail},
                "holds_task": holds[1], "current": self.current, "reached": self.reached,
                "position": self.position,
                # the mission it holds, for a map: each item's lat, lon and alt
                "items": [[i.lat, i.lon, i.alt] for i in holds[2]]}


def checked_position(msg) -> dict | None:
    """A GLOBAL_POSITION_INT as a position, or None if it is out of range: latitude
    −90…90, longitude −180…180 degrees, altitude −1,000…100,000 m (pose/1's ranges), heading
    0…359.99° or unknown (65535).  MAVLink's int32 fields hold ±214.7°, and an autopilot,
    or anything that speaks for it, may send any of them."""
    lat, lon, alt = msg.lat / 1e7, msg.lon / 1e7, msg.relative_alt / 1000.0
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0 and -1000.0 <= alt <= 100_000.0):
        return None
    if msg.hdg != 65535 and not 0 <= msg.hdg < 36000:
        return None
    return {"lat": lat, "lon": lon, "alt": alt,
            "heading_deg": None if msg.hdg == 65535 else msg.hdg / 100.0}


class _Abort(Exception):
    """Abandon the transfer: the vehicle went silent, or the link is closing."""


class _Link:
    def __init__(self, bridge: MavlinkBridge, endpoint: str) -> None:
        self.bridge, self.endpoint = bridge, endpoint
        self.conn = None
        self.vehicles: dict[str, _Vehicle] = {}
        self.bad_positions = 0  # GLOBAL_POSITION_INTs out of range, not taken
        self._last_beat = 0.0
        self._talking_to: _Vehicle | None = None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True,
                                       name=f"mavlink {endpoint}")
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        if self.thread is not threading.current_thread():
            self.thread.join(timeout=10)

    def _run(self) -> None:
        try:
            while not self.stop.is_set() and self.conn is None:
                try:
                    self.conn = ml.connect(self.endpoint)
                except OSError as exc:  # no route, refused: the vehicles go lost meanwhile
                    log.warning("MAVLink link %s: %s", self.endpoint, exc)
                    try:
                        self._observe(None)
                    except _Abort:
                        return
                    self.stop.wait(1.0)
            while not self.stop.is_set():
                try:
                    job = self._next_job()
                    if job is not None:
                        self._transfer(job)
                    else:
                        self._observe(self.conn.recv_match(blocking=True, timeout=0.05))
                except _Abort:
                    pass
                except Exception as exc:  # a socket error or a bug: keep the link alive
                    log.warning("MAVLink link %s: %s", self.endpoint, exc)
                    self.stop.wait(0.5)
        finally:
            if self.conn is not None:
                self.conn.close()

    def _next_job(self) -> _Vehicle | None:
        b = self.bridge
        with b.lock:
            for aid, v in list(self.vehicles.items()):
                if v.leaving and (not v.online or v.wanted == v.tried):
                    del self.vehicles[aid]  # cleared (or unreachable): forget it
                    continue
                if v.online and v.wanted is not None and v.wanted != v.tried and \
                        time.monotonic() >= v.hold_until:
                    v.tried = v.wanted
                    if v.holds is not None and v.wanted[2] == v.holds[2]:
                        v.holds = v.wanted  # it already flies exactly this
                        continue
                    v.state, v.result, v.detail = "uploading", None, ""
                    return v
            if not self.vehicles:
                b._drop_link(self)
        return None

    def _transfer(self, v: _Vehicle) -> None:
        b = self.bridge
        with b.lock:
            wanted = v.tried
            ardupilot = v.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        plan, task, items = wanted
        self._talking_to = v
        kind, code, detail = "failed", None, ""
        try:
            for wait in (*BUSY_RETRIES, None):
                if items:
                    sent = list(items)
                    if ardupilot:  # ArduPilot keeps home at seq 0: a placeholder there
                        sent.insert(0, Item(mav.MAV_CMD_NAV_WAYPOINT, items[0].lat,
                                            items[0].lon, 0.0))
                    code = ml.upload(self.conn, sent, v.system, v.component, b.timeout_s,
                                     b.retries, self._observe)
                else:
                    code = ml.clear(self.conn, v.system, v.component, b.timeout_s, b.retries,
                                    self._observe)
                if code not in ml.TRANSIENT or wait is None:
                    break
                self._pause(wait)  # busy: try again shortly
            if code == mav.MAV_MISSION_ACCEPTED:
                kind = "accepted" if items else "cleared"
            else:
                kind, detail = "refused", f"vehicle answered {ml.result_name(code)}"
        except ml.UploadError as exc:
            detail = str(exc)
        except _Abort:
            detail = "vehicle lost during the transfer" if v.online is False else "link closed"
        except Exception as exc:
            detail = f"{type(exc).__name__}: {exc}"
            with b.lock:
                v.tried = None  # not the vehicle's answer: try again
        finally:
            self._talking_to = None
        name = None if code is None else ml.result_name(code)
        with b.lock:
            v.state, v.result, v.detail = kind, name, detail
            if kind in ("accepted", "cleared"):
                v.holds, v.current, v.reached = wanted, None, None
            else:
                v.holds = None  # unknown now
        if detail != "link closed":  # we let go of the vehicle (detached, standing by, closing):
            # no news of it, and no error of its own (a coordinator that stood by mid-transfer
            # counted one, and on taking over later left the unit out of its plans for 30 s)
            b.emit(MissionEvent(v.agent, kind, plan, task, result=name, detail=detail))

    def _pause(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._observe(self.conn.recv_match(blocking=True, timeout=0.05))

    def _observe(self, msg) -> None:
        """Every message and quiet slice: heartbeats out, liveness, mission progress."""
        b = self.bridge
        events: list[MissionEvent] = []
        kind = msg.get_type() if msg is not None else None
        now = time.monotonic()
        if self.conn is not None and now - self._last_beat >= b.heartbeat_s:  # no lock held
            self.conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                         mav.MAV_STATE_ACTIVE)
            self._last_beat = now
        with b.lock:
            for v in self.vehicles.values():
                if msg is not None and msg.get_srcSystem() == v.system and \
                        v.component in (0, msg.get_srcComponent()):
                    if kind == "HEARTBEAT" and msg.type != mav.MAV_TYPE_GCS and \
                            msg.autopilot != mav.MAV_AUTOPILOT_INVALID:  # the autopilot's own
                        v.last_heartbeat, v.autopilot = now, int(msg.autopilot)
                        if v.online is not True:
                            if v.online is False:  # back: send it what it should fly, once
                                v.tried, v.hold_until = None, now + REPLAN_GRACE_S
                            v.online = True
                            events.append(MissionEvent(v.agent, "online"))
                    elif kind == "GLOBAL_POSITION_INT":  # where the autopilot says it is
                        position = checked_position(msg)
                        if position is None:  # latitude 214.7° was once shown on the map
                            self.bad_positions += 1
                        else:
                            v.position = position
                    elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and \
                            self._talking_to is not v and int(msg.seq) == 0 and \
                            getattr(msg, "mission_type", MISSION) == MISSION and \
                            v.holds is not None:
                        # the vehicle asks someone else for a mission (another ground
                        # station: a coordinator that has not yet stood by after a split):
                        # what it holds is unknown now, so ours goes again once theirs is in
                        v.holds, v.tried, v.hold_until = None, None, now + FOREIGN_GRACE_S
                        log.info("MAVLink %s: another ground station uploads to %s",
                                 self.endpoint, v.agent)
                    elif kind in ("MISSION_CURRENT", "MISSION_ITEM_REACHED") and v.holds and \
                            v.holds[2]:
                        offset = 1 if v.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA else 0
                        seq, what = int(msg.seq) - offset, ("current" if kind ==
                                                            "MISSION_CURRENT" else "reached")
                        if seq >= 0 and seq != getattr(v, what):
                            setattr(v, what, seq)
                            events.append(MissionEvent(v.agent, what, v.holds[0], v.holds[1],
                                                       seq=seq))
                # judged on a quiet slice only: heartbeats still queued are not missed ones
                if msg is None and v.online is not False and \
                        now - (v.last_heartbeat or v.attached_at) > b.lost_after_s:
                    v.online = False
                    events.append(MissionEvent(
                        v.agent, "lost", detail=f"no heartbeat for {b.lost_after_s:g} s"))
        for e in events:
            b.emit(e)
        t = self._talking_to
        if self.stop.is_set() or (t is not None and t.online is False):
            raise _Abort


class MavlinkBridge:
    """Missions for the aerial units of one coordinator (see the module docstring)."""

    def __init__(self, on_event: Callable[[MissionEvent], None] | None = None, *,
                 heartbeat_s: float = HEARTBEAT_S, lost_after_s: float = LOST_AFTER_S,
                 timeout_s: float = ml.ITEM_TIMEOUT_S, retries: int = ml.RETRIES,
                 loiter_s: float = 60.0) -> None:
        self.on_event = on_event
        self.heartbeat_s, self.lost_after_s = heartbeat_s, lost_after_s
        self.timeout_s, self.retries, self.loiter_s = timeout_s, retries, loiter_s
        self.lock = threading.RLock()
        self.links: dict[str, _Link] = {}
        self.where: dict[str, str] = {}  # agent → its link's endpoint
        self.closed = False
        self._events: queue.SimpleQueue[MissionEvent | None] = queue.SimpleQueue()
        self._dispatcher: threading.Thread | None = None

    def emit(self, event: MissionEvent) -> None:
        self._events.put(event)

    def _dispatch(self) -> None:
        while (event := self._events.get()) is not None:
            if self.on_event is not None:
                try:
                    self.on_event(event)
                except Exception:
                    log.exception("mission event handler failed on %s", event)

    def check(self, agent: str, system: int, component: int, endpoint: str) -> str:
        """The endpoint, normalised; ValueError (one line) if `agent` cannot have this
        vehicle: a bad endpoint, the ground station's id, or another agent's vehicle."""
        endpoint = ml.check_endpoint(endpoint)
        if system == ml.GCS_SYSTEM:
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
        """Start talking to an agent's vehicle (idempotent; a new address moves it).  Never
        blocks: the link's thread opens the connection."""
        endpoint = self.check(agent, system, component, endpoint)
        if endpoint == ml.TUNNEL:  # the shell opens the tunnel's end and gives its address
            raise ValueError(f"agent {agent}'s MAVLink is carried over Zenoh: no tunnel open")
        with self.lock:
            if self.closed:
                return
            if self._dispatcher is None:
                self._dispatcher = threading.Thread(target=self._dispatch, daemon=True,
                                                    name="mavlink events")
                self._dispatcher.start()
            old = self._vehicle(agent)
            if old is not None and not old.leaving and \
                    (old.system, old.component, old.endpoint) == (system, component, endpoint):
                return
            if old is not None:
                self.detach(agent, clear_first=False)
            link = self.links.get(endpoint)
            if link is None or link.stop.is_set():
                link = self.links[endpoint] = _Link(self, endpoint)
            link.vehicles[agent] = _Vehicle(agent, system, component, endpoint)
            self.where[agent] = endpoint

    def assign(self, agent: str, plan: int, task: str | None,
               location: dict[str, float] | None) -> None:
        """The mission `agent` should fly for `task` (None, or no location: none)."""
        items = tuple(ml.mission_for(location, self.loiter_s)) if task else ()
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
            link = self.links[v.endpoint]
            if clear_first and v.online:
                v.wanted, v.leaving = ((v.wanted or (0,))[0], None, ()), True
            else:
                del link.vehicles[agent]
                if not link.vehicles:
                    self._drop_link(link)

    def _drop_link(self, link: _Link) -> None:
        """A link with no vehicles left: stop it (its thread closes the socket)."""
        if self.links.get(link.endpoint) is link:
            del self.links[link.endpoint]
        link.stop.set()

    def _vehicle(self, agent: str) -> _Vehicle | None:
        link = self.links.get(self.where.get(agent, ""))
        return link.vehicles.get(agent) if link else None

    def online(self, agent: str) -> bool | None:
        with self.lock:
            v = self._vehicle(agent)
            return v.online if v else None

    def attached(self, agent: str) -> bool:
        with self.lock:
            return self._vehicle(agent) is not None

    def states(self) -> dict[str, dict]:
        """Each attached vehicle's link and mission state (for the coordinator's status)."""
        with self.lock:
            return {a: link.vehicles[a].summary() for link in self.links.values()
                    for a in sorted(link.vehicles)}

    def link_stats(self) -> dict[str, dict]:
        """Per endpoint: vehicles behind it, frames that failed to parse (garbage, bad
        CRCs, frames cut short) and positions out of range, counted rather than fatal."""
        with self.lock:
            return {ep: {"vehicles": len(link.vehicles),
                         "receive_errors": int(getattr(getattr(link.conn, "mav", None),
                                                       "total_receive_errors", 0) or 0),
                         "bad_positions": link.bad_positions}
                    for ep, link in self.links.items()}

    def close(self) -> None:
        with self.lock:
            self.closed = True
            links, self.links = list(self.links.values()), {}
            self.where.clear()
        for link in links:
            link.stop.set()
        for link in links:
            link.close()
        self._events.put(None)
        if self._dispatcher is not None:
            self._dispatcher.join(timeout=5)
