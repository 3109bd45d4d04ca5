"""Many agents in one Zenoh session, and a watcher of every plan the bus carries.

One client session stands in for many robots (a liveliness token and an advertisement per
agent id), so a thousand agents cost one process.
"""

from __future__ import annotations

import heapq
import random
import threading
import time

import zenoh
from coalition_agent import PROTOCOL, client_config

from coalition_fleet.protocol import Keys, decode, encode


class Crowd:
    """Agents of one fleet, all in one client session: join, leave, advertise.

    `species` maps each species name to its traits (name → value).
    """

    def __init__(self, endpoint: str, fleet: str, species: dict[str, dict[str, float]]) -> None:
        self.keys = Keys(fleet)
        self.traits = species
        self.session = zenoh.open(client_config([endpoint]))
        self.tokens: dict[str, zenoh.LivelinessToken] = {}
        self.species: dict[str, str] = {}
        self.joined: dict[str, list[float]] = {}  # agent → join times
        self.lost: dict[str, list[float]] = {}  # agent → loss times

    def advertise(self, aid: str) -> None:
        self.session.put(self.keys.agent(aid, "advertisement"), encode(
            {"schema": "advertisement/1", "id": aid, "species": self.species[aid],
             "traits": self.traits[self.species[aid]], "session": "crowd",
             "protocol": PROTOCOL}))

    def join(self, aid: str, species: str) -> None:
        self.species[aid] = species
        self.advertise(aid)
        self.tokens[aid] = self.session.liveliness().declare_token(self.keys.agent(aid, "alive"))
        self.joined.setdefault(aid, []).append(time.monotonic())

    def pose(self, aid: str, lat: float, lon: float) -> None:
        self.session.put(self.keys.agent(aid, "pose"), encode(
            {"schema": "pose/1", "agent": aid, "lat": lat, "lon": lon, "alt": 0.0}))

    def leave(self, aid: str) -> None:
        self.tokens.pop(aid).undeclare()
        self.lost.setdefault(aid, []).append(time.monotonic())

    def close(self) -> None:
        self.session.close()


def crowd_process(endpoint: str, fleet: str, species: dict[str, dict[str, float]],
                  ids: list[str], commands, replies) -> None:
    """A Crowd in a process of its own (multiprocessing's spawn), so that what is measured
    or tested in the caller's process is not slowed by it: `ids` join (species in turn),
    "joined" is replied, then commands are followed and echoed: "advertise" (one round),
    "leave <id>", "poses <hz>" (from now on every agent present says where it is, `hz`
    times a second, wandering around a point, as robots at work do; 0 stops), "stop"."""
    crowd = Crowd(endpoint, fleet, species)
    names = list(species)
    for i, aid in enumerate(ids):
        crowd.join(aid, names[i % len(names)])
    replies.put("joined")
    period = [0.0]
    stop = threading.Event()
    lock = threading.Lock()

    def wander() -> None:
        rng = random.Random(0)
        at = {aid: (33.7758 + rng.uniform(-1e-3, 1e-3), -84.3964 + rng.uniform(-1e-3, 1e-3))
              for aid in ids}
        while not stop.wait(period[0] or 0.1):
            if not period[0]:
                continue
            with lock:
                present = list(crowd.tokens)
            for aid in present:
                lat, lon = at[aid]
                at[aid] = (lat + rng.uniform(-2e-6, 2e-6), lon + rng.uniform(-2e-6, 2e-6))
                crowd.pose(aid, *at[aid])

    walker = threading.Thread(target=wander, daemon=True)
    walker.start()
    while (cmd := commands.get()) != "stop":
        if cmd == "advertise":
            for aid in list(crowd.tokens):
                crowd.advertise(aid)
        elif cmd.startswith("leave "):
            with lock:
                crowd.leave(cmd.split()[1])
        elif cmd.startswith("poses "):
            hz = float(cmd.split()[1])
            period[0] = 1.0 / hz if hz > 0 else 0.0
        replies.put(cmd)
    stop.set()
    walker.join()
    crowd.close()


class Watcher:
    """Every plan as the bus carried it, with when it arrived."""

    def __init__(self, endpoint: str, fleet: str) -> None:
        self.session = zenoh.open(client_config([endpoint]))
        self.plans: list[tuple[float, dict]] = []
        self.holding: dict[str, dict] = {}
        self._lock = threading.Lock()
        k = Keys(fleet)
        self.session.declare_subscriber(k.plan, self._on_plan)
        self.session.declare_subscriber(k.agents("assignment"), self._on_assignment)

    def _on_plan(self, sample) -> None:
        msg = decode(sample.payload.to_bytes(), "plan/1")
        with self._lock:
            self.plans.append((time.monotonic(), msg))

    def _on_assignment(self, sample) -> None:
        msg = decode(sample.payload.to_bytes(), "assignment/1")
        with self._lock:
            old = self.holding.get(msg["agent"])
            if old is None or (msg["epoch"], msg["plan"]) >= (old["epoch"], old["plan"]):
                self.holding[msg["agent"]] = msg

    def close(self) -> None:
        self.session.close()


class PacedCrowd(Crowd):
    """A Crowd whose agents re-advertise on their own, each every 1-5 s (its own period,
    from `period_s`, with a random phase), as a fleet of real robots does, and which notes
    when each agent first hears its assignment.

    Ids must start with `prefix` (say "c0-"): the crowd subscribes to `agent/*/<prefix>$*/
    assignment` only, so that ten crowds of a thousand do not each receive all ten thousand
    robots' assignments.
    """

    def __init__(self, endpoint: str, fleet: str, species: dict[str, dict[str, float]],
                 prefix: str, period_s: tuple[float, float] = (1.0, 5.0),
                 seed: int = 0) -> None:
        super().__init__(endpoint, fleet, species)
        self.period_s = period_s
        self.rng = random.Random(seed)
        self.first_assignment: dict[str, float] = {}  # agent → when its first one came
        self.adverts_sent = 0
        self._lock = threading.Lock()
        self._due: list[tuple[float, str]] = []  # (next advertisement at, agent): a heap
        self._period: dict[str, float] = {}
        self._payloads: dict[str, tuple[zenoh.Publisher, bytes]] = {}
        self._stop = threading.Event()
        self._sub = self.session.declare_subscriber(
            f"{self.keys.base}/agent/*/{prefix}$*/assignment", self._on_assignment)
        self._pacer = threading.Thread(target=self._pace, daemon=True, name="pacer")
        self._pacer.start()

    def _on_assignment(self, sample) -> None:
        aid = self.keys.agent_id(str(sample.key_expr))
        if aid is not None and aid not in self.first_assignment:
            self.first_assignment[aid] = time.monotonic()

    def advertise(self, aid: str) -> None:
        """The agent's advertisement, encoded (and so checked) once, on a publisher of its
        own: a robot's repeats are the same bytes, checking each of thousands a second would
        starve the crowd, and a session's put on an undeclared key costs time in proportion
        to the liveliness tokens the session holds (1.7 ms each with 1,500 of them)."""
        got = self._payloads.get(aid)
        if got is None:
            got = self._payloads[aid] = (
                self.session.declare_publisher(self.keys.agent(aid, "advertisement")),
                encode({"schema": "advertisement/1", "id": aid, "species": self.species[aid],
                        "traits": self.traits[self.species[aid]], "session": "crowd",
             "protocol": PROTOCOL}))
        publisher, payload = got
        publisher.put(payload)

    def join(self, aid: str, species: str) -> None:
        super().join(aid, species)
        with self._lock:
            period = self._period[aid] = self.rng.uniform(*self.period_s)
            heapq.heappush(self._due, (time.monotonic() + self.rng.uniform(0, period), aid))

    def leave(self, aid: str) -> float:
        """The agent's token is undeclared; returns when (after the call, so that a plan
        seen later cannot precede it)."""
        with self._lock:
            self._period.pop(aid, None)
        super().leave(aid)
        got = self._payloads.pop(aid, None)
        if got is not None:
            got[0].undeclare()
        return self.lost[aid][-1]

    def _pace(self) -> None:
        """Each present agent's advertisement when it is due, then again one period on (from
        now, if the crowd fell behind: late advertisements are not made up for in a burst)."""
        while not self._stop.is_set():
            now = time.monotonic()
            due = []
            with self._lock:
                while self._due and self._due[0][0] <= now:
                    at, aid = heapq.heappop(self._due)
                    if aid in self._period:  # still present
                        due.append(aid)
                        heapq.heappush(self._due, (max(at + self._period[aid], now), aid))
                wake = self._due[0][0] if self._due else now + 0.1
            for aid in due:
                self.advertise(aid)
            self.adverts_sent += len(due)
            self._stop.wait(min(0.1, max(0.0, wake - time.monotonic())))

    def close(self) -> None:
        self._stop.set()
        self._pacer.join()
        super().close()


def session_ids(prefix: str, n: int, per_session: int = 250) -> list[str]:
    """`n` agent ids for `paced_crowd_process`, `per_session` to a session."""
    return [f"{prefix}s{i // per_session}-{i}" for i in range(n)]


def paced_crowd_process(endpoint: str, fleet: str, species: dict[str, dict[str, float]],
                        prefix: str, ids: list[str], commands, replies,
                        seed: int = 0) -> None:
    """PacedCrowds in a process of their own (multiprocessing's spawn), at most
    `per_session` agents in each Zenoh session: declaring a token, a publisher or a put on a
    new key costs time in proportion to what the session already holds (a 2,500-robot
    session took 10 s to declare its tokens).  Ids must read `<prefix>s<k>-...`: session k
    holds them, and subscribes to their assignments only (`session_ids` names them so).  Agents join
    (species in turn) and it replies ("joined", {agent: join time}); then it follows
    commands, replying to each: ("join", [ids]) → {agent: join time} (in session 0),
    ("leave", id) → the loss time, ("assigned", ids or None) → {agent: first assignment
    time}, ("sent", None) → advertisements sent so far, ("stop", None) → None."""
    count = 1 + max((int(a[len(prefix) + 1:].split("-", 1)[0]) for a in ids), default=0)
    crowds = [PacedCrowd(endpoint, fleet, species, f"{prefix}s{k}-", seed=seed * 1000 + k)
              for k in range(count)]
    names = list(species)
    joined = [0]

    def crowd_of(aid: str) -> PacedCrowd:
        return crowds[int(aid[len(prefix) + 1:].split("-", 1)[0])]

    def join(new: list[str]) -> dict[str, float]:
        for aid in new:
            crowd_of(aid).join(aid, names[joined[0] % len(names)])
            joined[0] += 1
        return {aid: crowd_of(aid).joined[aid][-1] for aid in new}

    replies.put(("joined", join(ids)))
    while True:
        cmd, arg = commands.get()
        if cmd == "join":
            replies.put((cmd, join(arg)))
        elif cmd == "leave":
            replies.put((cmd, crowd_of(arg).leave(arg)))
        elif cmd == "assigned":  # of the agents named, or of all
            got = {a: t for c in crowds for a, t in dict(c.first_assignment).items()}
            replies.put((cmd, got if arg is None else {a: got[a] for a in arg if a in got}))
        elif cmd == "sent":
            replies.put((cmd, sum(c.adverts_sent for c in crowds)))
        elif cmd == "stop":
            break
    for c in crowds:
        c.close()
    replies.put(("stop", None))
