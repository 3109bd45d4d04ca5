"""`coalition-fleet demo`: the whole system in one process tree, shown live in the terminal.

An embedded Zenoh router and the coordinator (in this process), the Robotarium
emergency-response tasks with strategies learned from the bundled demonstration log, and the
simulated Robotarium team (one process per robot; the aerial ones fly simulated autopilots
that receive their missions over MAVLink).  A robot is killed along the way, and later an
autopilot goes silent for a while, so the fleet can be seen re-planning around both.
"""

from __future__ import annotations

import logging
import random
import re
import signal
import time
from importlib import resources

from rich.console import Console as RichConsole
from rich.console import Group
from rich.live import Live
from rich.panel import Panel
from rich.table import Table

from coalition_fleet.allocation.documents import parse_demonstrations
from coalition_fleet.console.server import Console as OperatorConsole
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.fleets import read_fleet, read_tasks
from coalition_fleet.learning.learn import learn_strategies
from coalition_fleet.simulation.fleet import SimulatedFleet


def _scenario(name: str) -> str:
    return str(resources.files("coalition_fleet.paper.scenarios") / name)


def robotarium_library():
    """Strategies learned from the bundled Robotarium demonstration log (24 demonstrations,
    written by examples/make_demo_logs.py)."""
    from coalition_fleet.logs.reading import demonstrations_document

    doc = demonstrations_document([_scenario("robotarium-demos.mcap")])
    traits, tasks, demos = parse_demonstrations(doc)
    return learn_strategies(demos, traits, tasks)


ROUTINE = re.compile(r": mission (accepted|cleared)")  # shown in the aerial table instead


def render(c: Coordinator, url: str = "") -> Group:
    msg = c.plan.message or {}
    t = Table(caption=f"operator console: {url}" if url else None,
              title=f"fleet {c.keys.fleet}: plan {msg.get('plan', 0)} "
                    f"({msg.get('status', 'waiting for agents')}"
                    f"{', relaxed' if msg.get('relaxed') else ''})")
    for col in ("task", "strategy", "members", "met"):
        t.add_column(col)
    for co in msg.get("coalitions", []):
        t.add_row(co["task"], str(co.get("strategy")), ", ".join(co.get("members", [])),
                  "yes" if co.get("met") else "no")
    idle = ", ".join(msg.get("idle", [])) or "none"
    expl = (msg.get("explanation") or {}).get("summary", "")
    events = "\n".join(time.strftime("%H:%M:%S ", time.localtime(ts)) + e
                       for ts, e in [(ts, e) for ts, e in c.events
                                     if not ROUTINE.search(e)][-8:])
    air = Table(title="aerial units (MAVLink)")
    for col in ("agent", "link", "mission", "task", "item"):
        air.add_column(col)
    for aid, v in c.bridge.states().items():
        m = v["mission"]
        air.add_row(aid, v["link"], m["state"] + (f" ({m['result']})" if m["state"] == "refused"
                                                  else ""),
                    m["task"] or "-", "-" if v["current"] is None else str(v["current"]))
    return Group(t, air, Panel(f"idle: {idle}\n{expl}", title="why"),
                 Panel(events, title="events"))


def _operator_console(fleet: str, listen: str, port: int) -> OperatorConsole:
    try:
        return OperatorConsole(fleet, [listen], port=port).start()
    except OSError:  # the port is taken (another console?): any free one
        return OperatorConsole(fleet, [listen], port=0).start()


def run(seconds: float | None = None, listen: str = "tcp/127.0.0.1:7447",
        kill_after_s: float = 4.0, seed: int = 0, console=None,
        console_port: int = 8765) -> int:
    fleet = read_fleet(_scenario("robotarium-fleet.toml"))
    tasks = read_tasks(_scenario("robotarium-tasks.toml"))
    rng = random.Random(seed)
    with Coordinator(fleet.fleet, tasks, robotarium_library(), router_config([listen])) as c, \
            _operator_console(fleet.fleet, listen, console_port) as page, \
            SimulatedFleet(fleet, [listen]) as sim:
        out = console or RichConsole()
        out.print(f"operator console: {page.url}", highlight=False)
        # warnings (a silenced autopilot, say) are in the events panel; on stderr they would
        # tear the live display
        logging.getLogger("coalition_fleet").setLevel(logging.ERROR)
        with Live(render(c, page.url), console=out, refresh_per_second=4) as live:
            victim = _show(c, sim, live, page.url, seconds, kill_after_s, rng)
        # the events panel keeps the last few lines only: tell the story once more at the end
        story = [(ts, e) for ts, e in c.events  # replaced whole on each event: a snapshot
                 if e.startswith("demo:") or (victim and f"agent {victim} " in e)]
        for ts, e in story:
            out.print(time.strftime("%H:%M:%S ", time.localtime(ts)) + e, highlight=False)
    return 0


def _show(c: Coordinator, sim: SimulatedFleet, live: Live, url: str, seconds: float | None,
          kill_after_s: float, rng: random.Random) -> str | None:
    """Kill a robot, later silence an autopilot for a while, and show the fleet coping;
    returns the robot killed, if any."""
    t0 = time.monotonic()
    killed = False
    victim = None
    silenced: str | None = None
    silence_at, revive_at = kill_after_s + 4.0, kill_after_s + 10.0
    try:
        while seconds is None or time.monotonic() - t0 < seconds:
            time.sleep(0.25)
            if not killed and time.monotonic() - t0 > kill_after_s and c.plan.assignments:
                victim = rng.choice(sorted(c.plan.assignments))
                sim.kill(victim)
                c.note(f"demo: killed {victim}'s process (SIGKILL)")
                killed = True
            now = time.monotonic() - t0
            flying = [a for a in sorted(sim.systems) if c.plan.assignments.get(a)]
            if silenced is None and killed and now > silence_at and flying:
                silenced = rng.choice(flying)
                sim.signal(silenced, signal.SIGUSR1)
                c.note(f"demo: silenced {silenced}'s autopilot")
            if silenced and now > revive_at and silenced in sim.procs:
                sim.signal(silenced, signal.SIGUSR2)
                c.note(f"demo: {silenced}'s autopilot speaks again")
                silenced, revive_at = "", float("inf")
            live.update(render(c, url))
    except KeyboardInterrupt:
        pass
    live.update(render(c, url))
    return victim
