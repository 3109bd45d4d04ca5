"""MAVLink for aerial units: an assignment becomes a mission, uploaded by the standard mission
protocol (MISSION_COUNT → MISSION_REQUEST_INT → MISSION_ITEM_INT → MISSION_ACK).

The uploader speaks as a ground station (component MAV_COMP_ID_MISSIONPLANNER) in MAVLink 2,
targets the vehicle's system and component ids, answers MISSION_REQUEST_INT and the older
MISSION_REQUEST alike, resends MISSION_COUNT when the vehicle does not ask, and reports the
vehicle's MISSION_ACK result (MAV_MISSION_ACCEPTED or the error code).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")  # pymavlink speaks MAVLink 1 unless told otherwise
from pymavlink import mavutil  # noqa: E402

mav = mavutil.mavlink
GCS_SYSTEM = 255  # the ground-station convention
GCS_COMPONENT = mav.MAV_COMP_ID_MISSIONPLANNER
ITEM_TIMEOUT_S = 1.5  # the mission service's default per-item timeout
RETRIES = 5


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
    """Take off, fly to the task's location and loiter there; no location: an empty mission
    (released units get their mission cleared)."""
    if not location:
        return []
    lat, lon, alt = location.get("lat", 0.0), location.get("lon", 0.0), location.get("alt", 10.0)
    return [Item(mav.MAV_CMD_NAV_TAKEOFF, lat, lon, alt),
            Item(mav.MAV_CMD_NAV_WAYPOINT, lat, lon, alt),
            Item(mav.MAV_CMD_NAV_LOITER_TIME, lat, lon, alt, param1=loiter_s)]


class UploadError(RuntimeError):
    pass


def connect(endpoint: str, source_system: int = GCS_SYSTEM,
            source_component: int = GCS_COMPONENT):
    """A MAVLink 2 connection, e.g. "udpout:127.0.0.1:14550"."""
    return mavutil.mavlink_connection(endpoint, source_system=source_system,
                                      source_component=source_component, dialect="common")


def upload(conn, items: list[Item], target_system: int, target_component: int,
           timeout_s: float = ITEM_TIMEOUT_S, retries: int = RETRIES) -> int:
    """Upload `items` as the vehicle's mission; returns the MAV_MISSION_RESULT it acknowledged
    (MAV_MISSION_ACCEPTED = 0).  Raises UploadError if the vehicle stops answering."""
    mtype = mav.MAV_MISSION_TYPE_MISSION

    def send_count():
        conn.mav.mission_count_send(target_system, target_component, len(items), mtype)

    while conn.recv_match(blocking=False) is not None:  # answers to an earlier transaction
        pass
    send_count()
    tries, deadline = 0, time.monotonic() + timeout_s
    while True:
        msg = conn.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"],
                              blocking=True, timeout=max(deadline - time.monotonic(), 0.01))
        if msg is None:  # nothing in time: say it again (count or the last item)
            tries += 1
            if tries > retries:
                raise UploadError(f"vehicle {target_system}:{target_component} did not answer "
                                  f"after {retries} retries")
            send_count()
            deadline = time.monotonic() + timeout_s
            continue
        if msg.get_srcSystem() != target_system or getattr(msg, "mission_type", 0) != mtype:
            continue
        if msg.get_type() == "MISSION_ACK":
            return int(msg.type)
        seq = int(msg.seq)
        if not 0 <= seq < len(items):
            continue  # a request out of range: the vehicle will time out and ask again
        it = items[seq]
        conn.mav.mission_item_int_send(
            target_system, target_component, seq, it.frame, it.command, 1 if seq == 0 else 0, 1,
            it.param1, 0, 0, 0, int(round(it.lat * 1e7)), int(round(it.lon * 1e7)), it.alt,
            mtype)
        tries, deadline = 0, time.monotonic() + timeout_s
