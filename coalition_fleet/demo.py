"""`coalition-fleet demo`: the whole system in one process tree, shown live in the terminal.

An embedded Zenoh router and the coordinator (in this process), the paper's Robotarium
emergency-response tasks and strategy table, the operator console, and the simulated
Robotarium team (one process per robot, parked at a depot; ground robots drive to their
task's site and the aerial ones fly the missions their autopilots receive over MAVLink).

The demo tells a story, each step waiting for what the fleet does, not for a clock:

1. every robot joins, and the plan meets every task's requirements;
2. a ground robot of the debris coalition is killed (SIGKILL): five ground robots' payload
   can no longer be had, so the plan relaxes and says which trait is short;
3. the robot comes back, and the plan is met again;
4. an aerial unit's autopilot goes silent: it is planned around, and the search relaxes;
5. it speaks again, and the plan is met again.

Why the paper's table and not strategies learned from the shipped demonstrations: learned
strategies are means of noisy demonstrations, and ask a little more than this team has
(coverage 10.15 m² where five ground robots give 10), so every plan would be relaxed and no
step would show the difference.  The table is what those demonstrations were drawn around.
"""

from __future__ import annotations

import logging
import re
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources

from rich.console import Console as RichConsole
from rich.console import Group
from rich.live import Live
from rich.panel import Panel
from rich.table import Table

from coalition_fleet.allocation.documents import load_json, parse_demonstrations, parse_problem
from coalition_fleet.allocation.model import StrategyLibrary
from coalition_fleet.console.server import Console as OperatorConsole
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.fleets import read_fleet, read_tasks
from coalition_fleet.learning.learn import learn_strategies
from coalition_fleet.simulation.fleet import SimulatedFleet

HOLD_S = 6.0  # between steps: time to look (robots drive meanwhile)
STEP_TIMEOUT_S = 60.0  # a step the fleet does not reach in this long has failed


def _scenario(name: str) -> str:
    return str(resources.files("coalition_fleet.paper.scenarios") / name)


def robotarium_library():
    """Strategies learned from the bundled Robotarium demonstration log (24 demonstrations,
    written by examples/make_demo_logs.py)."""
    from coalition_fleet.logs.reading import demonstrations_document

    doc = demonstrations_document([_scenario("robotarium-demos.mcap")])
    traits, tasks, demos = parse_demonstrations(doc)
    return learn_strategies(demos, traits, tasks)


def paper_library() -> StrategyLibrary:
    """The paper's Robotarium strategy table (its Table: two strategies per task)."""
    return parse_problem(load_json(_scenario("robotarium.json")))[1]


@dataclass
class Step:
    """One step of the story: what was done, what the fleet did, and how long it took."""

    name: str
    action: str
    expect: str
    started: float | None = None  # monotonic
    took_s: float | None = None  # None: not reached (yet)
    detail: str = ""  # what the fleet did, in a line
    why: str = ""  # and what was short, in full


def needs(library: StrategyLibrary, task: str, strategy: int | None) -> str:
    """A strategy in words: what it asks for (its non-zero requirements)."""
    if strategy is None:
        return "-"
    t = next(x for x in library.tasks if x.name == task)
    row = t.requirements[strategy]
    return f"S{strategy + 1}: " + ", ".join(f"{name} {v:g}" for name, v in
                                            zip(library.traits, row) if v)


ROUTINE = re.compile(r": mission (accepted|cleared)|: vehicle (online)")  # shown elsewhere


def render(c: Coordinator, library: StrategyLibrary, steps: list[Step]) -> Group:
    msg = c.plan.message or {}
    met = all(co.get("met") for co in msg.get("coalitions", [])) and msg.get("coalitions")
    t = Table(title=f"fleet {c.keys.fleet}: plan {msg.get('plan', 0)} "
                    f"({msg.get('status', 'waiting for agents')}"
                    f"{', relaxed' if msg.get('relaxed') else ''}"
                    f"{', every requirement met' if met else ''})")
    for col in ("task", "strategy (needs)", "members", "met"):
        t.add_column(col)
    for co in msg.get("coalitions", []):
        t.add_row(co["task"], needs(library, co["task"], co.get("strategy")),
                  ", ".join(co.get("members", [])), "yes" if co.get("met") else "no")
    idle = ", ".join(msg.get("idle", [])) or "none"
    expl = (msg.get("explanation") or {}).get("summary", "")
    air = Table(title="aerial units (MAVLink)")
    for col in ("agent", "link", "mission", "task", "item"):
        air.add_column(col)
    for aid, v in sorted(c.bridge.states().items()):
        m = v["mission"]
        air.add_row(aid, v["link"], m["state"] + (f" ({m['result']})" if m["state"] == "refused"
                                                  else ""),
                    m["task"] or "-", "-" if v["current"] is None else str(v["current"]))
    story = Table(title="the story", show_edge=False)
    for col in ("step", "done to the fleet", "what the fleet did", "took"):
        story.add_column(col)
    for s in steps:
        took = f"{s.took_s:.1f} s" if s.took_s is not None else \
            "waiting…" if s.started is not None else ""
        story.add_row(s.name, s.action, s.detail if s.took_s is not None else
                      f"[dim]expected: {s.expect}[/dim]", took)
    events = "\n".join(time.strftime("%H:%M:%S ", time.localtime(ts)) + e
                       for ts, e in [(ts, e) for ts, e in c.events
                                     if not ROUTINE.search(e)][-6:])
    return Group(story, t, air, Panel(f"idle: {idle}\n{expl}", title="why"),
                 Panel(events, title="latest events"))


def _operator_console(fleet: str, listen: str, port: int) -> OperatorConsole:
    try:
        return OperatorConsole(fleet, [listen], port=port).start()
    except OSError:  # the port is taken (another console?): any free one
        return OperatorConsole(fleet, [listen], port=0).start()


def final_plan(c: Coordinator) -> dict | None:
    msg = c.plan.message
    return msg if msg and msg.get("coalitions") and not msg.get("improving") else None


def all_met(c: Coordinator, team: int) -> bool:
    msg = final_plan(c)
    return bool(msg) and sum(msg.get("team", {}).values()) == team and \
        all(co.get("met") for co in msg["coalitions"])


def explanation(c: Coordinator) -> str:
    return ((c.plan.message or {}).get("explanation") or {}).get("summary", "")


def run(seconds: float | None = None, listen: str = "tcp/127.0.0.1:7447", console=None,
        console_port: int = 8765, hold_s: float = HOLD_S) -> int:
    """The story (module docstring); stops early after `seconds`.  0 if every step
    happened."""
    fleet = read_fleet(_scenario("robotarium-fleet.toml"))
    tasks = read_tasks(_scenario("robotarium-tasks.toml"))
    library = paper_library()
    team = len(fleet.agents())
    with Coordinator(fleet.fleet, tasks, library, router_config([listen])) as c, \
            _operator_console(fleet.fleet, listen, console_port) as page, \
            SimulatedFleet(fleet, [listen]) as sim:
        out = console or RichConsole()
        out.print(f"operator console: {page.url} (open it in a browser)", highlight=False)
        # warnings (a silenced autopilot, say) are in the events panel; on stderr they would
        # tear the live display
        logging.getLogger("coalition_fleet").setLevel(logging.ERROR)
        story = Story(c, sim, library, team, hold_s)
        deadline = None if seconds is None else time.monotonic() + seconds
        with Live(render(c, library, story.steps), console=out, refresh_per_second=4) as live:
            try:
                story.tell(lambda: live.update(render(c, library, story.steps)), deadline)
            except KeyboardInterrupt:
                pass
            live.update(render(c, library, story.steps))
        done = [s for s in story.steps if s.took_s is not None]
        summary = Table(title=f"demo summary: {len(done)} of {len(story.steps)} steps")
        for col in ("step", "what happened", "took"):
            summary.add_column(col)
        for s in story.steps:
            summary.add_row(s.name, (s.detail + (f" ({s.why})" if s.why else ""))
                            if s.took_s is not None else f"not reached: {s.expect}",
                            "-" if s.took_s is None else f"{s.took_s:.1f} s")
        out.print()
        out.print(summary)
        out.print(f"each step waited for the fleet; {hold_s:g} s between steps to look. "
                  "The same story is in the console's timeline and the coordinator's events.",
                  highlight=False)
        return 0 if seconds is not None or len(done) == len(story.steps) else 1


class Story:
    """The demo's steps, each an action and a condition on the fleet to wait for."""

    def __init__(self, c: Coordinator, sim: SimulatedFleet, library: StrategyLibrary,
                 team: int, hold_s: float) -> None:
        self.c, self.sim, self.library, self.team, self.hold_s = c, sim, library, team, hold_s
        self.victim: str | None = None
        self.flyer: str | None = None
        self.steps = [
            Step("1 join", "start 13 robot processes",
                 "every robot joins; every requirement met"),
            Step("2 kill", "SIGKILL a ground robot of the debris coalition",
                 "the plan relaxes, and says which trait is short"),
            Step("3 restore", "start that robot again", "every requirement met again"),
            Step("4 silence", "silence the autopilot of an aerial unit on search_urban",
                 "the unit is planned around; the plan relaxes"),
            Step("5 revive", "the autopilot speaks again", "every requirement met again")]

    def tell(self, refresh: Callable[[], None], deadline: float | None) -> None:
        c = self.c
        plans = [self._joined, self._kill, self._restore, self._silence, self._revive]
        for step, (act, done) in zip(self.steps, (p() for p in plans)):
            if step is not self.steps[0] and not self._pause(refresh, deadline):
                return
            step.started = time.monotonic()
            act()
            who = {"2 kill": self.victim, "4 silence": self.flyer}.get(step.name)
            c.note(f"demo: {step.name}: {step.action}" + (f" ({who})" if who else ""))
            while not done(step):
                if deadline is not None and time.monotonic() > deadline or \
                        time.monotonic() - step.started > STEP_TIMEOUT_S:
                    return
                refresh()
                time.sleep(0.1)
            step.took_s = time.monotonic() - step.started
            c.note(f"demo: {step.name}: {step.detail or step.expect} ({step.took_s:.1f} s)")
            refresh()

    def _pause(self, refresh: Callable[[], None], deadline: float | None) -> bool:
        until = time.monotonic() + self.hold_s
        while time.monotonic() < until:
            if deadline is not None and time.monotonic() > deadline:
                return False
            refresh()
            time.sleep(0.25)
        return True

    # each step: (action, condition); the condition may fill in the step's detail
    def _joined(self):
        def done(step: Step) -> bool:
            if not all_met(self.c, self.team):
                return False
            step.detail = f"plan {self.c.plan.number}: {self.team} robots, every task met"
            return True
        return (lambda: None), done

    def _short(self, step: Step, without: str) -> bool:
        """A final plan without `without`, some task unmet, and the explanation in."""
        msg = final_plan(self.c)
        if not msg or without in self.c.plan.assignments:
            return False
        unmet = [co for co in msg["coalitions"] if not co.get("met")]
        why = explanation(self.c)
        if not unmet or not why or why == "explanation follows":
            return False
        parts = []
        for co in unmet:  # the plan's own shortfall: the demo judges "met" by no rule of its own
            short = {t: v for t, v in co.get("shortfall", {}).items() if v > 0}
            parts.append(f"{co['task']} short of " + ", ".join(f"{t} by {v:g}"
                                                               for t, v in short.items()))
        step.detail = f"plan {msg['plan']} relaxed without {without}: " \
                      f"{len(unmet)} of {len(msg['coalitions'])} tasks short"
        step.why = "; ".join(parts)
        return True

    def _kill(self):
        def act() -> None:
            debris = sorted(a for a, t in self.c.plan.assignments.items()
                            if t == "move_debris" and a.startswith("ground"))
            self.victim = debris[0]
            self.sim.kill(self.victim)
        return act, lambda step: self._short(step, self.victim)

    def _met_with(self, step: Step, agent: str) -> bool:
        if agent not in self.c.plan.assignments or not all_met(self.c, self.team):
            return False
        step.detail = f"plan {self.c.plan.number}: {agent} on " \
                      f"{self.c.plan.assignments[agent]}, every task met"
        return True

    def _restore(self):
        def act() -> None:
            self.sim.spawn(self.victim, self.sim.species.get(self.victim) or
                           next(s for s in self.sim.spec.species if s.name == "ground"))
        return act, lambda step: self._met_with(step, self.victim)

    def _silence(self):
        def act() -> None:
            search = sorted(a for a, t in self.c.plan.assignments.items()
                            if t == "search_urban" and a in self.sim.systems)
            self.flyer = search[0]
            self.sim.signal(self.flyer, signal.SIGUSR1)
        return act, lambda step: self._short(step, self.flyer)

    def _revive(self):
        def act() -> None:
            self.sim.signal(self.flyer, signal.SIGUSR2)
        return act, lambda step: self._met_with(step, self.flyer)
