"""FLEET.toml (simulated fleets) and TASKS.toml (a coordinator's task set), read and checked.

FLEET.toml:
    fleet = "robotarium"
    [[species]]
    name = "ground"
    count = 5
    traits = { coverage_m2 = 2.0, ground = 1.0, payload_lb = 10.0 }
    mavlink = true              # optional: simulated autopilots, or instead
    autopilots = [{ endpoint = "udpout:10.0.0.7:14550", system = 1 }]   # real ones, one a robot

TASKS.toml:
    [[task]]
    name = "move_debris"
    location = { lat = 33.7756, lon = -84.3963, alt = 10.0 }   # optional (aerial missions)
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from coalition_agent.keys import DEFAULT_FLEET, NAME

from coalition_fleet.allocation.documents import one_line
from coalition_fleet.allocation.limits import MAX_SPECIES, MAX_TASKS, MAX_WEIGHT, MIN_WEIGHT
from coalition_fleet.allocation.model import TaskSpec  # the model's record; read here from files
from coalition_fleet.allocation.priorities import DEFAULT_PRIORITY, PRIORITIES
from coalition_fleet.protocol import check_name as _check_name

MAX_ROBOTS = 10_000  # robots in one fleet file (a simulated fleet runs a process for each)
MAX_FILE_BYTES = 1024 * 1024  # a FLEET.toml or TASKS.toml
MAX_TABLES = {"species": MAX_SPECIES, "task": MAX_TASKS}  # the allocator's own limits
# a task's location, degrees and metres above the home altitude (MAVLink's int32 fields hold
# degrees × 1e7, so nothing outside these ranges could be flown)
LOCATION = {"lat": (-90.0, 90.0), "lon": (-180.0, 180.0), "alt": (0.0, 10_000.0)}


MAX_SPEED_M_S = 100.0  # a simulated robot's speed
MAX_ENDPOINT = 128  # characters of a MAVLink endpoint (advertisement/1's limit)


@dataclass(frozen=True)
class Autopilot:
    """An autopilot the robot does not simulate: where the coordinator reaches it over
    MAVLink (advertised as the robot's `mavlink`; docs/files.md)."""

    endpoint: str  # udpout|udpin|udp|tcp:host:port, checked where MAVLink is spoken
    system: int  # 1-254 (255 is the ground station's)
    component: int = 1  # MAV_COMP_ID_AUTOPILOT1

    def advertised(self) -> dict:
        return {"system": self.system, "component": self.component, "endpoint": self.endpoint}


@dataclass(frozen=True)
class SpeciesSpec:
    name: str
    count: int
    traits: dict[str, float]
    mavlink: bool = False  # simulated as a MAVLink vehicle (aerial units)
    autopilots: tuple[Autopilot, ...] = ()  # or real ones: robot <name>-<n> has the n-th
    speed_m_s: float | None = None  # a simulated robot's speed (None: its kind's default)


@dataclass(frozen=True)
class FleetSpec:
    fleet: str
    species: tuple[SpeciesSpec, ...]
    depot: dict[str, float] | None = None  # where simulated robots start: lat, lon degrees

    def agents(self) -> list[tuple[str, SpeciesSpec]]:
        """(agent id, species) for every robot: ids are `<species>-<n>`."""
        return [(f"{s.name}-{i + 1}", s) for s in self.species for i in range(s.count)]


def _read(path: str | Path, what: str) -> dict:
    try:
        size = Path(path).stat().st_size
    except OSError as exc:
        raise ValueError(f"{what} {path}: {exc.strerror or exc}") from None
    if size > MAX_FILE_BYTES:  # a million species once took 33 s to parse
        raise ValueError(f"{what} {path}: {size} bytes, at most {MAX_FILE_BYTES} are allowed "
                         "(docs/limits.md)")
    try:
        return tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ValueError(f"{what} {path}: {exc.strerror or exc}") from None
    except RecursionError:
        raise ValueError(f"{what} {path}: not TOML (nested too deeply)") from None
    except ValueError as exc:  # TOMLDecodeError, UnicodeDecodeError, an int of 5000 digits
        raise ValueError(one_line(f"{what} {path}: not TOML ({exc})")) from None


def _key(k) -> str:
    """A table key as it may appear in a reason: unprintable ones quoted."""
    return k if isinstance(k, str) and k.isprintable() and k else repr(k)


def check_name(value, what: str) -> str:
    try:
        _check_name(value, what)
    except ValueError as exc:  # it quotes the value in full
        raise ValueError(one_line(str(exc))) from None
    if not NAME.fullmatch(value):  # its `$` lets "ground\n" through
        raise ValueError(one_line(f"{what} {value!r} must be 1-64 of A-Z a-z 0-9 _ . : -"))
    return value


def _number(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not _is_finite(v) or v < 0:
        raise ValueError(one_line(f"{where} must be a finite number ≥ 0, got {v!r}"))
    return float(v)


def _is_finite(v: int | float) -> bool:
    """Finite and a float: integers too large for one are not."""
    return math.isfinite(v) if isinstance(v, float) else abs(v) <= 1e308


def _named_tables(doc: dict, table: str, what: str):
    """(where, entry, name) for each [[table]] entry, names checked and unique."""
    raw = doc.get(table)
    if not isinstance(raw, list) or not raw:
        raise ValueError(f"{what}: needs at least one [[{table}]]")
    limit = MAX_TABLES[table]
    if len(raw) > limit:
        raise ValueError(f"{what}: {len(raw)} [[{table}]] tables, at most {limit} are allowed "
                         "(docs/limits.md)")
    names = set()
    for i, entry in enumerate(raw):
        where = f"{what}: {table}[{i}]"
        if not isinstance(entry, dict):
            raise ValueError(f"{where} is not a table")
        name = check_name(entry.get("name"), f"{where}.name")
        if name in names:
            raise ValueError(f"{where}: duplicate {table} {name!r}")
        names.add(name)
        yield where, entry, name


def read_fleet(path: str | Path) -> FleetSpec:
    doc = _read(path, "fleet file")
    fleet = check_name(doc.get("fleet", DEFAULT_FLEET), "fleet name")
    out = []
    total = 0
    taken: set[tuple[str, int, int]] = set()  # (endpoint, system, component) of autopilots
    for where, s, name in _named_tables(doc, "species", f"fleet file {path}"):
        count = s.get("count")
        if isinstance(count, bool) or not isinstance(count, int) or \
                not 0 <= count <= MAX_ROBOTS:
            raise ValueError(one_line(f"{where}.count must be a whole number from 0 to "
                                      f"{MAX_ROBOTS}, got {count!r}"))
        total += count
        if total > MAX_ROBOTS:  # one process per robot: more would not start anyway
            raise ValueError(f"fleet file {path}: more than {MAX_ROBOTS} robots in all")
        traits = s.get("traits")
        if not isinstance(traits, dict) or not traits:
            raise ValueError(f"{where}.traits must be a table of named numbers")
        mavlink = s.get("mavlink", False)
        if not isinstance(mavlink, bool):
            raise ValueError(one_line(f"{where}.mavlink must be true or false, got {mavlink!r}"))
        autopilots = _autopilots(s, where, count, mavlink, taken)
        speed = s.get("speed_m_s")
        if speed is not None:
            speed = _within(speed, f"{where}.speed_m_s", 0.1, MAX_SPEED_M_S)
        out.append(SpeciesSpec(name, count, {k: _number(v, f"{where}.traits.{_key(k)}")
                                             for k, v in traits.items()},
                               mavlink, autopilots, speed))
    depot = doc.get("depot")
    if depot is not None:
        if not isinstance(depot, dict) or set(depot) != {"lat", "lon"}:
            raise ValueError(f"fleet file {path}: depot must be a table of lat and lon only")
        depot = {k: _within(depot[k], f"fleet file {path}: depot.{k}", *LOCATION[k])
                 for k in ("lat", "lon")}
    return FleetSpec(fleet, tuple(out), depot)


def _autopilots(s: dict, where: str, count: int, simulated: bool,
                taken: set[tuple[str, int, int]]) -> tuple[Autopilot, ...]:
    """A species' `autopilots`: one per robot, none shared (a vehicle is one robot's)."""
    raw = s.get("autopilots")
    if raw is None:
        return ()
    if simulated:
        raise ValueError(f"{where}: mavlink = true (simulated autopilots) and autopilots "
                         "(real ones) exclude each other")
    if not isinstance(raw, list) or len(raw) != count:
        raise ValueError(one_line(f"{where}.autopilots must be a list of {count} tables, one "
                                  f"per robot, got {raw!r}"))
    out = []
    for i, a in enumerate(raw):
        at = f"{where}.autopilots[{i}]"
        if not isinstance(a, dict):
            raise ValueError(f"{at} is not a table")
        unknown = sorted(_key(k) for k in a if k not in ("endpoint", "system", "component"))
        if unknown:
            raise ValueError(one_line(f"{at} has {', '.join(unknown)}: only endpoint, system "
                                      "and component"))
        endpoint, system, component = a.get("endpoint"), a.get("system"), a.get("component", 1)
        if not isinstance(endpoint, str) or not 0 < len(endpoint) <= MAX_ENDPOINT:
            raise ValueError(one_line(f"{at}.endpoint must be a string of 1-{MAX_ENDPOINT} "
                                      f"characters, got {endpoint!r}"))
        for field_, value, low, high in (("system", system, 1, 254),
                                         ("component", component, 0, 255)):
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ValueError(one_line(f"{at}.{field_} must be a whole number from {low} to "
                                          f"{high}, got {value!r}"))
        if (endpoint, system, component) in taken:
            raise ValueError(one_line(f"{at}: vehicle {system}:{component} at {endpoint} is "
                                      "already another robot's"))
        taken.add((endpoint, system, component))
        out.append(Autopilot(endpoint, system, component))
    return tuple(out)


def read_tasks(path: str | Path) -> tuple[TaskSpec, ...]:
    doc = _read(path, "tasks file")
    out = []
    for where, t, name in _named_tables(doc, "task", f"tasks file {path}"):
        loc = t.get("location", {})
        if not isinstance(loc, dict):
            raise ValueError(f"{where}.location must be a table")
        unknown = sorted(_key(k) for k in loc if k not in LOCATION)
        if unknown:
            raise ValueError(one_line(f"{where}.location has {', '.join(unknown)}: only lat, "
                                      "lon and alt"))
        if loc and not {"lat", "lon"} <= set(loc):
            raise ValueError(f"{where}.location needs both lat and lon")
        priority = t.get("priority", DEFAULT_PRIORITY)
        if priority not in PRIORITIES:
            raise ValueError(one_line(f"{where}.priority must be one of "
                                      f"{', '.join(PRIORITIES)}, got {priority!r}"))
        weight = t.get("weight")
        if weight is not None:
            weight = _within(weight, f"{where}.weight", MIN_WEIGHT, MAX_WEIGHT)
        out.append(TaskSpec(name, {k: _within(v, f"{where}.location.{k}", *LOCATION[k])
                                   for k, v in loc.items()}, priority, weight))
    return tuple(out)


def _within(v, where: str, lo: float, hi: float) -> float:
    v = _finite(v, where)
    if not lo <= v <= hi:
        raise ValueError(f"{where} must be within [{lo:g}, {hi:g}], got {v:g}")
    return v


def _finite(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not _is_finite(v):
        raise ValueError(one_line(f"{where} must be a finite number, got {v!r}"))
    return float(v)
