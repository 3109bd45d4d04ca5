"""Where robots and task sites are, as Foxglove `LocationFix` messages (pure: no I/O).

Foxglove's Map panel draws any topic whose schema is named `foxglove.LocationFix`.  The bus
says where things are in its own words (a robot's `pose/1`, a task's `location` in
`task_set/1`); this module turns those into LocationFix messages
(`schemas/location-fix.schema.json`) on one topic per robot and one per task site, so that the
live Foxglove server (`console.foxglove`) and the MCAP recorder (`logs.recorder`) write the
same messages on the same topics, and a recorded log draws the same map as the live fleet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from urllib.parse import quote

SCHEMA_NAME = "foxglove.LocationFix"  # what the Map panel looks for: exactly this
KIND = "location-fix"  # its schema file, schemas/location-fix.schema.json
UNKNOWN = 0  # position_covariance_type: the bus reports no accuracy
NO_COVARIANCE = (0.0,) * 9


@dataclass(frozen=True)
class Located:
    """One LocationFix message, the topic it goes on, and the bus key it was derived from
    (kept in the channel's metadata, so a reader of the log can tell where it came from)."""

    topic: str
    message: dict
    source: str


def robot_topic(fleet: str, agent: str) -> str:
    """`/fleet/<fleet>/robot/<id>/location` (fleet names and ids are one key segment)."""
    return f"/fleet/{fleet}/robot/{agent}/location"


def site_topic(fleet: str, task: str) -> str:
    """`/fleet/<fleet>/task/<name>/location`; a task-set name is free text, so any character
    outside a key segment's is percent-encoded and one name stays one topic segment."""
    return f"/fleet/{fleet}/task/{quote(task, safe='_.:-')}/location"


def timestamp(at_ns: int) -> dict:
    """Foxglove's {sec, nsec} of a time in nanoseconds since the epoch."""
    sec, nsec = divmod(max(0, int(at_ns)), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def fix(frame_id: str, lat: float, lon: float, alt: float, at_ns: int) -> dict:
    """A LocationFix; ValueError for a position the Map panel could not place (out of range
    or not finite: a peer's task set is only checked to hold numbers)."""
    lat, lon, alt = float(lat), float(lon), float(alt)
    if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
        raise ValueError(f"latitude {lat!r} is outside [-90, 90]")
    if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
        raise ValueError(f"longitude {lon!r} is outside [-180, 180]")
    if not math.isfinite(alt):
        raise ValueError(f"altitude {alt!r} is not finite")
    return {"timestamp": timestamp(at_ns), "frame_id": frame_id, "latitude": lat,
            "longitude": lon, "altitude": alt, "position_covariance": list(NO_COVARIANCE),
            "position_covariance_type": UNKNOWN}


def from_pose(fleet: str, agent: str, pose: dict, at_ns: int, source: str) -> Located:
    """A robot's `pose/1` (already checked against its schema) as its LocationFix; `agent` is
    the key's, never the payload's (identity comes from the key)."""
    return Located(robot_topic(fleet, agent),
                   fix(agent, pose["lat"], pose["lon"], pose.get("alt", 0.0), at_ns), source)


def site(fleet: str, task: dict, at_ns: int, source: str) -> Located | None:
    """One task of a `task_set/1` as its site's LocationFix; None for a task without a
    location (it has no site: no mission either).  The altitude is the task's `alt` (metres
    above the vehicles' home), 0 without one."""
    where = task.get("location") or {}
    if "lat" not in where and "lon" not in where:
        return None
    if "lat" not in where or "lon" not in where:
        raise ValueError(f"task {task['name']!r}: a location needs both lat and lon")
    return Located(site_topic(fleet, task["name"]),
                   fix(task["name"], where["lat"], where["lon"], where.get("alt", 0.0), at_ns),
                   source)
