"""A simulated MAVLink vehicle (pymavlink, MAVLink 2, UDP): it sends HEARTBEAT and serves the
mission upload protocol as an autopilot's mission server does, and can be told to drop
packets, go silent or refuse missions."""

from __future__ import annotations

import random
import threading
import time

from .mavlink import Item, mav, mavutil


class SimulatedVehicle:
    """Listens on `udpin:<host>:<port>`; `mission` holds the last accepted mission."""

    def __init__(self, port: int, system: int = 1, component: int = 1, *,
                 drop: float = 0.0, refuse: bool = False, seed: int = 0,
                 request_timeout_s: float = 0.3) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=system,
                                               source_component=component, dialect="common")
        self.system, self.component = system, component
        self.drop, self.refuse, self.silent = drop, refuse, False
        self.rng = random.Random(seed)
        self.request_timeout_s = request_timeout_s
        self.mission: list[Item] = []
        self.uploads = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"vehicle-{system}")

    def start(self) -> SimulatedVehicle:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.conn.close()

    def _send(self, fn, *args) -> None:
        if self.silent or (self.drop and self.rng.random() < self.drop):
            return  # lost on the way
        fn(*args)

    def _recv(self, timeout: float):
        msg = self.conn.recv_match(blocking=True, timeout=timeout)
        if msg is None or self.silent:
            return None
        if self.drop and self.rng.random() < self.drop:
            return None  # lost on the way in
        return msg

    def _run(self) -> None:
        last_beat = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now - last_beat >= 1.0 and getattr(self.conn, "last_address", None):
                self._send(self.conn.mav.heartbeat_send, mav.MAV_TYPE_QUADROTOR,
                           mav.MAV_AUTOPILOT_GENERIC, 0, 0, mav.MAV_STATE_STANDBY)
                last_beat = now
            msg = self._recv(0.1)
            if msg is not None and msg.get_type() == "MISSION_COUNT" and \
                    msg.target_system == self.system:
                self._download(msg)

    def _download(self, count_msg) -> None:
        """Ask for every item in turn (re-asking on timeouts), then acknowledge."""
        gcs_sys, gcs_comp = count_msg.get_srcSystem(), count_msg.get_srcComponent()
        n, mtype = int(count_msg.count), int(count_msg.mission_type)
        ack = self.conn.mav.mission_ack_send
        if self.refuse:
            self._send(ack, gcs_sys, gcs_comp, mav.MAV_MISSION_DENIED, mtype)
            return
        items: list[Item | None] = [None] * n
        seq, tries = 0, 0
        while seq < n and not self._stop.is_set():
            self._send(self.conn.mav.mission_request_int_send, gcs_sys, gcs_comp, seq, mtype)
            deadline = time.monotonic() + self.request_timeout_s
            got = None
            while time.monotonic() < deadline and got is None:
                m = self._recv(max(deadline - time.monotonic(), 0.01))
                if m is not None and m.get_type() == "MISSION_ITEM_INT" and int(m.seq) == seq:
                    got = m
            if got is None:
                tries += 1
                if tries > 10:
                    return  # the uploader gave up
                continue
            items[seq] = Item(int(got.command), got.x / 1e7, got.y / 1e7, float(got.z),
                              float(got.param1), int(got.frame))
            seq, tries = seq + 1, 0
        if seq == n:
            self.mission = [i for i in items if i is not None]
            self.uploads += 1
            # one ACK, as the protocol says; if it is lost the uploader's retry restarts
            self._send(ack, gcs_sys, gcs_comp, mav.MAV_MISSION_ACCEPTED, mtype)
