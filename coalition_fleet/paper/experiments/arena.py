"""A Robotarium-scale simulation of the emergency-response mission (issue 17, item 7).

Success used to be a trait check of the coalition against the paper's table, so 100
"trials" were 100 repeats of one deterministic question.  Here a coalition is judged by what
its robots do in a simulated arena of the Robotarium's size (3.2 m × 2 m), trial by trial:

- **Robots** have unicycle kinematics (x, y, heading; forward speed and turn rate), driven to
  their task's site by a go-to-goal controller, stepped at 10 Hz (the Robotarium controls
  at 30 Hz; at these speeds the paths differ by millimetres).  Each
  trial draws, under its seed, every robot's start pose in the start zone, its top speed
  (±20 % around its species' nominal) and its sensing (±10 % around its coverage trait).
- **Move debris** (50 lb): robots of one kind (ground robots push, aerial ones lift; the two
  cannot combine) whose payloads on site add up to the debris' weight carry it to the
  drop zone, 0.6 m away, at the slowest carrier's speed.
- **Search an urban area** (8 m²): each robot on site sweeps its coverage every SWEEP_S
  seconds (times its sensing); the area must be covered by the deadline.
- **Retrieve from a narrow passage**: only miniature robots fit in; those that enter search
  the passage's 6 m² as above.  A robot that is not miniature stops at the entrance.

A task succeeds if its work is done within DEADLINE_S.  Collisions between robots are not
modelled (the Robotarium's barrier certificates keep real robots apart at a small cost in
time).  It is a simulation of the mission, not the Robotarium; docs/results.md says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DT = 0.1  # s: the simulation step
DEADLINE_S = 30.0
SWEEP_S = 10.0  # a robot on site covers its coverage trait's area in this long
ARRIVED_M = 0.05  # a robot this close to its goal is there
ARENA = ((-1.6, 1.6), (-1.0, 1.0))  # x, y in metres
START = ((-1.5, -1.0), (-0.9, 0.9))  # where robots wait before the mission
SITES = {"move_debris": (0.0, 0.7), "search_urban": (1.1, 0.0), "retrieve_narrow": (0.3, -0.7)}
DROP = (0.6, 0.7)  # where the debris goes
DEBRIS_LB = 50.0
AREA_M2 = {"search_urban": 8.0, "retrieve_narrow": 6.0}
# nominal top speeds (m/s): the Robotarium's GRITSbots drive at up to 0.2 m/s
SPEED = {"ground": 0.15, "aerial": 0.25, "mini_ground": 0.10, "mini_aerial": 0.18}
SPEED_SPREAD, SENSING_SPREAD = 0.2, 0.1


@dataclass
class Robot:
    species: str
    x: float
    y: float
    heading: float
    speed: float  # top speed this trial (m/s)
    coverage: float  # m² per sweep this trial
    payload: float
    aerial: bool
    miniature: bool


def robots_for(task_counts: dict[str, int], traits: dict[str, dict[str, float]],
               rng: np.random.Generator) -> list[Robot]:
    """The robots of one coalition, each drawn for this trial."""
    out = []
    for sp, n in task_counts.items():
        t = traits[sp]
        for _ in range(int(n)):
            out.append(Robot(sp, rng.uniform(*START[0]), rng.uniform(*START[1]),
                             rng.uniform(-np.pi, np.pi),
                             SPEED[sp] * rng.uniform(1 - SPEED_SPREAD, 1 + SPEED_SPREAD),
                             t["coverage_m2"] * rng.uniform(1 - SENSING_SPREAD,
                                                             1 + SENSING_SPREAD),
                             t["payload_lb"], t["aerial"] > 0, t["miniature"] > 0))
    return out


def drive(robots: list[Robot], goals: np.ndarray, horizon_s: float) -> np.ndarray:
    """Unicycle go-to-goal for every robot at once (robot i to goals[i]); each robot's
    arrival time (inf: not within the horizon)."""
    n = len(robots)
    arrived = np.full(n, np.inf)
    if not n:
        return arrived
    p = np.array([[r.x, r.y] for r in robots])
    th = np.array([r.heading for r in robots])
    vmax = np.array([r.speed for r in robots])
    for k in range(int(round(horizon_s / DT))):
        d = goals - p
        dist = np.hypot(d[:, 0], d[:, 1])
        arrived[(dist < ARRIVED_M) & np.isinf(arrived)] = k * DT
        going = np.isinf(arrived)
        if not going.any():
            break
        err = np.arctan2(d[:, 1], d[:, 0]) - th
        err = (err + np.pi) % (2 * np.pi) - np.pi
        v = np.where(going, np.minimum(vmax, dist / DT) * np.clip(np.cos(err), 0.0, None), 0.0)
        w = np.where(going, np.clip(4.0 * err, -np.pi / DT / 2, np.pi / DT / 2), 0.0)
        p += DT * np.column_stack([v * np.cos(th), v * np.sin(th)])
        np.clip(p[:, 0], *ARENA[0], out=p[:, 0])
        np.clip(p[:, 1], *ARENA[1], out=p[:, 1])
        th += DT * w
    return arrived


def _covered_by(robots: list[Robot], arrived: np.ndarray, area: float) -> bool:
    """Whether the robots on site sweep `area` before the deadline."""
    rate = np.array([r.coverage for r in robots]) / SWEEP_S
    on = np.isfinite(arrived)
    return bool((rate[on] * np.maximum(DEADLINE_S - arrived[on], 0.0)).sum() >= area)


DONE, LATE, SHORT = "done", "late", "short"  # a task's outcome (`task_outcome`)


def task_outcome(task: str, robots: list[Robot], arrived: np.ndarray) -> str:
    """One task's coalition, arriving at its site at `arrived`: DONE in time, LATE (it has
    what the work needs, but travel and work do not fit before the deadline) or SHORT (it
    lacks what the work needs even on arrival at once: payload of one kind, coverage, or
    miniature robots for the passage).  Why a capability check and the simulation disagree
    is one of these (docs/results.md, Robotarium)."""
    if task == "move_debris":
        drop = float(np.hypot(DROP[0] - SITES[task][0], DROP[1] - SITES[task][1]))
        enough = False
        for aerial in (False, True):  # pushers and lifters cannot share the load
            kind = [r for r in robots if r.aerial == aerial]
            enough |= sum(r.payload for r in kind) >= DEBRIS_LB
            crew = sorted((i for i, r in enumerate(robots)
                           if r.aerial == aerial and np.isfinite(arrived[i])),
                          key=lambda i: arrived[i])
            load = 0.0
            for n, i in enumerate(crew):  # the debris moves once enough of them are there
                load += robots[i].payload
                if load >= DEBRIS_LB:
                    slowest = min(robots[c].speed for c in crew[:n + 1])
                    if arrived[i] + drop / slowest <= DEADLINE_S:
                        return DONE
                    break
        return LATE if enough else SHORT
    if _covered_by(robots, arrived, AREA_M2[task]):
        return DONE
    capacity = sum(r.coverage for r in robots) / SWEEP_S * DEADLINE_S
    return LATE if robots and capacity >= AREA_M2[task] else SHORT


def task_succeeds(task: str, robots: list[Robot], arrived: np.ndarray) -> bool:
    """Whether one task's coalition does the task in time (module docstring)."""
    return task_outcome(task, robots, arrived) == DONE


def trial(X: np.ndarray, species: list[str], traits: dict[str, dict[str, float]],
          tasks: list[str], seed: int) -> list[bool]:
    """Each task's success for the assignment X (tasks × species) in the trial `seed`: the
    same seed draws the same robots whatever X, so methods meet the same trials."""
    return [o == DONE for o in outcomes(X, species, traits, tasks, seed)]


def outcomes(X: np.ndarray, species: list[str], traits: dict[str, dict[str, float]],
             tasks: list[str], seed: int) -> list[str]:
    """Each task's outcome (`task_outcome`) for X in the trial `seed` (`trial`)."""
    coalitions, goals = [], []
    for m, task in enumerate(tasks):
        rng = np.random.default_rng([seed, m])  # per task: X elsewhere does not shift it
        counts = {sp: int(X[m][s]) for s, sp in enumerate(species) if X[m][s] > 0}
        robots = robots_for(counts, traits, rng)
        if task == "retrieve_narrow":  # only miniature robots get into the passage
            robots = [r for r in robots if r.miniature]
        coalitions.append(robots)
        goals += [SITES[task]] * len(robots)
    arrived = drive([r for c in coalitions for r in c], np.array(goals).reshape(-1, 2),
                    DEADLINE_S)
    out, at = [], 0
    for task, robots in zip(tasks, coalitions):
        out.append(task_outcome(task, robots, arrived[at:at + len(robots)]))
        at += len(robots)
    return out
