"""A simulated MAVLink vehicle (pymavlink, MAVLink 2, UDP), standing in for an autopilot:
it sends HEARTBEAT at 1 Hz, serves the mission protocol as an autopilot's mission server does
(upload, MISSION_CLEAR_ALL), flies an accepted mission item by item reporting MISSION_CURRENT
and MISSION_ITEM_REACHED, reports where it is with GLOBAL_POSITION_INT at 2 Hz, and can be
told to drop packets, go silent or refuse missions.

Flight is kinematic: from `home` the vehicle climbs (takeoff) and flies straight to each
item at `speed_m_s`; an item is reached once the vehicle is there and has spent at least
`item_s` on it.  Without a home it starts where its first mission begins, so its items are
reached `item_s` apart, as a test wants."""

from __future__ import annotations

import math
import random
import threading
import time

from coalition_fleet.mavlink.mission import (
    MISSION,
    Item,
    exclusive,
    mav,
    mavutil,
    whole_datagrams,
)
from coalition_fleet.simulation.motion import heading_deg, moved

CLIMB_M_S = 3.0
POSITION_S = 0.5  # GLOBAL_POSITION_INT twice a second


class SimulatedVehicle:
    """Listens on `udpin:127.0.0.1:<port>` (0: any free port, see `port`).

    `mission` is the last accepted mission; `current` the item being flown (-1: none);
    `reached` the items reached, in order.  `silent`, `drop` and `refuse` may be changed at
    any time; `legacy` asks for items with the deprecated MISSION_REQUEST; `busy` answers
    that many uploads with MAV_MISSION_ERROR first, as PX4 does while it is busy.
    """

    def __init__(self, port: int = 0, system: int = 1, component: int = 1, *,
                 drop: float = 0.0, refuse: bool = False, legacy: bool = False, busy: int = 0,
                 seed: int = 0, home: tuple[float, float] | None = None,
                 speed_m_s: float = 8.0,
                 request_timeout_s: float = 0.3, item_s: float = 1.0) -> None:
        self.conn = whole_datagrams(exclusive(mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=system, source_component=component,
            dialect="common")))  # no other process may bind its port beside it
        self.port = self.conn.port.getsockname()[1]
        self.system, self.component = system, component
        self.drop, self.refuse, self.legacy, self.silent = drop, refuse, legacy, False
        self.busy = busy
        self.rng = random.Random(seed)
        self.request_timeout_s = request_timeout_s
        self.item_s = item_s  # least time spent on a mission item
        self.speed_m_s = speed_m_s
        # where it is: (lat, lon) degrees and metres above home (None: nowhere yet)
        self.position: tuple[float, float] | None = home
        self.alt = 0.0
        self.heading_deg = 0.0
        self._booted = self._moved_at = time.monotonic()
        self._last_position = 0.0
        self._there = False  # at the current item's target
        self.mission: list[Item] = []
        self.uploads = self.clears = 0
        self.current, self.reached = -1, []
        self.gcs_heartbeats = 0
        self._heard = 0  # ground stations heard from
        self._started = 0.0  # when the current item began
        self._last_beat = self._last_current = 0.0
        self._done: tuple[int, int, int] | None = None  # (gcs sys, comp, count) last accepted
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"vehicle-{system}")

    @property
    def endpoint(self) -> str:
        """What this vehicle advertises: where a ground station reaches it."""
        return f"udpout:127.0.0.1:{self.port}"

    @property
    def arrived(self) -> bool:
        """At the current mission item's target (a robot's "on site" for the last item)."""
        return self._there

    def start(self) -> SimulatedVehicle:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.conn.close()

    # ------------------------------------------------------------------ the link
    def _send(self, fn, *args) -> None:
        if self.silent or (self.drop and self.rng.random() < self.drop):
            return  # lost on the way
        fn(*args)  # to every ground station that has spoken to us (none yet: nowhere)

    def _recv(self, timeout: float):
        msg = self.conn.recv_match(blocking=True, timeout=timeout)
        if msg is None or self.silent or msg.get_type() == "BAD_DATA":
            return None
        if self.drop and self.rng.random() < self.drop:
            return None  # lost on the way in
        if msg.get_type() == "HEARTBEAT":
            self.gcs_heartbeats += 1
        return msg

    def _for_us(self, msg) -> bool:
        return getattr(msg, "target_system", None) == self.system and \
            getattr(msg, "target_component", 0) in (0, self.component) and \
            getattr(msg, "mission_type", MISSION) == MISSION

    def _run(self) -> None:
        while not self._stop.is_set():
            self._tick()
            msg = self._recv(0.05)
            if msg is None or not self._for_us(msg):
                continue
            kind = msg.get_type()
            if kind == "MISSION_COUNT":
                self._download(msg)
            elif kind == "MISSION_CLEAR_ALL":
                self._set_mission([])
                self.clears += 1
                self._send(self.conn.mav.mission_ack_send, msg.get_srcSystem(),
                           msg.get_srcComponent(), mav.MAV_MISSION_ACCEPTED, MISSION)
            elif kind == "MISSION_ITEM_INT" and self._done is not None and \
                    (msg.get_srcSystem(), msg.get_srcComponent()) == self._done[:2] and \
                    int(msg.seq) == self._done[2] - 1:
                # the uploader missed our ACK and resent the last item: acknowledge again
                self._send(self.conn.mav.mission_ack_send, msg.get_srcSystem(),
                           msg.get_srcComponent(), mav.MAV_MISSION_ACCEPTED, MISSION)

    def _tick(self) -> None:
        """Heartbeat at 1 Hz; fly the mission; MISSION_CURRENT at 1 Hz and on each change."""
        now = time.monotonic()
        flying = 0 <= self.current < len(self.mission)
        if now - self._last_beat >= 1.0 or len(self.conn.clients) > self._heard:
            self._heard = len(self.conn.clients)  # a new ground station: greet it at once
            self._send(self.conn.mav.heartbeat_send, mav.MAV_TYPE_QUADROTOR,
                       mav.MAV_AUTOPILOT_GENERIC, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0,
                       mav.MAV_STATE_ACTIVE if flying else mav.MAV_STATE_STANDBY)
            self._last_beat = now
        self._fly(now, flying)
        changed = False
        if flying and self._there and now - self._started >= self.item_s:
            self.reached.append(self.current)
            self._send(self.conn.mav.mission_item_reached_send, self.current)
            if self.current + 1 < len(self.mission):  # the last item (loiter) is held
                self.current, self._started, changed = self.current + 1, now, True
            else:
                self._started = float("inf")
        if changed or now - self._last_current >= 1.0:
            if self.mission:
                done = self.current == len(self.mission) - 1 and self._started == float("inf")
                self._send(self.conn.mav.mission_current_send, max(self.current, 0),
                           len(self.mission),
                           mav.MISSION_STATE_COMPLETE if done else mav.MISSION_STATE_ACTIVE)
            self._last_current = now

    def _fly(self, now: float, flying: bool) -> None:
        """Move towards the current item (takeoff: straight up) and report the position."""
        dt, self._moved_at = now - self._moved_at, now
        if flying and self.position is not None:
            item = self.mission[self.current]
            target = self.position if item.command == mav.MAV_CMD_NAV_TAKEOFF else \
                (item.lat, item.lon)
            self.heading_deg = heading_deg(self.position, target, self.heading_deg)
            self.position, flat = moved(self.position, target, self.speed_m_s * dt)
            climb = max(-CLIMB_M_S * dt, min(CLIMB_M_S * dt, item.alt - self.alt))
            self.alt += climb
            self._there = flat and abs(item.alt - self.alt) < 1e-6
        else:
            self._there = False
        if self.position is not None and now - self._last_position >= POSITION_S:
            self._last_position = now
            speed = self.speed_m_s if flying and not self._there else 0.0
            rad = math.radians(self.heading_deg)
            self._send(self.conn.mav.global_position_int_send,
                       int((now - self._booted) * 1000) & 0xFFFFFFFF,
                       round(self.position[0] * 1e7), round(self.position[1] * 1e7),
                       round(self.alt * 1000), round(self.alt * 1000),
                       round(speed * math.cos(rad) * 100), round(speed * math.sin(rad) * 100), 0,
                       round(self.heading_deg * 100) % 36000)

    def _set_mission(self, items: list[Item]) -> None:
        if items and self.position is None:  # no home: it starts where the mission does
            self.position, self.alt = (items[0].lat, items[0].lon), items[0].alt
        self.mission = items
        self.current = 0 if items else -1
        self._started = time.monotonic()
        self._last_current = 0.0  # announce the new mission's current item at once

    # ------------------------------------------------------------------ mission upload
    def _download(self, count_msg) -> None:
        """Ask for every item in turn (re-asking on timeouts), then acknowledge; a new
        MISSION_COUNT restarts the transfer, as the protocol says."""
        while count_msg is not None and not self._stop.is_set():
            count_msg = self._transfer(count_msg)

    def _transfer(self, count_msg):
        gcs = (count_msg.get_srcSystem(), count_msg.get_srcComponent())
        n = int(count_msg.count)
        ack = self.conn.mav.mission_ack_send
        if self.refuse:
            self._send(ack, *gcs, mav.MAV_MISSION_DENIED, MISSION)
            return None
        if self.busy > 0:
            self.busy -= 1
            self._send(ack, *gcs, mav.MAV_MISSION_ERROR, MISSION)
            return None
        request = self.conn.mav.mission_request_send if self.legacy else \
            self.conn.mav.mission_request_int_send
        items: list[Item] = []
        tries = 0
        while len(items) < n and not self._stop.is_set():
            self._send(request, *gcs, len(items), MISSION)
            deadline = time.monotonic() + self.request_timeout_s
            got = None
            while got is None and time.monotonic() < deadline:
                self._tick()
                m = self._recv(min(max(deadline - time.monotonic(), 0.01), 0.05))
                if m is None or not self._for_us(m):
                    continue
                if m.get_type() == "MISSION_COUNT":
                    return m  # the ground station started over
                if m.get_type() == "MISSION_ACK":  # cancelled
                    return None
                if m.get_type() == "MISSION_ITEM_INT" and int(m.seq) == len(items):
                    got = m
            if got is None:
                tries += 1
                if tries > 10:
                    self._send(ack, *gcs, mav.MAV_MISSION_OPERATION_CANCELLED, MISSION)
                    return None  # the uploader gave up
                continue
            items.append(Item(int(got.command), got.x / 1e7, got.y / 1e7, float(got.z),
                              float(got.param1), int(got.frame)))
            tries = 0
        if len(items) == n:
            self._set_mission(items)
            self.uploads += 1
            self._done = (*gcs, n)
            self._send(ack, *gcs, mav.MAV_MISSION_ACCEPTED, MISSION)
        return None
