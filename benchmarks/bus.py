"""The fleet bus under load: 200 simulated agents, beside raw zenoh-python in the same run.

    .venv/bin/python benchmarks/bus.py [--agents 200] [--losses 20] [--joins N] [--workers 4]
        [--flood-s 3] [--wait-s 30] [--json OUT.json]

Agents are FleetAgent sessions (Zenoh clients) hosted in `--workers` processes, connected to
the coordinator's embedded router over loopback TCP; the coordinator runs in this process.
A watcher, a plain Zenoh subscriber (msgpack only, no checks) in a process of its own so that
it never waits for the coordinator's interpreter lock, sees plan/1 and the agents' liveliness.
CLOCK_MONOTONIC is shared by the processes, so times taken in different processes compare.
Into the converged fleet, losses and joins alternate: an assigned agent's session ends, then
a new agent (its species, a new id) joins, so that every loss and every join happens at
about `--agents` agents, not in a fleet that shrinks as the losses add up.  Measured:

1. Loss → plan: an agent's session ends (`close()` called), to the first plan/1 without it
   seen by the watcher: how soon the coordinator notices and replans.  Raw peer: the
   liveliness DELETE reaching the same watcher.
2. Loss → new assignments: the same start, to when every agent whose task changed in that
   plan holds its new one (as its `on_assignment` saw it; the plan itself when none
   changed): what a loss costs the fleet.
3. Join → assignment: a new FleetAgent started (its session opened, its token and
   advertisement put), to its first assignment/1 received: how soon a robot can work.
   Also join → the first plan/1 with it.
4. Advertisement ingestion: every agent re-advertises as fast as it can for a few seconds;
   messages per second the coordinator decodes, validates and applies.  Raw peer: the same
   senders putting the same payloads to a subscriber that only counts them.
5. A changed advertisement's full check (decode + JSON Schema), in-process.

`--json` writes every figure (`figures`, with `better`: lower or higher, or info/control for
what is not the coordinator's: the offered load and raw Zenoh, a check of the machine's
noise), the raw samples, the load and which tree was imported, for `benchmarks/trees.py`,
which runs this against two trees (COALITION_TREE, see there) and compares.
"""

from __future__ import annotations

import argparse
import functools
import json
import multiprocessing as mp
import socket
import statistics
import threading
import time
from pathlib import Path

from trees import check, describe, imported, uptime, use_tree

ROOT = Path(__file__).resolve().parents[1]
TREE = use_tree(ROOT)  # COALITION_TREE, first on the path: this process and its children

TRAITS = {  # the Robotarium species
    "ground": {"coverage_m2": 2.0, "ground": 1.0, "payload_lb": 10.0, "miniature": 0.0,
               "aerial": 0.0},
    "aerial": {"coverage_m2": 2.0, "ground": 0.0, "payload_lb": 10.0, "miniature": 0.0,
               "aerial": 1.0},
    "mini_ground": {"coverage_m2": 2.0, "ground": 1.0, "payload_lb": 0.0, "miniature": 1.0,
                    "aerial": 0.0},
}
GAP_S = 0.1  # between a settled fleet and the next loss or join: past the 50 ms debounce


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def worker(port: int, ids: list[str], conn) -> None:
    """Host agents; obey commands from the benchmark over a pipe."""
    from coalition_agent import FleetAgent

    arrivals: dict[str, tuple[float, int, str | None]] = {}  # latest: at, plan, task
    first: dict[str, float] = {}  # when each agent's first assignment arrived
    got_first: dict[str, threading.Event] = {}
    agents = {}

    def heard(aid: str, msg: dict) -> None:
        at = time.monotonic()
        arrivals[aid] = (at, msg["plan"], msg["task"])
        if aid not in first:
            first[aid] = at
            got_first[aid].set()

    def start(aid: str) -> None:
        got_first[aid] = threading.Event()
        species = aid.rsplit("-", 1)[0]
        agents[aid] = FleetAgent(
            "bench", aid, species, TRAITS[species], connect=[f"tcp/127.0.0.1:{port}"],
            advertise_every_s=0, on_assignment=lambda msg, aid=aid: heard(aid, msg)).start()

    for aid in ids:
        start(aid)
    conn.send(("up", imported()))
    while True:
        cmd, arg = conn.recv()
        if cmd == "arrivals":  # of the agents named, or all
            conn.send({a: arrivals[a] for a in (arrivals if arg is None else arg)
                       if a in arrivals})
        elif cmd == "drop":
            t = time.monotonic()
            agents.pop(arg).close()
            conn.send(t)
        elif cmd == "join":  # a new agent; answers once its first assignment came, or not
            aid, wait_s = arg
            t = time.monotonic()
            start(aid)
            got_first[aid].wait(wait_s)
            conn.send((t, first.get(aid)))
        elif cmd == "flood":  # re-advertise as fast as possible for arg seconds
            import msgpack
            import zenoh
            from coalition_agent import Keys, client_config
            s = zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
            keys = Keys("bench")
            # each agent's own advertisement, repeated on its key, as the agent itself would
            pubs = [(s.declare_publisher(keys.agent(a.id, "advertisement"),
                                         congestion_control=zenoh.CongestionControl.BLOCK),
                     msgpack.packb(a.advertisement(), use_bin_type=True))
                    for a in agents.values()]
            n, t_end = 0, time.monotonic() + arg
            while time.monotonic() < t_end:
                for pub, payload in pubs:
                    pub.put(payload)
                    n += 1
            s.close()
            conn.send(n)
        elif cmd == "raw":  # the same payloads, put on a key only a counter listens to
            import msgpack
            import zenoh
            from coalition_agent import client_config
            s = zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
            pub = s.declare_publisher("bench/raw", congestion_control=zenoh.CongestionControl.BLOCK)
            payload = msgpack.packb({"schema": "advertisement/1", "id": ids[0],
                                     "species": "ground", "traits": TRAITS["ground"]})
            n, t_end = 0, time.monotonic() + arg
            while time.monotonic() < t_end:
                for _ in agents:
                    pub.put(payload)
                    n += 1
            s.close()
            conn.send(n)
        elif cmd == "stop":
            for a in agents.values():
                a.close()
            conn.send("bye")
            return


def watch(port: int, conn) -> None:
    """The watcher, a process of its own (so that what it times is the bus, not its turn at
    the coordinator's interpreter lock): a plain subscriber to plan/1 and to the agents'
    liveliness, a client of the coordinator's router.  It keeps when each plan arrived, its
    number, who was in it (assigned or idle) and its assignments, and when each token's
    DELETE arrived; msgpack only, no schema checks, so that it keeps up.  Answers `Watcher`'s
    questions over a pipe."""
    import msgpack
    import zenoh
    from coalition_agent import Keys, client_config

    session = zenoh.open(client_config([f"tcp/127.0.0.1:{port}"]))
    plans: list[tuple[float, int, frozenset[str], dict[str, str], float]] = []
    deletes: dict[str, float] = {}
    cv = threading.Condition()

    def on_plan(sample) -> None:
        at = time.monotonic()
        msg = msgpack.unpackb(sample.payload.to_bytes())
        with cv:
            plans.append((at, msg["plan"], frozenset(msg["assignments"]) | frozenset(msg["idle"]),
                          dict(msg["assignments"]), float(msg.get("solve_time_s") or 0.0)))
            cv.notify_all()

    def on_token(sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            deletes[str(sample.key_expr).split("/")[4]] = time.monotonic()

    def first(since: int, aid: str, present: bool):
        return next((p for p in plans[since:] if (aid in p[2]) == present), None)

    keys = Keys("bench")
    subs = [session.declare_subscriber(keys.plan, on_plan),
            session.liveliness().declare_subscriber(keys.agents("alive"), on_token)]
    conn.send(("up", imported()))
    while True:
        cmd, arg = conn.recv()
        if cmd == "first":  # the first plan from index `since` on with (or without) `aid`
            since, aid, present, timeout = arg
            with cv:  # wait_for returns the predicate's last value: the plan, or None
                conn.send(cv.wait_for(functools.partial(first, since, aid, present), timeout))
        elif cmd == "seen":
            with cv:
                conn.send(len(plans))
        elif cmd == "latest":
            with cv:
                conn.send(plans[-1] if plans else None)
        elif cmd == "tasks":  # each (plan, agent)'s task in that plan; None if idle or unseen
            with cv:
                by_number = {p[1]: p[3] for p in plans}
                conn.send([by_number.get(n, {}).get(a) for n, a in arg])
        elif cmd == "delete":
            conn.send(deletes.get(arg))
        elif cmd == "stop":
            for sub in subs:
                sub.undeclare()
            session.close()
            conn.send("bye")
            return


class Watcher:
    """The watcher process (`watch`), and its answers; a plan is (arrived at, number, who
    is in it, assignments, solve time in seconds)."""

    def __init__(self, port: int) -> None:
        self.pipe, theirs = mp.get_context("spawn").Pipe()
        mp.get_context("spawn").Process(target=watch, args=(port, theirs), daemon=True).start()
        theirs.close()  # a watcher that dies is an EOFError here, not a hang
        up, self.files = self.pipe.recv()

    def ask(self, cmd: str, arg=None):
        self.pipe.send((cmd, arg))
        return self.pipe.recv()

    def latest(self):
        return self.ask("latest")

    def seen(self) -> int:
        return self.ask("seen")

    def first(self, since: int, aid: str, present: bool, timeout: float):
        """The first plan from index `since` on that has `aid` (or not: present=False),
        waiting up to `timeout` seconds for it; None if none came."""
        return self.ask("first", (since, aid, present, timeout))

    def tasks(self, pairs: list[tuple[int, str]]) -> list[str | None]:
        return self.ask("tasks", pairs)

    def deleted(self, aid: str) -> float | None:
        """When `aid`'s token's DELETE arrived."""
        return self.ask("delete", aid)

    def close(self) -> None:
        self.ask("stop")


def pct(xs, p):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(p / 100 * (len(xs) - 1))))] if xs else float("nan")


def med(xs):
    return statistics.median(xs) if xs else float("nan")


class Fleet:
    """A coordinator (embedded router, default 50 ms debounce, no explanations of
    alternatives), the watcher, and agents in worker processes; who lives where."""

    def __init__(self, n_agents: int, n_workers: int) -> None:
        from coalition_fleet.allocation.documents import load_json, parse_problem
        from coalition_fleet.coordinator import Coordinator, router_config
        from coalition_fleet.fleets import TaskSpec

        _, library, _, _ = parse_problem(load_json(ROOT / "examples" / "robotarium.json"))
        self.port = free_port()
        self.t0 = time.monotonic()
        config = router_config([f"tcp/127.0.0.1:{self.port}"])
        # a Zenoh router admits 1,000 sessions by default (transport/unicast/max_sessions):
        # room for every agent, the joins, the watcher, and the floods' sessions
        config.insert_json5("transport/unicast/max_sessions", str(2 * n_agents + 1000))
        self.c = Coordinator("bench", [TaskSpec(t) for t in library.task_names], library,
                             config, explain_alternatives=False).start()
        self.watcher = Watcher(self.port)  # up before any agent: it sees every plan
        species = list(TRAITS)
        self.ids = [f"{species[i % len(species)]}-{i}" for i in range(n_agents)]
        self.next_id = n_agents
        ctx = mp.get_context("spawn")
        self.pipes = []
        for w in range(n_workers):
            a, b = ctx.Pipe()
            ctx.Process(target=worker, args=(self.port, self.ids[w::n_workers], b),
                        daemon=True).start()
            b.close()  # the child's end: a worker that dies is an EOFError here, not a hang
            self.pipes.append(a)
        self.imports = {"main": imported()}
        check(self.imports["main"], TREE, "main process")
        check(self.watcher.files, TREE, "watcher")
        self.imports["watcher"] = self.watcher.files
        for w, a in enumerate(self.pipes):
            up, files = a.recv()
            check(files, TREE, f"worker {w}")
            self.imports[f"worker {w}"] = files
        self.owner = {aid: w for w in range(n_workers) for aid in self.ids[w::n_workers]}

    def ask(self, w: int, cmd: str, arg=None):
        self.pipes[w].send((cmd, arg))
        return self.pipes[w].recv()

    def arrivals(self, ids: list[str] | None = None) -> dict:
        """Each agent's latest assignment (at, plan, task), from the workers hosting them."""
        got: dict = {}
        for w in range(len(self.pipes)):
            mine = None if ids is None else [a for a in ids if self.owner.get(a) == w]
            if mine is None or mine:
                got.update(self.ask(w, "arrivals", mine))
        return got

    def settled(self, timeout: float) -> bool:
        """Wait until every agent holds its task in the latest plan seen, the plan has them
        all, and it is the coordinator's current plan: the fleet at rest, before the next
        loss or join (polled: nothing signals rest)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            plan = self.watcher.latest()
            if plan is not None and plan[2] == set(self.owner) \
                    and plan[1] == self.c.plan.number:
                got = self.arrivals()
                if all(a in got and got[a][1] <= plan[1] and got[a][2] == plan[3].get(a)
                       for a in self.owner):
                    return True
            time.sleep(0.01)
        return False

    def close(self) -> None:
        for p in self.pipes:
            p.send(("stop", None))
            p.recv()
        self.watcher.close()
        self.c.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=200)
    ap.add_argument("--losses", type=int, default=20)
    ap.add_argument("--joins", type=int, help="agents joining, one after each loss "
                    "(default: as many as --losses)")
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--flood-s", type=float, default=3.0)
    ap.add_argument("--wait-s", type=float, default=30.0,
                    help="for a plan, an assignment, or the fleet to settle")
    ap.add_argument("--json", metavar="OUT.json", help="every figure and sample (module doc)")
    args = ap.parse_args(argv)
    joins = args.losses if args.joins is None else args.joins
    load = {"before": uptime()}
    print(f"load before: {load['before']}", flush=True)

    f = Fleet(args.agents, args.workers)
    c, watcher = f.c, f.watcher
    t_up = time.monotonic()
    while len(c.registry.agents) < args.agents and time.monotonic() - t_up < 60:
        time.sleep(0.05)
    if not f.settled(max(60.0, args.wait_s)):
        print(f"the fleet did not settle: {len(c.registry.agents)} registered, plan "
              f"{c.plan.number}", flush=True)
        f.close()
        return 1
    converged_s = time.monotonic() - f.t0
    print(f"{len(c.registry.agents)} agents registered; plan {c.plan.number}; converged "
          f"{converged_s:.1f} s after the coordinator started", flush=True)

    s = {k: [] for k in ("loss_plan_ms", "loss_assigned_ms", "raw_liveliness_ms", "solve_ms",
                         "moved", "join_assignment_ms", "join_plan_ms")}
    missed = {"loss_plan": 0, "loss_assigned": 0, "join": 0, "settle": 0}
    for k in range(max(args.losses, joins)):
        victim_species = None
        if k < args.losses:
            _, n0, _, before, _ = watcher.latest()
            victim = sorted(before)[k % len(before)] if before else sorted(f.owner)[0]
            victim_species = victim.rsplit("-", 1)[0]
            since = watcher.seen()
            t_drop = f.ask(f.owner.pop(victim), "drop", victim)
            plan = watcher.first(since, victim, False, args.wait_s)
            if plan is None:
                missed["loss_plan"] += 1
                print(f"  no plan without {victim} within {args.wait_s:g} s", flush=True)
            else:
                t_plan, n, _, after, solve_s = plan
                s["loss_plan_ms"].append((t_plan - t_drop) * 1e3)
                s["solve_ms"].append(solve_s * 1e3)
                changed = [a for a in set(before) | set(after)
                           if before.get(a) != after.get(a) and a != victim and a in f.owner]
                s["moved"].append(len(changed))
                deadline = time.monotonic() + args.wait_s
                while True:  # every changed agent holds an assignment of plan n or later
                    got = f.arrivals(changed)
                    held = [got.get(a, (0, -1, None)) for a in changed]
                    if all(x[1] >= n for x in held) and [x[2] for x in held] == watcher.tasks(
                            [(x[1], a) for a, x in zip(changed, held)]):
                        s["loss_assigned_ms"].append(
                            (max([got[a][0] for a in changed] or [t_plan]) - t_drop) * 1e3)
                        break
                    if time.monotonic() > deadline:
                        missed["loss_assigned"] += 1
                        break
                    time.sleep(0.002)
            t_delete = watcher.deleted(victim)
            if t_delete is not None:
                s["raw_liveliness_ms"].append((t_delete - t_drop) * 1e3)
            if not f.settled(args.wait_s):
                missed["settle"] += 1
            time.sleep(GAP_S)
        if k < joins:
            species = victim_species or list(TRAITS)[k % len(TRAITS)]
            aid, f.next_id = f"{species}-{f.next_id}", f.next_id + 1
            w = k % len(f.pipes)
            since = watcher.seen()
            t_start, t_first = f.ask(w, "join", (aid, args.wait_s))
            f.owner[aid] = w
            if t_first is None:
                missed["join"] += 1
                print(f"  {aid} got no assignment within {args.wait_s:g} s", flush=True)
            else:
                s["join_assignment_ms"].append((t_first - t_start) * 1e3)
                plan = watcher.first(since, aid, True, args.wait_s)
                if plan is not None:
                    s["join_plan_ms"].append((plan[0] - t_start) * 1e3)
            if not f.settled(args.wait_s):
                missed["settle"] += 1
            time.sleep(GAP_S)

    # ingestion
    seen0 = c.adverts_seen
    for p in f.pipes:
        p.send(("flood", args.flood_s))
    sent = sum(p.recv() for p in f.pipes)
    time.sleep(0.5)
    ingested = (c.adverts_seen - seen0) / args.flood_s
    count = {"n": 0}
    raw_sub = c.session.declare_subscriber("bench/raw", lambda smp: count.__setitem__(
        "n", count["n"] + 1))
    time.sleep(0.3)
    for p in f.pipes:
        p.send(("raw", args.flood_s))
    raw_sent = sum(p.recv() for p in f.pipes)
    time.sleep(0.5)
    raw_rate = count["n"] / args.flood_s

    n_agents = args.agents
    print(f"\nloss → the first plan/1 without the agent (ms), {len(s['loss_plan_ms'])} losses "
          f"at {n_agents} agents:")
    print(f"  coalition-fleet  p50 {med(s['loss_plan_ms']):7.1f}  "
          f"p95 {pct(s['loss_plan_ms'], 95):7.1f}")
    if s["raw_liveliness_ms"]:
        print(f"  raw liveliness   p50 {med(s['raw_liveliness_ms']):7.1f}  "
              f"p95 {pct(s['raw_liveliness_ms'], 95):7.1f}   (DELETE seen by a plain subscriber)")
    print("loss → every affected agent holds its new assignment (ms):")
    print(f"  coalition-fleet  p50 {med(s['loss_assigned_ms']):7.1f}  "
          f"p95 {pct(s['loss_assigned_ms'], 95):7.1f}")
    print(f"  (of which solving: median {med(s['solve_ms']):.1f} ms; agents moved per "
          f"loss: median {med(s['moved']):.0f})")
    print(f"\njoin → its first assignment/1 (ms), {len(s['join_assignment_ms'])} joins at "
          f"{n_agents - 1} agents:")
    print(f"  coalition-fleet  p50 {med(s['join_assignment_ms']):7.1f}  "
          f"p95 {pct(s['join_assignment_ms'], 95):7.1f}")
    print(f"  (join → the first plan/1 with it: p50 {med(s['join_plan_ms']):.1f}, "
          f"p95 {pct(s['join_plan_ms'], 95):.1f})")
    if any(missed.values()):
        print(f"  missed: {missed}")
    print("\nadvertisement ingestion (messages/s):")
    print(f"  coalition-fleet  {ingested:10.0f}  (sent {sent / args.flood_s:.0f}/s; identical "
          "repeats, as periodic re-advertising sends)")
    print(f"  raw zenoh        {raw_rate:10.0f}  (sent {raw_sent / args.flood_s:.0f}/s; a counting "
          "callback on the coordinator's own session)")
    print(f"  ours / raw       {ingested / max(raw_rate, 1e-9):.2f}×")
    # the full check a changed advertisement gets (decode + JSON Schema), in-process
    import msgpack

    from coalition_fleet.protocol import decode
    payloads = [msgpack.packb({"schema": "advertisement/1", "id": f"ground-{i}",
                               "species": "ground",
                               "traits": {**TRAITS["ground"], "payload_lb": float(i)}})
                for i in range(2000)]
    t = time.perf_counter()
    for b in payloads:
        decode(b, "advertisement/1")
    full = (time.perf_counter() - t) / len(payloads) * 1e6
    t = time.perf_counter()
    for b in payloads:
        msgpack.unpackb(b)
    bare = (time.perf_counter() - t) / len(payloads) * 1e6
    print(f"\na changed advertisement's full check: {full:.1f} µs (msgpack alone {bare:.1f} µs; "
          f"a raw Zenoh delivery here costs {1e6 / max(raw_rate, 1e-9):.1f} µs)")
    raw_sub.undeclare()
    rejected = dict(c.rejections.counts)  # by reason: none expected from this benchmark
    if rejected:
        print(f"the coordinator rejected: {rejected}")
    f.close()
    load["after"] = uptime()
    print(f"load after: {load['after']}")
    if args.json:
        figures, better = {}, {}

        def put(name: str, value: float, how: str) -> None:  # NaN (no samples): null
            figures[name], better[name] = value if value == value else None, how

        for key in ("loss_plan", "loss_assigned", "join_assignment", "join_plan"):
            put(f"{key}_p50_ms", med(s[f"{key}_ms"]), "lower")
            put(f"{key}_p95_ms", pct(s[f"{key}_ms"], 95), "lower")
        put("solve_p50_ms", med(s["solve_ms"]), "lower")
        put("moved_p50", med(s["moved"]), "info")
        put("missed", sum(missed.values()), "lower")
        put("raw_liveliness_p50_ms", med(s["raw_liveliness_ms"]), "control")
        put("raw_liveliness_p95_ms", pct(s["raw_liveliness_ms"], 95), "control")
        put("ingest_per_s", ingested, "higher")
        put("ingest_sent_per_s", sent / args.flood_s, "info")
        put("raw_ingest_per_s", raw_rate, "control")
        put("ingest_over_raw", ingested / max(raw_rate, 1e-9), "higher")
        put("check_us", full, "lower")
        put("msgpack_us", bare, "control")
        put("converged_s", converged_s, "info")
        put("rejected", sum(rejected.values()), "info")
        Path(args.json).write_text(json.dumps({
            "benchmark": "bus.py", "args": vars(args), "tree": describe(TREE),
            "imports": f.imports, "load": load, "figures": figures, "better": better,
            "samples": s, "missed": missed,
            "rejected": rejected}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
