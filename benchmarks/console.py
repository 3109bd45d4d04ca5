"""The operator console at 13 and at 1,000 robots: bytes a page receives, and how soon it
shows a kill, beside raw Zenoh in the same run.

    .venv/bin/python benchmarks/console.py [--robots 13 1000] [--kills 5] [--window 10]
                                           [--streams N]

13 robots: the live Robotarium fleet (coordinator, 13 robot processes, the aerial ones with
simulated autopilots; every robot says where it is twice a second and drives or flies to its
task).  1,000 robots: the same coordinator and tasks, and a process standing in for 1,000
robots (tests/support/crowd.py: a liveliness token, an advertisement and a pose twice a
second each).  Both with the paper's Robotarium strategy table, the console, and the page in
Debian's headless Chromium (Playwright).

Measured, per size:
- **bytes a second** to one page's event stream over `--window` seconds while the robots
  move (no plan changes), against what whole snapshots would have been for the same updates
  (the snapshot's size times the number of updates: how the console worked before deltas);
  with 1,000 robots, also while they stand still;
- each of `--kills` kills (SIGKILL of a robot's process; with 1,000, the robot's liveliness
  token withdrawn) timed (1) until a plain Zenoh liveliness subscriber in this process sees
  the DELETE (the raw peer), (2) until the page shows the robot lost, and (3) until the page
  shows the new plan.
With --streams N, another process holds N more event streams on the console throughout
(tests/support/event_streams.py), and the CPU this process (router, coordinator and
console) spent during the kills is printed.
"""

from __future__ import annotations

import argparse
import multiprocessing
import resource
import statistics
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


class Stream:
    """A raw reader of the console's event stream: bytes and events, as they come."""

    def __init__(self, url: str) -> None:
        self.bytes = self.events = 0
        self.kinds: dict[str, int] = {}
        self.lock = threading.Lock()
        self.response = urllib.request.urlopen(url + "api/events", timeout=60)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        try:
            for line in self.response:
                with self.lock:
                    self.bytes += len(line)
                    if line.startswith(b"event: "):
                        kind = line[7:].strip().decode()
                        self.kinds[kind] = self.kinds.get(kind, 0) + 1
                        self.events += 1
        except (OSError, ValueError):
            return

    def take(self) -> tuple[int, int]:
        with self.lock:
            out = (self.bytes, self.events)
            self.bytes = self.events = 0
        return out


def snapshot_bytes(url: str) -> int:
    with urllib.request.urlopen(url + "api/state", timeout=30) as r:
        return len(r.read())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[13, 1000])
    ap.add_argument("--kills", type=int, default=5)
    ap.add_argument("--window", type=float, default=10.0, help="seconds of byte counting")
    ap.add_argument("--streams", type=int, default=0, help="event streams held meanwhile")
    args = ap.parse_args()
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 3 * args.streams + 4096), hard))
    results = [run(n, args) for n in args.robots]
    print()
    print(f"{'robots':>7} {'B/s moving':>11} {'whole snapshots B/s':>20} {'ratio':>6} "
          f"{'B/s still':>10} {'snapshot B':>11} {'raw DELETE ms':>14} {'page lost ms':>13} "
          f"{'page plan ms':>13}")
    for r in results:
        print(f"{r['robots']:>7} {r['moving']:>11.0f} {r['whole']:>20.0f} "
              f"{r['moving'] / r['whole']:>6.3f} "
              f"{r['still'] if r['still'] is not None else float('nan'):>10.0f} "
              f"{r['snapshot']:>11} {r['raw']:>14.0f} {r['lost']:>13.0f} {r['plan']:>13.0f}")


def run(robots: int, args) -> dict:
    import zenoh
    from coalition_agent import client_config
    from playwright.sync_api import sync_playwright
    from support.crowd import crowd_process
    from support.fleet import FLEET, SITED_TASKS, free_port
    from test_console import CHROMIUM, FLAGS

    from coalition_fleet.console.server import Console
    from coalition_fleet.coordinator import Coordinator, router_config
    from coalition_fleet.demo import paper_library
    from coalition_fleet.simulation.fleet import SimulatedFleet

    ep = f"tcp/127.0.0.1:{free_port()}"
    gone: dict[str, float] = {}
    seen = threading.Condition()

    def on_alive(sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            with seen:
                gone[str(sample.key_expr).split("/")[4]] = time.perf_counter()
                seen.notify_all()

    species = {s.name: s.traits for s in FLEET.species}
    crowd = commands = replies = None
    with Coordinator("robotarium", SITED_TASKS, paper_library(), router_config([ep])) as c, \
            Console("robotarium", [ep]) as console, \
            zenoh.open(client_config([ep])) as raw, sync_playwright() as p:
        raw.liveliness().declare_subscriber("coalition/robotarium/agent/*/*/alive", on_alive)
        if robots == len(FLEET.agents()):
            fleet = SimulatedFleet(FLEET, connect=[ep]).start()
            ids = [a for a, _ in FLEET.agents()]
        else:
            fleet = None
            ctx = multiprocessing.get_context("spawn")
            commands, replies = ctx.Queue(), ctx.Queue()
            names = list(species)
            ids = [f"{names[i % len(names)]}-{i // len(names) + 1}" for i in range(robots)]
            crowd = ctx.Process(target=crowd_process,
                                args=(ep, "robotarium", species, ids, commands, replies))
            crowd.start()
            assert replies.get(timeout=120) == "joined"
            commands.put("poses 2")
            assert replies.get(timeout=30) == "poses 2"
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        page = browser.new_page()
        page.goto(console.url)
        page.wait_for_function(
            f"() => document.querySelectorAll('tr[data-agent] .state.online').length === {robots}"
            f" && document.querySelectorAll('#map [data-robot]').length === {robots}",
            polling=200, timeout=180_000)
        team = lambda: sum((c.plan.message or {}).get("team", {}).values())  # noqa: E731
        while team() != robots or (c.plan.message or {}).get("improving"):
            time.sleep(0.2)
        extra = None
        if args.streams:
            extra = subprocess.Popen(
                [sys.executable, str(ROOT / "tests/support/event_streams.py"), "127.0.0.1",
                 str(console.port), str(args.streams)], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, text=True)
            assert extra.stdout.readline().strip() == "min 1", "the streams did not all open"
        stream = Stream(console.url)
        time.sleep(1.0)  # its first event is the whole snapshot: not counted below
        stream.take()
        snap = snapshot_bytes(console.url)
        time.sleep(args.window)
        moved, updates = stream.take()
        still = None
        if commands is not None:
            commands.put("poses 0")
            assert replies.get(timeout=30) == "poses 0"
            time.sleep(3.0)  # poses already sent drain first
            stream.take()
            time.sleep(args.window)
            still = stream.take()[0] / args.window
            commands.put("poses 2")
            replies.get(timeout=30)
        victims = [a for a in ids if a.startswith("ground")][: args.kills]
        rows = []
        cpu, wall = time.process_time(), time.perf_counter()
        for aid in victims:
            n = c.plan.number
            t0 = time.perf_counter()
            if fleet is not None:
                fleet.kill(aid)
            else:
                commands.put(f"leave {aid}")
            page.wait_for_selector(f'tr[data-agent="{aid}"] .state.lost', state="attached",
                                   timeout=30_000)
            t_lost = time.perf_counter() - t0
            page.wait_for_function(f"() => !document.querySelector('#plan').textContent"
                                   f".includes('plan {n}:')", polling=5, timeout=30_000)
            t_plan = time.perf_counter() - t0
            with seen:
                seen.wait_for(lambda aid=aid: aid in gone, 10)
            rows.append((gone[aid] - t0, t_lost, t_plan))
            if replies is not None:
                replies.get(timeout=30)
            time.sleep(0.5)
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        if extra is not None:
            extra.kill()
            extra.wait()
        browser.close()
        if fleet is not None:
            fleet.stop()
        if crowd is not None:
            commands.put("stop")
            crowd.join(timeout=60)
    med = [statistics.median(r[i] for r in rows) * 1e3 for i in range(3)]
    print(f"\n{robots} robots: {updates} updates in {args.window:g} s, {moved} bytes; "
          f"a whole snapshot is {snap} bytes")
    print(f"{'kill →':<34}{'median ms':>10}  runs (ms)")
    for label, i in (("raw liveliness DELETE", 0), ("page shows the robot lost", 1),
                     ("page shows the new plan", 2)):
        print(f"{label:<34}{med[i]:>10.0f}  {[round(r[i] * 1e3) for r in rows]}")
    print(f"this process (router, coordinator, console) during the kills: {cpu:.2f} s CPU in "
          f"{wall:.2f} s ({100 * cpu / wall:.0f} % of one core), {args.streams} extra streams")
    return {"robots": robots, "moving": moved / args.window,
            "whole": updates * snap / args.window, "still": still, "snapshot": snap,
            "raw": med[0], "lost": med[1], "plan": med[2]}


if __name__ == "__main__":
    main()
