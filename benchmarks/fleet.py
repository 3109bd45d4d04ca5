"""Ten thousand robots: the coordinator against 1,000, 3,000 and 10,000 simulated robots.

    .venv/bin/python benchmarks/fleet.py [--sizes 1000 3000 10000] [--routers 2]
        [--per-process 2500] [--steady-s 20] [--joins 20] [--losses 20] [--json OUT.json]
        [--png OUT.png] [--py-spy DIR]

The network is a mesh of Zenoh routers: `--routers` plain `coalition-fleet router`
processes connected to each other.  The coordinator (`coalition-fleet coordinator`, its own
process, so that what is measured is the coordinator alone) is a client of the first
(`--coordinator client`, the default), or an embedded router connected to all of them
(`--coordinator router`; at 3,000 robots a token then took 48 s to reach it: see
docs/reliability.md).  Robots are lightweight: many per process
(`tests/support/crowd.py`, `paced_crowd_process`: one liveliness token and advertisement
per robot id in one Zenoh client session), the processes spread over the plain routers, each
robot re-advertising every 1-5 s (its own period, random phase).  The tasks and strategies
are the Robotarium mission's: 3 tasks that need about a dozen robots, so a plan is cheap to
solve and what grows with the fleet is membership, the plan message and the fan-out.

A fleet of size n starts as n − `--joins` robots joining at once; the joins, one at a time,
bring it to n (the coordinator admits at most 10,000).  Per fleet size it reports:
- the coordinator's CPU (process CPU seconds per wall second, from /proc/<pid>/stat) and RSS
  (/proc/<pid>/status), while the fleet only advertises ("steady") and while robots join
  and leave ("churn");
- join to assignment: a robot's advertisement and token put, to its first assignment/1
  received by its crowd (robots joining a converged fleet one at a time); and the first
  convergence of the whole fleet joining at once;
- loss to plan: a robot's token undeclared, to the first plan/1 without it seen by a raw
  subscriber (at one of the plain routers);
- assignment fan-out: plan/1 seen, to the last of that plan's assignment/1 messages seen by
  the same raw subscriber.
CLOCK_MONOTONIC is shared by the processes, so times taken in different processes compare.

COALITION_TREE=/path/to/tree runs it against another source tree (benchmarks/trees.py runs
two and compares): that tree's coalition_fleet and coalition_agent are imported here, in the
crowds and in the router and coordinator processes, each of which says where it imported
from and is checked; the harness (tests/support/crowd.py) stays this tree's.  `--json` has
`figures` (`name@robots`) and `better` for the driver, beside the rows.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import queue
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from trees import check, describe, imported, use_tree

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]  # the harness (tests/support) is this tree's
TREE = use_tree(ROOT)  # COALITION_TREE, first on the path: the code under test

import msgpack  # noqa: E402
import zenoh  # noqa: E402
from coalition_agent import client_config  # noqa: E402
from support.crowd import paced_crowd_process, session_ids  # noqa: E402

from coalition_fleet.allocation.documents import library_document, load_json, parse_problem  # noqa: E402,I001
from coalition_fleet.fleets import read_fleet  # noqa: E402
from coalition_fleet.protocol import Keys  # noqa: E402

FLEET_NAME = "scale"
FLEET = read_fleet(ROOT / "agents" / "fleets" / "robotarium.toml")
SPECIES = {sp.name: sp.traits for sp in FLEET.species}
_, LIBRARY, _, _ = parse_problem(load_json(ROOT / "examples" / "robotarium.json"))
TICK = os.sysconf("SC_CLK_TCK")
# `python -m coalition_fleet.cli`, saying first where it imported from (fleet.py checks it)
CLI = [sys.executable, "-c",
       "import json, runpy, coalition_agent, coalition_fleet; "
       "print('imports:', json.dumps({'coalition_fleet': coalition_fleet.__file__, "
       "'coalition_agent': coalition_agent.__file__}), flush=True); "
       "runpy.run_module('coalition_fleet.cli', run_name='__main__', alter_sys=True)"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (/proc/<pid>/stat, all its threads)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def listening(port: int, timeout: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return True
        except OSError:
            time.sleep(0.05)
    return False


def wait(pred, timeout: float, step: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() >= deadline:
            return False
        time.sleep(step)
    return True


def pct(xs: list[float], q: float) -> float:
    """The q-quantile (nearest rank) of xs; NaN for none."""
    if not xs:
        return math.nan
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]


class RawWatcher:
    """A plain Zenoh subscriber to the plan and to every assignment: when each plan arrived,
    which of the robots to be lost it still had, the whole team's size; when each plan's
    assignments arrived.  Decoded with msgpack only, no schema checks, so that it keeps up."""

    def __init__(self, endpoint: str, tracked: set[str]) -> None:
        self.session = zenoh.open(client_config([endpoint]))
        self.tracked = tracked
        self.plans: list[tuple[float, int, frozenset[str], int]] = []  # at, n, tracked, size
        self.assigned: dict[int, list] = {}  # plan → [count, first at, last at]
        self.heard: set[str] = set()  # robots whose assignment it heard (a run's diagnosis)
        self.last_plan: dict = {}
        self._lock = threading.Lock()
        k = Keys(FLEET_NAME)
        self._subs = [self.session.declare_subscriber(k.plan, self._on_plan),
                      self.session.declare_subscriber(k.agents("assignment"), self._on_one)]

    def _on_plan(self, sample) -> None:
        at = time.monotonic()
        msg = msgpack.unpackb(sample.payload.to_bytes())
        present = set(msg["assignments"]) | set(msg["idle"])
        with self._lock:
            self.last_plan = msg
            self.plans.append((at, msg["plan"], frozenset(self.tracked & present),
                               sum(msg.get("team", {}).values())))

    def _on_one(self, sample) -> None:
        at = time.monotonic()
        msg = msgpack.unpackb(sample.payload.to_bytes())
        n = msg["plan"]
        with self._lock:
            self.heard.add(msg["agent"])
            got = self.assigned.setdefault(n, [0, at, at])
            got[0] += 1
            got[2] = at

    def first_without(self, aid: str, after: float) -> float | None:
        """When the first plan that arrived after `after` and left `aid` out arrived."""
        with self._lock:
            return next((at for at, _, has, _ in self.plans if at > after and aid not in has),
                        None)

    def plan_of_size(self, size: int) -> bool:
        with self._lock:
            return bool(self.plans) and self.plans[-1][3] == size

    def fanout(self, since: float) -> list[tuple[int, int, float]]:
        """(plan, assignments seen, plan seen → last assignment seen) for the plans seen
        since `since` that carried assignments."""
        with self._lock:
            return [(n, self.assigned[n][0], self.assigned[n][2] - at)
                    for at, n, _, _ in self.plans if at >= since and n in self.assigned]

    def close(self) -> None:
        self.session.close()


class Crowds:
    """Processes of paced crowds, each a Zenoh client of one of the routers, in turn."""

    def __init__(self, routers: list[str], n: int, per_process: int,
                 per_session: int) -> None:
        self.ctx = mp.get_context("spawn")
        count = max(len(routers), math.ceil(n / per_process))
        self.ids = [session_ids(f"c{p}", len(range(p, n, count)), per_session)
                    for p in range(count)]
        self.pipes = []
        self.procs = []
        for p in range(count):
            commands, replies = self.ctx.Queue(), self.ctx.Queue()
            proc = self.ctx.Process(target=crowd, daemon=True, args=(
                routers[p % len(routers)], FLEET_NAME, SPECIES, f"c{p}", self.ids[p],
                commands, replies, p))
            self.pipes.append((commands, replies))
            self.procs.append(proc)

    def start(self) -> dict[str, float]:
        """All robots join at once; returns when each joined."""
        for proc in self.procs:
            proc.start()
        joined: dict[str, float] = {}
        for proc, (_, replies) in zip(self.procs, self.pipes):
            while True:
                try:
                    kind, got = replies.get(timeout=1)
                    break
                except queue.Empty:
                    if not proc.is_alive():
                        raise RuntimeError(f"a crowd exited ({proc.exitcode})") from None
            joined.update(got)
        return joined

    def ask(self, p: int, cmd: str, arg=None):
        commands, replies = self.pipes[p]
        commands.put((cmd, arg))
        kind, got = replies.get(timeout=120)
        assert kind == cmd, (kind, cmd)
        return got

    def assigned(self, ids: list[str] | None = None) -> dict[str, float]:
        out: dict[str, float] = {}
        for p in range(len(self.procs)):
            out.update(self.ask(p, "assigned", ids))
        return out

    def crowd_of(self, aid: str) -> int:
        return int(aid.split("s", 1)[0][1:])

    def close(self) -> None:
        for p, proc in enumerate(self.procs):
            if proc.is_alive():
                try:
                    self.ask(p, "stop")
                except Exception:  # a crowd that no longer answers is killed below
                    pass
            proc.join(timeout=20)
            if proc.is_alive():
                proc.kill()


def start(cmd: list[str], log: Path) -> subprocess.Popen:
    """A subprocess logging to `log`, importing the tree under test: use_tree() put it
    first on PYTHONPATH, and it is the working directory (first on the path of `-c`)."""
    return subprocess.Popen(cmd, stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            env=dict(os.environ), cwd=TREE)


def started(log: Path, who: str, imports: dict) -> None:
    """Check that a process `start`ed with CLI imported the tree under test (its log's first
    line, written before anything else it does); note it in `imports`."""
    assert wait(lambda: log.read_text().startswith("imports:"), 60, 0.05), f"{who}: no imports"
    files = json.loads(log.read_text().split("\n", 1)[0].split(" ", 1)[1])
    check(files, TREE, who)
    imports[who] = files


def crowd(*args) -> None:
    """`paced_crowd_process`, in a process that first says (and checks) where it imported
    from: a crowd that imported another tree exits, and `Crowds.start` says so."""
    check(imported(), TREE, f"crowd {args[-1]}")
    paced_crowd_process(*args)


def run_size(n: int, args, files: Path) -> dict:
    """One fleet size, from routers up to everything stopped; its figures."""
    cli = CLI
    procs: list[subprocess.Popen] = []
    ports = [free_port() for _ in range(args.routers)]
    routers = [f"tcp/127.0.0.1:{p}" for p in ports]
    crowds = watcher = spy = None
    out: dict = {"robots": n, "imports": {}}
    try:
        for i, port in enumerate(ports):  # each router connects to those before it: a mesh
            procs.append(start(cli + ["router", "--listen", routers[i]]
                               + sum((["--connect", r] for r in routers[:i]), []),
                               files / f"router{i}-{n}.log"))
            assert listening(port), f"router {i} did not start"
            started(files / f"router{i}-{n}.log", f"router {i}", out["imports"])
        cport = free_port()
        where = ["--listen", f"tcp/127.0.0.1:{cport}"] + sum((["--connect", r]
                                                               for r in routers), [])
        if args.coordinator == "client":  # a client of the first router
            (files / "client.json5").write_text(json.dumps({
                "mode": "client", "connect": {"endpoints": routers[:1]},
                "scouting": {"multicast": {"enabled": False}}}))
            where = ["--zenoh-config", str(files / "client.json5")]
        log = files / f"coordinator-{n}.log"
        coord = start(cli + ["coordinator", "--fleet", FLEET_NAME,
                             "--tasks", str(files / "tasks.toml"),
                             "--strategies", str(files / "strategies.json"),
                             "--species", str(ROOT / "agents" / "fleets" / "robotarium.toml")]
                      + where, log)
        procs.append(coord)
        assert wait(lambda: "coordinator for fleet" in log.read_text(), 60, 0.1), \
            "the coordinator did not start"
        started(log, "coordinator", out["imports"])
        rss0 = rss_mib(coord.pid)
        # the fleet reaches n with the joins below: the coordinator admits at most
        # MAX_AGENTS (10,000), so a bulk of n and n + joins would have refused every join
        bulk = n - args.joins
        crowds = Crowds(routers, bulk, args.per_process, args.per_session)
        rng = random.Random(n)
        everyone = [a for ids in crowds.ids for a in ids]
        to_lose = rng.sample(everyone, args.losses)
        watcher = RawWatcher(routers[-1], set(to_lose))
        time.sleep(1.0)  # the watcher's subscriptions reach the routers (not measured)
        t0 = time.monotonic()
        joined = crowds.start()
        ok = wait(lambda: watcher.plan_of_size(bulk), args.timeout, 0.2)
        got: dict[str, float] = {}
        ok = ok and wait(lambda: len(got.update(crowds.assigned()) or got) == bulk,
                         args.timeout, 1.0)
        out["converged"] = ok
        if not ok:
            print(f"  {n}: did not converge ({len(got)} assigned)", flush=True)
            plan = watcher.last_plan
            for aid in sorted(set(everyone) - set(got))[:10]:
                print(f"    {aid} (crowd {crowds.crowd_of(aid)}): in the last plan "
                      f"{aid in plan.get('assignments', {}) or aid in plan.get('idle', [])}, "
                      f"an assignment heard at router {args.routers - 1} "
                      f"{aid in watcher.heard}", flush=True)
            return out
        first = [got[a] - joined[a] for a in everyone]
        out["bulk_join_s"] = {"p50": pct(first, 0.5), "p95": pct(first, 0.95),
                              "all": max(got.values()) - t0}
        initial = watcher.fanout(0)
        out["initial_fanout"] = max(initial, key=lambda x: x[1]) if initial else None
        time.sleep(2.0)  # the convergence's tail (explanations) out of the steady window
        if args.py_spy:
            spy = subprocess.Popen(
                [str(Path(sys.executable).parent / "py-spy"), "record", "-p", str(coord.pid),
                 "-f", "raw", "-r", "50", "-o", str(Path(args.py_spy) / f"coordinator-{n}.txt")],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # steady: the fleet only advertises
        sent0 = sum(crowds.ask(p, "sent") for p in range(len(crowds.procs)))
        c0, w0 = cpu_s(coord.pid), time.monotonic()
        time.sleep(args.steady_s)
        c1, w1 = cpu_s(coord.pid), time.monotonic()
        sent1 = sum(crowds.ask(p, "sent") for p in range(len(crowds.procs)))
        out["steady_cpu"] = (c1 - c0) / (w1 - w0)
        out["adverts_per_s"] = (sent1 - sent0) / (w1 - w0)
        out["rss_mib"] = rss_mib(coord.pid)
        out["rss_added_mib"] = out["rss_mib"] - rss0
        # churn: robots join one at a time, then robots leave one at a time
        churn0 = time.monotonic()
        c0 = cpu_s(coord.pid)
        joins = []
        missed = {"join": [0] * args.routers, "loss": [0] * args.routers}  # by router
        out["missed"] = missed
        for i in range(args.joins):
            p = i % len(crowds.procs)
            aid = f"c{p}s0-new{i}"
            at = crowds.ask(p, "join", [aid])[aid]
            if not wait(lambda p=p, aid=aid: aid in crowds.ask(p, "assigned", [aid]),
                        args.wait_s, 0.01):
                print(f"  {n}: {aid} (router {p % args.routers}) got no assignment within "
                      f"{args.wait_s:g} s", flush=True)
                missed["join"][p % args.routers] += 1
                continue
            joins.append(crowds.ask(p, "assigned", [aid])[aid] - at)
            time.sleep(rng.uniform(0.2, 0.7))  # not in step with the coordinator's plans
        losses = []
        for aid in to_lose:
            at = crowds.ask(crowds.crowd_of(aid), "leave", aid)
            if not wait(lambda aid=aid, at=at: watcher.first_without(aid, at) is not None,
                        args.wait_s, 0.005):
                router = crowds.crowd_of(aid) % args.routers
                print(f"  {n}: no plan left {aid} (router {router}) out within "
                      f"{args.wait_s:g} s", flush=True)
                missed["loss"][router] += 1
                continue
            losses.append(watcher.first_without(aid, at) - at)
            time.sleep(rng.uniform(0.2, 0.7))
        time.sleep(1.0)  # the last plan's assignments
        out["churn_cpu"] = (cpu_s(coord.pid) - c0) / (time.monotonic() - churn0)
        out["rss_after_churn_mib"] = rss_mib(coord.pid)
        out["join_s"] = joins
        out["loss_s"] = losses
        out["fanout"] = watcher.fanout(churn0)
        return out
    finally:
        if spy is not None:
            spy.send_signal(signal.SIGINT)
            spy.wait(timeout=60)
        if crowds is not None:
            crowds.close()
        if watcher is not None:
            watcher.close()
        for proc in reversed(procs):
            proc.send_signal(signal.SIGINT)
        for proc in reversed(procs):
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()


def summary(r: dict) -> dict:
    """The figures of one size as the table gives them (seconds → ms)."""
    if not r.get("converged"):
        return {"robots": r["robots"], "converged": False}
    fan = [x[2] for x in r["fanout"]]
    return {
        "robots": r["robots"], "converged": True,
        "adverts_per_s": round(r["adverts_per_s"]),
        "steady_cpu": round(r["steady_cpu"], 3), "churn_cpu": round(r["churn_cpu"], 3),
        "rss_mib": round(r["rss_mib"], 1), "rss_added_mib": round(r["rss_added_mib"], 1),
        "bulk_join_p50_ms": round(1000 * r["bulk_join_s"]["p50"]),
        "bulk_join_p95_ms": round(1000 * r["bulk_join_s"]["p95"]),
        "bulk_all_assigned_s": round(r["bulk_join_s"]["all"], 2),
        "initial_fanout": r["initial_fanout"] and
        [r["initial_fanout"][1], round(1000 * r["initial_fanout"][2])],
        "join_p50_ms": round(1000 * pct(r["join_s"], 0.5), 1),
        "join_p95_ms": round(1000 * pct(r["join_s"], 0.95), 1),
        "loss_p50_ms": round(1000 * pct(r["loss_s"], 0.5), 1),
        "loss_p95_ms": round(1000 * pct(r["loss_s"], 0.95), 1),
        "losses": len(r["loss_s"]), "joins": len(r["join_s"]), "missed": r["missed"],
        "fanout_p50_ms": round(1000 * pct(fan, 0.5), 1),
        "fanout_p95_ms": round(1000 * pct(fan, 0.95), 1),
        "fanout_assignments_p50": statistics.median([x[1] for x in r["fanout"]])
        if r["fanout"] else None,
    }


LOWER = ("steady_cpu", "churn_cpu", "rss_mib", "rss_added_mib", "bulk_join_p50_ms",
         "bulk_join_p95_ms", "bulk_all_assigned_s", "join_p50_ms", "join_p95_ms", "loss_p50_ms",
         "loss_p95_ms", "fanout_p50_ms", "fanout_p95_ms")
INFO = ("adverts_per_s", "joins", "losses", "fanout_assignments_p50")  # the load offered


def flat(rows: list[dict], raw: list[dict]) -> tuple[dict, dict, dict]:
    """(figures, better, samples) for benchmarks/trees.py: each row's figures as
    `name@robots`, whether lower or higher is better (info: the load offered, not judged),
    and the raw latencies (ms)."""
    figures, better, samples = {}, {}, {}
    for row, r in zip(rows, raw):
        n = row["robots"]
        figures[f"converged@{n}"], better[f"converged@{n}"] = int(row["converged"]), "higher"
        for name in LOWER + INFO:
            if isinstance(row.get(name), int | float):
                figures[f"{name}@{n}"] = row[name]
                better[f"{name}@{n}"] = "lower" if name in LOWER else "info"
        if "missed" in row:
            figures[f"missed@{n}"] = sum(map(sum, row["missed"].values()))
            better[f"missed@{n}"] = "lower"
        samples[str(n)] = {"join_ms": [1000 * x for x in r.get("join_s", [])],
                           "loss_ms": [1000 * x for x in r.get("loss_s", [])],
                           "fanout_ms": [1000 * x[2] for x in r.get("fanout", [])]}
    return figures, better, samples


def plot(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if r.get("converged")]
    n = [r["robots"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6))
    for key, label in (("join_p95_ms", "join → assignment p95"),
                       ("loss_p50_ms", "loss → plan p50"), ("loss_p95_ms", "loss → plan p95"),
                       ("fanout_p95_ms", "fan-out p95")):
        a.plot(n, [r[key] for r in rows], "o-", label=label)
    a.axhline(1000, color="grey", ls=":", lw=1)
    a.set(xscale="log", yscale="log", xlabel="robots", ylabel="ms", title="latency")
    a.legend(fontsize=8)
    b.plot(n, [100 * r["steady_cpu"] for r in rows], "o-", label="steady")
    b.plot(n, [100 * r["churn_cpu"] for r in rows], "o-", label="joins and losses")
    b.axhline(100, color="grey", ls=":", lw=1)
    b.set(xscale="log", xlabel="robots", ylabel="% of one core", title="coordinator CPU")
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 3000, 10000])
    p.add_argument("--routers", type=int, default=2, help="plain routers (besides the "
                   "coordinator's embedded one)")
    p.add_argument("--coordinator", choices=("client", "router"), default="client",
                   help="a client of the first router, or an embedded router connected to "
                        "every router (default client)")
    p.add_argument("--per-process", type=int, default=2500, help="robots per crowd process")
    p.add_argument("--per-session", type=int, default=250, help="robots per Zenoh session")
    p.add_argument("--steady-s", type=float, default=20.0)
    p.add_argument("--joins", type=int, default=20)
    p.add_argument("--losses", type=int, default=20)
    p.add_argument("--wait-s", type=float, default=30.0,
                   help="for one robot's assignment, or a plan without it")
    p.add_argument("--timeout", type=float, default=300.0, help="for the fleet to converge")
    p.add_argument("--json", metavar="OUT.json")
    p.add_argument("--png", metavar="OUT.png")
    p.add_argument("--py-spy", metavar="DIR", help="profile the coordinator (raw stacks)")
    args = p.parse_args(argv)
    files = Path(tempfile.mkdtemp(prefix="fleet-bench-"))
    (files / "tasks.toml").write_text("".join(f'[[task]]\nname = "{t}"\n'
                                              for t in LIBRARY.task_names))
    (files / "strategies.json").write_text(json.dumps(library_document(LIBRARY)))
    load = {"before": uptime()}
    print(f"load before: {load['before']}; logs in {files}", flush=True)
    check(imported(), TREE, "main process")
    raw, rows = [], []
    for n in args.sizes:
        r = run_size(n, args, files)
        raw.append(r)
        rows.append(summary(r))
        print(json.dumps(rows[-1]), flush=True)
    load["after"] = uptime()
    print(f"load after: {load['after']}", flush=True)
    if args.json:
        figures, better, samples = flat(rows, raw)
        Path(args.json).write_text(json.dumps({
            "benchmark": "fleet.py", "args": vars(args), "tree": describe(TREE),
            "imports": {"main": imported(), **{f"{k}@{r['robots']}": v for r in raw
                                               for k, v in r["imports"].items()}},
            "load": load, "rows": rows, "raw": raw, "figures": figures, "better": better,
            "samples": samples}, indent=1))
    if args.png:
        plot(rows, args.png)
    return 0 if all(r.get("converged") for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
