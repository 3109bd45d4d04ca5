"""The fleet bus under load: 200 simulated agents, beside raw zenoh-python in the same run.

    .venv/bin/python benchmarks/bus.py [--agents 200] [--losses 20] [--workers 4]

Agents are FleetAgent sessions (Zenoh clients) hosted in `--workers` processes, connected to
the coordinator's embedded router over loopback TCP.  Two measurements, each beside raw Zenoh:

1. Loss → new assignments: an agent's session ends; the time until every agent whose
   assignment changed holds its new one (CLOCK_MONOTONIC is shared by the processes).  Raw
   peer: the time from a session's end to the liveliness DELETE reaching a subscriber.
2. Advertisement ingestion: every agent re-advertises as fast as it can for a few seconds;
   messages per second the coordinator decodes, validates and applies.  Raw peer: the same
   senders putting the same payloads to a subscriber that only counts them.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import socket
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TRAITS = {  # the Robotarium species
    "ground": {"coverage_m2": 2.0, "ground": 1.0, "payload_lb": 10.0, "miniature": 0.0,
               "aerial": 0.0},
    "aerial": {"coverage_m2": 2.0, "ground": 0.0, "payload_lb": 10.0, "miniature": 0.0,
               "aerial": 1.0},
    "mini_ground": {"coverage_m2": 2.0, "ground": 1.0, "payload_lb": 0.0, "miniature": 1.0,
                    "aerial": 0.0},
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def worker(port: int, ids: list[str], conn) -> None:
    """Host agents; obey commands from the benchmark over a pipe."""
    from coalition_agent import FleetAgent

    arrivals: dict[str, float] = {}
    agents = {}
    for aid in ids:
        species = aid.rsplit("-", 1)[0]
        agents[aid] = FleetAgent(
            "bench", aid, species, TRAITS[species], connect=[f"tcp/127.0.0.1:{port}"],
            advertise_every_s=0,
            on_assignment=lambda msg, aid=aid: arrivals.__setitem__(
                aid, (time.monotonic(), msg["plan"], msg["task"]))).start()
    conn.send("up")
    while True:
        cmd, arg = conn.recv()
        if cmd == "arrivals":
            conn.send(dict(arrivals))
        elif cmd == "drop":
            t = time.monotonic()
            agents.pop(arg).close()
            conn.send(t)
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


def pct(xs, p):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(p / 100 * (len(xs) - 1))))]


def start_fleet(n_agents: int, n_workers: int):
    """A coordinator (embedded router, default 50 ms debounce, no explanations of
    alternatives) and `n_agents` agents in `n_workers` processes, all registered."""
    from coalition_fleet.allocation.documents import load_json, parse_problem
    from coalition_fleet.coordinator import Coordinator, router_config
    from coalition_fleet.fleets import TaskSpec

    _, library, _, _ = parse_problem(load_json(ROOT / "examples" / "robotarium.json"))
    port = free_port()
    c = Coordinator("bench", [TaskSpec(t) for t in library.task_names], library,
                    router_config([f"tcp/127.0.0.1:{port}"]), explain_alternatives=False).start()
    species = list(TRAITS)
    ids = [f"{species[i % len(species)]}-{i}" for i in range(n_agents)]
    ctx = mp.get_context("spawn")
    pipes = []
    for w in range(n_workers):
        a, b = ctx.Pipe()
        ctx.Process(target=worker, args=(port, ids[w::n_workers], b), daemon=True).start()
        pipes.append(a)
    for a in pipes:
        assert a.recv() == "up"
    t0 = time.monotonic()
    while len(c.registry.agents) < n_agents and time.monotonic() - t0 < 60:
        time.sleep(0.05)
    time.sleep(1.0)
    return c, pipes, ids, port


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=200)
    ap.add_argument("--losses", type=int, default=20)
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--flood-s", type=float, default=3.0)
    args = ap.parse_args(argv)

    import zenoh

    c, pipes, ids, port = start_fleet(args.agents, args.workers)
    owner = {aid: w for w in range(args.workers) for aid in ids[w::args.workers]}
    print(f"{len(c.registry.agents)} agents registered; plan {c.plan.number}")

    # raw peer for 1: liveliness DELETE latency seen by a plain subscriber
    raw_s = zenoh.open(_client(port))
    deletes: dict[str, float] = {}
    raw_l = raw_s.liveliness().declare_subscriber(
        "coalition/bench/agent/*/*/alive",
        lambda smp: deletes.__setitem__(str(smp.key_expr).split("/")[4], time.monotonic())
        if smp.kind == zenoh.SampleKind.DELETE else None)
    time.sleep(0.3)

    lat, raw_lat, solve, moved_n = [], [], [], []
    for k in range(args.losses):
        before = dict(c.plan.assignments)
        n0 = c.plan.number
        victim = sorted(before)[k % len(before)]
        w = owner.pop(victim)
        pipes[w].send(("drop", victim))
        t_drop = pipes[w].recv()
        while c.plan.number == n0 or victim in c.plan.assignments:
            time.sleep(0.001)
        after = dict(c.plan.assignments)
        changed = [a for a in set(before) | set(after)
                   if before.get(a) != after.get(a) and a != victim]
        deadline = time.monotonic() + 5
        while True:
            got = {}
            for p in pipes:
                p.send(("arrivals", None))
                got.update(p.recv())
            ok = [got.get(a) for a in changed]
            if all(x is not None and x[1] >= c.plan.number - 0 and x[2] == after.get(a)
                   for a, x in zip(changed, ok)) or time.monotonic() > deadline:
                break
            time.sleep(0.002)
        t_all = max([x[0] for x in ok if x] or [time.monotonic()])
        lat.append((t_all - t_drop) * 1e3)
        solve.append(c.plan.message["solve_time_s"] * 1e3)
        moved_n.append(len(changed))
        if victim in deletes:
            raw_lat.append((deletes[victim] - t_drop) * 1e3)
        time.sleep(0.05)

    # 2: ingestion
    seen0 = c.adverts_seen
    for p in pipes:
        p.send(("flood", args.flood_s))
    sent = sum(p.recv() for p in pipes)
    time.sleep(0.5)
    ingested = (c.adverts_seen - seen0) / args.flood_s
    count = {"n": 0}
    raw_sub = c.session.declare_subscriber("bench/raw", lambda smp: count.__setitem__(
        "n", count["n"] + 1))
    time.sleep(0.3)
    for p in pipes:
        p.send(("raw", args.flood_s))
    raw_sent = sum(p.recv() for p in pipes)
    time.sleep(0.5)
    raw_rate = count["n"] / args.flood_s

    print("\nloss → every affected agent holds its new assignment (ms), "
          f"{len(lat)} losses at {args.agents} agents:")
    print(f"  coalition-fleet  p50 {statistics.median(lat):7.1f}  p95 {pct(lat, 95):7.1f}")
    print(f"  (of which solving: median {statistics.median(solve):.1f} ms; agents moved per "
          f"loss: median {statistics.median(moved_n):.0f})")
    if raw_lat:
        print(f"  raw liveliness   p50 {statistics.median(raw_lat):7.1f}  "
              f"p95 {pct(raw_lat, 95):7.1f}   (DELETE seen by a plain subscriber)")
    print("\nadvertisement ingestion (messages/s):")
    print(f"  coalition-fleet  {ingested:10.0f}  (sent {sent / args.flood_s:.0f}/s; identical "
          "repeats, as periodic re-advertising sends)")
    print(f"  raw zenoh        {raw_rate:10.0f}  (sent {raw_sent / args.flood_s:.0f}/s; a counting "
          "callback on the coordinator's own session)")
    print(f"  ours / raw       {ingested / max(raw_rate, 1e-9):.2f}×")
    # 3: the full check a changed advertisement gets (decode + JSON Schema), in-process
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
    for p in pipes:
        p.send(("stop", None))
        p.recv()
    raw_l.undeclare()
    raw_sub.undeclare()
    raw_s.close()
    c.close()
    return 0


def _client(port):
    from coalition_agent import client_config

    return client_config([f"tcp/127.0.0.1:{port}"])


if __name__ == "__main__":
    raise SystemExit(main())
