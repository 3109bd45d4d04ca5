"""The operator console's latency, beside raw Zenoh in the same run.

    .venv/bin/python benchmarks/console.py [--kills 5] [--streams N]

A live Robotarium fleet (coordinator, 13 robot processes, the aerial ones with simulated
autopilots), its console, and the page in Debian's headless Chromium (Playwright).  Each
kill SIGKILLs one robot's process and times (1) until a plain Zenoh liveliness subscriber in
this process sees the DELETE (the raw peer), (2) until the page shows the robot lost, and
(3) until the page shows the new plan.  With --streams N, another process holds N more
event streams on the console throughout (tests/support/event_streams.py), and the CPU this
process (router, coordinator and console) spent during the kills is printed.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=5)
    ap.add_argument("--streams", type=int, default=0, help="event streams held meanwhile")
    args = ap.parse_args()
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 3 * args.streams + 4096), hard))

    import zenoh
    from coalition_agent import client_config
    from playwright.sync_api import sync_playwright
    from test_aerial import TASKS
    from test_bus import FLEET, free_port
    from test_console import CHROMIUM, FLAGS, LIBRARY

    from coalition_fleet.console.server import Console
    from coalition_fleet.coordinator import Coordinator, router_config
    from coalition_fleet.simulation.fleet import SimulatedFleet

    ep = f"tcp/127.0.0.1:{free_port()}"
    gone: dict[str, float] = {}
    seen = threading.Condition()

    def on_alive(sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            with seen:
                gone[str(sample.key_expr).split("/")[3]] = time.perf_counter()
                seen.notify_all()

    with Coordinator("robotarium", TASKS, LIBRARY, router_config([ep])) as c, \
            Console("robotarium", [ep]) as console, \
            SimulatedFleet(FLEET, connect=[ep]) as fleet, \
            zenoh.open(client_config([ep])) as raw, sync_playwright() as p:
        raw.liveliness().declare_subscriber("coalition/robotarium/agent/*/alive", on_alive)
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        page = browser.new_page()
        page.goto(console.url)
        for aid, _ in FLEET.agents():
            page.wait_for_selector(f'tr[data-agent="{aid}"] .state.online', timeout=30_000)
        crowd = None
        if args.streams:
            crowd = subprocess.Popen(
                [sys.executable, str(ROOT / "tests/support/event_streams.py"), "127.0.0.1",
                 str(console.port), str(args.streams)], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, text=True)
            assert crowd.stdout.readline().strip() == "min 1", "the streams did not all open"
        victims = [a for a, _ in FLEET.agents()][: args.kills]
        rows = []
        cpu, wall = time.process_time(), time.perf_counter()
        for aid in victims:
            n = c.plan.number
            t0 = time.perf_counter()
            fleet.kill(aid)
            page.wait_for_selector(f'tr[data-agent="{aid}"] .state.lost', state="attached",
                                   timeout=10_000)
            t_lost = time.perf_counter() - t0
            page.wait_for_function(f"() => !document.querySelector('#plan').textContent"
                                   f".includes('plan {n}:')", polling=5, timeout=10_000)
            t_plan = time.perf_counter() - t0
            with seen:
                seen.wait_for(lambda aid=aid: aid in gone, 5)
            rows.append((gone[aid] - t0, t_lost, t_plan))
            time.sleep(0.5)
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        if crowd is not None:
            crowd.kill()
            crowd.wait()
        browser.close()
    med = [statistics.median(r[i] for r in rows) * 1e3 for i in range(3)]
    print(f"{'kill →':<34}{'median ms':>10}  runs (ms)")
    for label, i in (("raw liveliness DELETE", 0), ("page shows the robot lost", 1),
                     ("page shows the new plan", 2)):
        print(f"{label:<34}{med[i]:>10.0f}  {[round(r[i] * 1e3) for r in rows]}")
    print(f"page lost / raw DELETE: {med[1] / med[0]:.1f}×")
    print(f"this process (router, coordinator, console) during the kills: {cpu:.2f} s CPU in "
          f"{wall:.2f} s ({100 * cpu / wall:.0f} % of one core), {args.streams} extra streams")


if __name__ == "__main__":
    main()
