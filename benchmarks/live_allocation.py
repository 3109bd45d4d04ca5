"""The allocator in the coordinator, at fleet scale: the first plan against Gurobi's best, and
how many robots each later improvement moves.

    .venv/bin/python benchmarks/live_allocation.py [--teams 0 1] [--json OUT.json]
        [--markdown OUT.md]

For each fleet-scale team (tests/data/fleet-scale, `optima.json`: Gurobi 14's best
objective in 60 s): a plain Zenoh router, the coordinator in its own process
(`coalition-fleet coordinator`, its defaults: a 250 ms planning budget, a plan's search
stopped after 2 s) with the team's tasks and strategies, and the team's robots in one client
session (tests/support/crowd.py: a liveliness token and an advertisement per robot; 8 tasks,
10 species, 20-100 robots each).  A raw subscriber hears every `plan/1`.  From the first plan
made for the whole team on, it reports:
- the first plan's objective, and how far it is above Gurobi's 60 s best (target: within 5 %);
- every later plan of the same team (the anytime improvements): its objective and how many
  robots it moved (whose task changed from the plan before);
- the last plan's objective and whether it is proven optimal.
Objectives are the paper's program's (relaxed or strict as the plan says), as `solve` and
Gurobi's model compute them.  What a search reaches in its budget depends on the machine and
its load: the table says both.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

import zenoh  # noqa: E402
from coalition_agent import client_config  # noqa: E402
from support.crowd import Crowd  # noqa: E402
from support.fleet import free_port, listening  # noqa: E402
from support.fleet_scale import teams  # noqa: E402

from coalition_fleet.coordinator import router_config  # noqa: E402
from coalition_fleet.protocol import Keys, decode  # noqa: E402

FLEET = "fleetscale"
QUIET_S = 10.0  # after the last plan, this long with none: the coordinator is done


def files(doc: dict, where: Path) -> tuple[Path, Path]:
    """TASKS.toml and the strategies document of a problem document's tasks."""
    tasks = where / "tasks.toml"
    tasks.write_text("".join(f'[[task]]\nname = "{t["name"]}"\n' for t in doc["tasks"]))
    strategies = where / "strategies.json"
    strategies.write_text(json.dumps({"traits": doc["traits"], "tasks": [
        {"name": t["name"], "strategies": t["strategies"]} for t in doc["tasks"]]}))
    return tasks, strategies


def run(team: dict) -> dict:
    doc = team["doc"]
    counts = {s["name"]: s["count"] for s in doc["species"]}
    size = sum(counts.values())
    plans: list[dict] = []
    lock = threading.Lock()
    with tempfile.TemporaryDirectory() as tmp:
        tasks, strategies = files(doc, Path(tmp))
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        router = zenoh.open(router_config([endpoint]))
        coordinator = subprocess.Popen(
            [sys.executable, "-m", "coalition_fleet.cli", "coordinator", "--fleet", FLEET,
             "--tasks", str(tasks), "--strategies", str(strategies),
             "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", endpoint],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        keys = Keys(FLEET)
        crowd = Crowd(endpoint, FLEET, {s["name"]: dict(zip(doc["traits"], s["traits"]))
                                         for s in doc["species"]})
        session = zenoh.open(client_config([endpoint]))

        def on_plan(sample) -> None:
            msg = decode(sample.payload.to_bytes(), "plan/1")
            with lock:
                plans.append({"at": time.monotonic(), **msg})

        sub = session.declare_subscriber(keys.plan, on_plan)
        try:
            listening(endpoint)
            end = time.monotonic() + 60
            while time.monotonic() < end:  # the coordinator leads (a crowd advertises once)
                replies = [r for r in session.get(keys.coordinator("status"), timeout=5)
                           if r.ok is not None]
                if replies and json.loads(replies[0].ok.payload.to_bytes())["role"] == "leader":
                    break
                time.sleep(0.2)
            t0 = time.monotonic()
            for s in doc["species"]:
                for k in range(s["count"]):
                    crowd.join(f"{s['name']}-{k}", s["name"])
            last = time.monotonic()
            seen = 0
            while time.monotonic() < last + QUIET_S and time.monotonic() < t0 + 180:
                time.sleep(0.1)
                with lock:
                    if len(plans) != seen:
                        seen, last = len(plans), time.monotonic()
        finally:
            sub.undeclare()
            session.close()
            crowd.close()
            coordinator.terminate()
            try:
                coordinator.wait(timeout=20)
            except subprocess.TimeoutExpired:
                coordinator.kill()
            router.close()
    whole = [p for p in plans if p.get("team") == counts]
    if not whole:
        raise SystemExit(f"team {team['file'].name}: no plan for the whole team of {size}")
    rows, before = [], None
    for p in whole:
        moved = None if before is None else sum(
            before.get(a) != p["assignments"].get(a) for a in set(before) | set(p["assignments"]))
        rows.append({"plan": p["plan"], "after_s": p["at"] - t0, "objective": p["objective"],
                     "relaxed": p["relaxed"], "optimal": p.get("optimal"),
                     "gap": p.get("gap"), "moved": moved})
        before = p["assignments"]
    best = team["objective"]
    return {"team": team["file"].name, "mode": team["mode"], "robots": size,
            "gurobi_60s": best, "first": rows[0], "last": rows[-1], "plans": rows,
            "first_above_best_pct": 100.0 * (rows[0]["objective"] - best) / best,
            "last_above_best_pct": 100.0 * (rows[-1]["objective"] - best) / best}


def markdown(results: list[dict]) -> str:
    lines = ["**The allocator in the coordinator at fleet scale**", "",
             "| team | mode | robots | Gurobi 60 s | first plan (after join) | above best | "
             "improvements: objective (robots moved) | last plan | above best | proven |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        ups = ", ".join(f"{p['objective']:,.0f} ({p['moved']})" for p in r["plans"][1:]) or "none"
        lines.append(
            f"| {r['team']} | {r['mode']} | {r['robots']} | {r['gurobi_60s']:,.0f} | "
            f"{r['first']['objective']:,.0f} ({r['first']['after_s']:.1f} s) | "
            f"{r['first_above_best_pct']:+.2f} % | {ups} | {r['last']['objective']:,.0f} | "
            f"{r['last_above_best_pct']:+.2f} % | {'yes' if r['last']['optimal'] else 'no'} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--teams", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--json", metavar="OUT.json")
    ap.add_argument("--markdown", metavar="OUT.md")
    args = ap.parse_args(argv)
    every = teams()
    results = []
    for k in args.teams:
        results.append(run(every[k]))
        print(json.dumps({x: results[-1][x] for x in ("team", "first_above_best_pct",
                                                      "last_above_best_pct")}), flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=1))
    table = markdown(results)
    print(table)
    if args.markdown:
        from doc_tables import run_header

        argv = argv if argv is not None else sys.argv[1:]
        Path(args.markdown).write_text(run_header("live_allocation.py", argv) + table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
