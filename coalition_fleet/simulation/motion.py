"""Where a simulated robot goes: straight lines over a flat earth, which is near enough
over the few hundred metres of a site (a degree of longitude shrinks with cos(latitude))."""

from __future__ import annotations

import math

M_PER_DEG_LAT = 110_540.0
M_PER_DEG_LON = 111_320.0  # at the equator


def offset_m(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
    """(east, north) metres from a to b, both (lat, lon) degrees."""
    return ((b[1] - a[1]) * M_PER_DEG_LON * math.cos(math.radians(a[0])),
            (b[0] - a[0]) * M_PER_DEG_LAT)


def shifted(at: tuple[float, float], east: float, north: float) -> tuple[float, float]:
    """`at` moved by (east, north) metres."""
    return (at[0] + north / M_PER_DEG_LAT,
            at[1] + east / (M_PER_DEG_LON * math.cos(math.radians(at[0]))))


def moved(at: tuple[float, float], to: tuple[float, float], metres: float
          ) -> tuple[tuple[float, float], bool]:
    """`at` moved up to `metres` straight towards `to`; and whether it got there."""
    east, north = offset_m(at, to)
    d = math.hypot(east, north)
    if d <= metres:
        return to, True
    return shifted(at, east * metres / d, north * metres / d), False


def heading_deg(at: tuple[float, float], to: tuple[float, float], keep: float) -> float:
    """The heading from `at` to `to`, clockwise from north (`keep` when they are one)."""
    east, north = offset_m(at, to)
    return math.degrees(math.atan2(east, north)) % 360.0 if east or north else keep
