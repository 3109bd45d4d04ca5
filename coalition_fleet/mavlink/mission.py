"""MAVLink for aerial units: an assignment becomes a mission, uploaded by the standard mission
protocol (MISSION_COUNT → MISSION_REQUEST_INT → MISSION_ITEM_INT → MISSION_ACK); a release
clears it (MISSION_CLEAR_ALL → MISSION_ACK).

The uploader speaks as a ground station (system 255, component MAV_COMP_ID_MISSIONPLANNER)
in MAVLink 2, targets the vehicle's system and component ids, answers MISSION_REQUEST_INT and
the deprecated MISSION_REQUEST alike (with MISSION_ITEM_INT, as the spec asks of a GCS),
resends what the vehicle did not answer, cancels a transfer it gives up on
(MAV_MISSION_OPERATION_CANCELLED), and reports the vehicle's MISSION_ACK result
(MAV_MISSION_ACCEPTED or the error code).  No Zenoh here; bridge.py wires it to the fleet.
"""

from __future__ import annotations

import os
import re
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")  # pymavlink speaks MAVLink 1 unless told otherwise
from coalition_agent.keys import TUNNEL  # noqa: E402
from pymavlink import mavutil  # noqa: E402

mav = mavutil.mavlink
GCS_SYSTEM = 255  # the ground-station convention
GCS_COMPONENT = mav.MAV_COMP_ID_MISSIONPLANNER
ITEM_TIMEOUT_S = 1.5  # the mission service's default per-item timeout
RETRIES = 5
MISSION = mav.MAV_MISSION_TYPE_MISSION
ENDPOINT = re.compile(r"^(udpin|udpout|udp|tcp):[A-Za-z0-9_.-]{1,100}:[0-9]{1,5}\Z")

Observer = Callable[[object | None], None]  # every message received (None: a quiet slice)


@dataclass(frozen=True)
class Item:
    """One mission item (MISSION_ITEM_INT fields we use)."""

    command: int
    lat: float = 0.0
    lon: float = 0.0
    alt: float = 0.0
    param1: float = 0.0
    frame: int = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def mission_for(location: dict[str, float] | None, loiter_s: float = 60.0) -> list[Item]:
    """Take off, fly to the task's location and loiter there; no location: no mission."""
    if not location:
        return []
    lat, lon, alt = location.get("lat", 0.0), location.get("lon", 0.0), location.get("alt", 10.0)
    return [Item(mav.MAV_CMD_NAV_TAKEOFF, lat, lon, alt),
            Item(mav.MAV_CMD_NAV_WAYPOINT, lat, lon, alt),
            Item(mav.MAV_CMD_NAV_LOITER_TIME, lat, lon, alt, param1=loiter_s)]


def result_name(code: int) -> str:
    """MAV_MISSION_RESULT name of an ack code, e.g. 'MAV_MISSION_DENIED'."""
    entry = mav.enums["MAV_MISSION_RESULT"].get(int(code))
    return entry.name if entry is not None else f"MAV_MISSION_RESULT({int(code)})"


class UploadError(RuntimeError):
    pass


def check_endpoint(endpoint: str) -> str:
    """A pymavlink connection string the coordinator may open: `udpout:host:port` (the
    vehicle listens), `udpin:host:port` (it sends to us), `udp:`, `tcp:`; a bare
    `host:port` means udpout; or `zenoh` (TUNNEL): the link is carried over the Zenoh mesh on
    the agent's own keys, and the coordinator's shell opens its local end."""
    if endpoint == TUNNEL:
        return endpoint
    if isinstance(endpoint, str) and re.fullmatch(r"[A-Za-z0-9_.-]{1,100}:[0-9]{1,5}", endpoint):
        endpoint = "udpout:" + endpoint
    if not isinstance(endpoint, str) or not ENDPOINT.fullmatch(endpoint) or \
            not 0 < int(endpoint.rsplit(":", 1)[1]) < 65536:
        raise ValueError(f"MAVLink endpoint {endpoint!r:.200} is not "
                         f"udpin|udpout|udp|tcp:host:port or {TUNNEL}")
    return endpoint


def connect(endpoint: str, source_system: int = GCS_SYSTEM,
            source_component: int = GCS_COMPONENT):
    """A MAVLink 2 connection, e.g. "udpout:127.0.0.1:14550".

    A `udpout:` socket is connected to the vehicle's address: it is bound to the interface
    that reaches the vehicle (loopback for a local one, so nothing off-host can reach it),
    and the kernel drops datagrams from anyone but the vehicle.  A `udpin:` socket is bound
    exclusively (`exclusive`).
    """
    conn = mavutil.mavlink_connection(check_endpoint(endpoint), source_system=source_system,
                                      source_component=source_component, dialect="common")
    if isinstance(conn, mavutil.mavudp) and conn.udp_server:
        exclusive(conn)
    elif isinstance(conn, mavutil.mavudp):
        try:
            conn.port.connect(conn.destination_addr)
        except OSError:
            conn.close()
            raise
    return whole_datagrams(conn)


def exclusive(conn):
    """Re-bind a `udpin:` connection's socket without SO_REUSEADDR, which pymavlink sets: with
    it, a local process binding the same port (SO_REUSEADDR too) took the datagrams meant
    for it and could answer in its name (issue 39).  Bound exclusively, a second bind of the
    port is refused (EADDRINUSE).  OSError if the port was taken meanwhile."""
    address = conn.port.getsockname()
    conn.port.close()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(address)
    except OSError:
        sock.close()
        raise
    sock.setblocking(False)
    conn.port, conn.fd = sock, sock.fileno()
    return conn


def whole_datagrams(conn):
    """On UDP no frame spans datagrams, but pymavlink's parser keeps an unfinished frame and
    reads the next datagram into it: one stray byte (0xFD) swallows the next ~265 bytes of
    good packets, a vehicle's heartbeats for seconds.  Here an unfinished frame still held
    when the next datagram arrives is dropped (and counted as a receive error)."""
    if not isinstance(conn, mavutil.mavudp):
        return conn  # a stream (tcp:): frames do span reads
    recv = conn.recv

    def fresh(n=None):
        p = conn.mav  # looked up each time: pymavlink may replace it
        left = p.buf_len()
        if left:
            head = p.buf[p.buf_index:p.buf_index + 3]
            if head[0] not in (mav.PROTOCOL_MARKER_V1, mav.PROTOCOL_MARKER_V2):
                return b""  # garbage the parser skips by itself
            if len(head) == 3:
                v2 = head[0] == mav.PROTOCOL_MARKER_V2
                need = head[1] + (mav.HEADER_LEN_V2 if v2 else mav.HEADER_LEN_V1) + 2 + \
                    (mav.MAVLINK_SIGNATURE_BLOCK_LEN if v2 and head[2] & mav.MAVLINK_IFLAG_SIGNED
                     else 0)
                if left >= need:
                    return b""  # a whole frame still to parse first
            p.buf, p.buf_index, p.expected_length = bytearray(), 0, mav.HEADER_LEN_V1 + 2
            p.total_receive_errors += 1
        return recv(n)

    conn.recv = fresh
    return conn


# answers worth trying again (a busy or interrupted vehicle), unlike refusals such as DENIED
TRANSIENT = {mav.MAV_MISSION_ERROR, mav.MAV_MISSION_OPERATION_CANCELLED,
             mav.MAV_MISSION_INVALID_SEQUENCE}


def _from(conn, msg, system: int, component: int) -> bool:
    """A mission answer from the vehicle, to us (not to another ground station)."""
    return msg.get_srcSystem() == system and component in (0, msg.get_srcComponent()) and \
        getattr(msg, "mission_type", MISSION) == MISSION and \
        getattr(msg, "target_system", conn.mav.srcSystem) in (0, conn.mav.srcSystem) and \
        getattr(msg, "target_component", conn.mav.srcComponent) in (0, conn.mav.srcComponent)


def _drain(conn, observe: Observer | None) -> None:
    """Answers left from an earlier transaction go; everything else is still seen."""
    while (msg := conn.recv_match(blocking=False)) is not None:
        if observe is not None and not msg.get_type().startswith("MISSION_"):
            observe(msg)


def _await(conn, types: tuple[str, ...], system: int, component: int, timeout_s: float,
           observe: Observer | None):
    """The next of `types` from the vehicle within `timeout_s`, else None; everything else
    (and every quiet 0.1 s) goes to `observe`, which may raise to abort."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        msg = conn.recv_match(blocking=True, timeout=min(left, 0.1))
        if msg is not None and msg.get_type() in types and _from(conn, msg, system, component):
            return msg
        if observe is not None:
            observe(msg)
    return None


def upload(conn, items: list[Item], target_system: int, target_component: int,
           timeout_s: float = ITEM_TIMEOUT_S, retries: int = RETRIES,
           observe: Observer | None = None) -> int:
    """Upload `items` as the vehicle's mission; returns the MAV_MISSION_RESULT it acknowledged
    (MAV_MISSION_ACCEPTED = 0).  Raises UploadError if the vehicle stops answering; any abort
    (also by `observe` raising) cancels the transfer on the vehicle."""
    n = len(items)

    def send_count():
        conn.mav.mission_count_send(target_system, target_component, n, MISSION)

    def send_item(seq: int):
        it = items[seq]
        conn.mav.mission_item_int_send(
            target_system, target_component, seq, it.frame, it.command, 1 if seq == 0 else 0, 1,
            it.param1, 0, 0, 0, int(round(it.lat * 1e7)), int(round(it.lon * 1e7)), it.alt,
            MISSION)

    _drain(conn, observe)
    send_count()
    last: int | None = None  # the last item sent: what to resend when the vehicle is quiet
    tries = 0
    # a vehicle that keeps asking must still finish: a bound on the whole transfer
    give_up = time.monotonic() + timeout_s * (n + 1) * (retries + 1)
    try:
        while True:
            msg = _await(conn, ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"),
                         target_system, target_component, timeout_s, observe)
            if msg is None or time.monotonic() > give_up:
                tries += 1
                if tries > retries or time.monotonic() > give_up:
                    raise UploadError(f"vehicle {target_system}:{target_component} did not "
                                      f"answer after {retries} retries")
                send_count() if last is None else send_item(last)
                continue
            if msg.get_type() == "MISSION_ACK":
                code = int(msg.type)
                if code == mav.MAV_MISSION_ACCEPTED and n and last != n - 1:
                    continue  # a late ACK of an earlier transfer, not of this one
                return code
            seq = int(msg.seq)
            if not 0 <= seq < n:
                continue  # a request out of range: the vehicle will time out and ask again
            send_item(seq)
            last, tries = seq, 0
    except BaseException:
        conn.mav.mission_ack_send(target_system, target_component,
                                  mav.MAV_MISSION_OPERATION_CANCELLED, MISSION)
        raise


def clear(conn, target_system: int, target_component: int,
          timeout_s: float = ITEM_TIMEOUT_S, retries: int = RETRIES,
          observe: Observer | None = None) -> int:
    """Clear the vehicle's mission (MISSION_CLEAR_ALL); returns the ack's result code."""
    _drain(conn, observe)
    for _ in range(retries + 1):
        conn.mav.mission_clear_all_send(target_system, target_component, MISSION)
        msg = _await(conn, ("MISSION_ACK",), target_system, target_component, timeout_s,
                     observe)
        if msg is not None:
            return int(msg.type)
    raise UploadError(f"vehicle {target_system}:{target_component} did not acknowledge "
                      f"clearing after {retries} retries")
