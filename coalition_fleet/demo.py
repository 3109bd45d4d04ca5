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
4. a priority task is submitted over the bus, to the coordinator's task service (the
   operator console sends it, as its form would): the fleet re-forms around it, robots move
   to it, and its `task_state/1` goes active;
5. it is cancelled, and the plan is met again;
6. an aerial unit's autopilot goes silent: it is planned around, and the search relaxes;
7. it speaks again, and the plan is met again.

Then the fleet stays up, live in the terminal and in the operator console, until Ctrl-C (or
SIGTERM), or until `--seconds` after the start.  Robots added meanwhile (an SDK robot of
docs/sdk.md, say) are planned with the rest: no step waits for exactly the demo's 13.

Why the paper's table and not strategies learned from the shipped demonstrations: learned
strategies are means of noisy demonstrations, and ask a little more than this team has
(coverage 10.15 m² where five ground robots give 10), so every plan would be relaxed and no
step would show the difference.  The table is what those demonstrations were drawn around.
"""

from __future__ import annotations

import contextlib
import logging
import re
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources

import zenoh
from coalition_agent import client_config
from rich.console import Console as RichConsole
from rich.console import Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from coalition_fleet.allocation.documents import load_json, parse_demonstrations, parse_problem
from coalition_fleet.allocation.model import StrategyLibrary
from coalition_fleet.console.http_api import Unanswered
from coalition_fleet.console.server import Console as OperatorConsole
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.fleets import read_fleet, read_tasks
from coalition_fleet.learning.learn import learn_strategies
from coalition_fleet.simulation.fleet import SimulatedFleet

HOLD_S = 6.0  # between steps: time to look (robots drive meanwhile)
# Step 4's task: the highest priority the task service's schema offers (its enum,
# schemas/task-request.schema.json): must, met before any lower task gets a robot
PRIORITY = "must"
OBJECTIVE = "shortfall-first"  # the fleet's objective (docs/solver.md); the paper's: mismatch
# two aerial units' worth (coverage, ground, payload, miniature, aerial: the paper's traits):
# the team cannot meet it beside the other three, so the fleet re-forms around it
URGENT = {"name": "rescue", "strategies": [[4.0, 0.0, 20.0, 0.0, 2.0]],
          "location": {"lat": 33.77650, "lon": -84.39560, "alt": 12.0}}
STEP_TIMEOUT_S = 60.0  # a step the fleet does not reach in this long has failed
STOP_SEEN_S = 10.0  # on the way out, at most this for the console to see the coordinator go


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


def needs(library: StrategyLibrary, task: str, strategy: int | None,
          required: dict | None = None) -> str:
    """A strategy in words: its number and what it asks for (its non-zero requirements).
    Numbered from 0, as the plan, the explanation, the console and `solve` number it (this
    view said S1, S2 for their 0, 1).  A task submitted to the coordinator brings its own
    strategies, which the demo's library does not hold: its coalition's `required` says."""
    if strategy is None:
        return "-"
    t = next((x for x in library.tasks if x.name == task), None)
    if t is None:
        pairs = list((required or {}).items())
    else:
        pairs = list(zip(library.traits, t.requirements[strategy]))
    return f"{strategy}: " + ", ".join(f"{name} {v:g}" for name, v in pairs if v)


ROUTINE = re.compile(r": mission (accepted|cleared)|: vehicle (online)")  # shown elsewhere


def _line(text: str, style: str = "") -> Text:
    """One line, cut with an ellipsis at the terminal's edge (never wrapped)."""
    return Text(text, style=style, no_wrap=True, overflow="ellipsis")


def _members(co: dict) -> str:
    """A coalition in few characters: its counts by species (the ids are on the console)."""
    counts = co.get("counts") or {}
    return ", ".join(f"{n} {sp}" for sp, n in counts.items()) or \
        ", ".join(co.get("members", [])) or "-"


def render(c: Coordinator, library: StrategyLibrary, steps: list[Step] | None,
           height: int = 24) -> Group:
    """The live view, made to fit a terminal of `height` rows and 80 columns (it did not:
    rich's Live cut it with "..."): the plan (a line per task), the aerial units (a line
    each), the story (a line per step; None once it is told and summarised), why, and as
    many of the latest events as the rows left allow."""
    msg = c.plan.message or {}
    met = all(co.get("met") for co in msg.get("coalitions", [])) and msg.get("coalitions")
    parts: list = [_line(f"fleet {c.keys.fleet}: plan {msg.get('plan', 0)} "
                         f"({msg.get('status', 'waiting for agents')}"
                         f"{', relaxed' if msg.get('relaxed') else ''}"
                         f"{', every requirement met' if met else ''})", "bold")]
    compact = {"box": None, "pad_edge": False, "show_edge": False, "header_style": "dim"}
    t = Table(**compact)
    for col, kw in (("task", {"no_wrap": True}), ("strategy: needs", {"ratio": 3}),
                    ("coalition", {"ratio": 2}), ("met", {"no_wrap": True})):
        t.add_column(col, overflow="ellipsis", **kw)
    for co in msg.get("coalitions", []):
        t.add_row(co["task"], _line(needs(library, co["task"], co.get("strategy"),
                                          co.get("required"))),
                  _line(_members(co)), "yes" if co.get("met") else "[bold]no[/bold]")
    parts.append(t)
    states = sorted(c.bridge.states().items())
    if states:
        air = Table(**compact)
        for col in ("aerial unit", "MAVLink", "mission", "for task", "item"):
            air.add_column(col, no_wrap=True, overflow="ellipsis")
        for aid, v in states:
            # the task the plan gives it (the plan table's), and the state of its mission
            # only if that mission is the one for it: the last one tried, shown as it was,
            # disagreed with the plan table while a new one waited to go up
            m, wanted = v["mission"], v.get("wanted_task")
            mine = m["task"] == wanted
            state = m["state"] + (f" ({m['result']})" if m["state"] == "refused" else "") \
                if mine else "to upload"
            item = v["current"] if mine and v.get("holds_task") == wanted else None
            air.add_row(aid, v["link"], state, wanted or "-",
                        "-" if item is None else str(item))
        parts.append(air)
    if steps is not None:
        story = Table(**compact)
        story.add_column("step", no_wrap=True)
        story.add_column("took", no_wrap=True, justify="right")
        story.add_column("the story: what the fleet did", ratio=1, overflow="ellipsis")
        for s in steps:
            took = f"{s.took_s:.1f} s" if s.took_s is not None else \
                "waiting…" if s.started is not None else ""
            story.add_row(s.name, took, _line(s.detail if s.took_s is not None else
                                              f"{s.action}; expected: {s.expect}",
                                              "" if s.took_s is not None else "dim"))
        parts.append(story)
    idle = ", ".join(msg.get("idle", [])) or "none"
    why_idle = [r.get("words", "") for r in
                ((msg.get("explanation") or {}).get("idle_why") or {}).values()]
    if why_idle and msg.get("idle"):  # the robots by id, then why, in the operator's terms
        idle += " (" + "; ".join(why_idle) + ")"
    parts.append(_line(f"why: {(msg.get('explanation') or {}).get('summary', '') or '-'}"))
    parts.append(_line(f"idle: {idle}", "dim"))
    used = 1 + (1 + len(msg.get("coalitions", []))) + (1 + len(states) if states else 0) + \
        (1 + len(steps) if steps is not None else 0) + 2
    room = max(0, height - used - 1)  # the last row stays for the cursor
    if room:
        recent = [(ts, e) for ts, e in c.events if not ROUTINE.search(e)][-room:]
        parts += [_line(time.strftime("%H:%M:%S ", time.localtime(ts)) + e, "dim")
                  for ts, e in recent]
    return Group(*parts)


def _operator_console(fleet: str, listen: str, port: int) -> OperatorConsole:
    try:
        return OperatorConsole(fleet, [listen], port=port).start()
    except OSError:  # the port is taken (another console?): any free one
        return OperatorConsole(fleet, [listen], port=0).start()


def final_plan(c: Coordinator) -> dict | None:
    msg = c.plan.message
    return msg if msg and msg.get("coalitions") and not msg.get("improving") else None


def all_met(c: Coordinator, robots: set[str]) -> bool:
    """A final plan that has every one of `robots` on the team (assigned or idle), whoever
    else joined, and meets every task."""
    msg = final_plan(c)
    return bool(msg) and robots <= set(msg.get("assignments", {})) | set(msg.get("idle", ())) \
        and all(co.get("met") for co in msg["coalitions"])


def explanation(c: Coordinator) -> str:
    return ((c.plan.message or {}).get("explanation") or {}).get("summary", "")


def explained(c: Coordinator) -> bool:
    """The plan in force has its explanation (it follows the plan, explanation/1)."""
    why = explanation(c)
    return bool(why) and why != "explanation follows"


def run(seconds: float | None = None, listen: str = "tcp/127.0.0.1:7447", console=None,
        console_port: int = 8765, hold_s: float = HOLD_S) -> int:
    """The story (module docstring), then the fleet stays up, live here and in the operator
    console, until Ctrl-C or SIGTERM, or until `seconds` after the start (which may cut the
    story short).  0, or 1 if a step did not happen within STEP_TIMEOUT_S."""
    fleet = read_fleet(_scenario("robotarium-fleet.toml"))
    tasks = read_tasks(_scenario("robotarium-tasks.toml"))
    library = paper_library()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, signal.default_int_handler)  # stopped as by Ctrl-C
    deadline = None if seconds is None else time.monotonic() + seconds
    out = console or RichConsole()
    # the bus is a router of its own, not the coordinator's session: on the way out the
    # coordinator stops first, and the console sees it stop (and says so to its pages)
    # before it closes; with the coordinator as the router, the console lost the bus with
    # it and its pages kept "coordinator up"
    with zenoh.open(router_config([listen])):
        # shortfall-first: every shortfall the team can close is closed before surplus
        # counts, so a robot lost leaves no healthy robot idle (README, "What the demo shows")
        c = Coordinator(fleet.fleet, tasks, library, client_config([listen]),
                        objective=OBJECTIVE)
        page = sim = None
        try:
            c.start()
            page = _operator_console(fleet.fleet, listen, console_port)
            sim = SimulatedFleet(fleet, [listen]).start()
            return _tell(c, page, sim, library, hold_s, deadline, out)
        finally:
            c.close()
            if page is not None:
                page.wait_for(lambda snap: snap["coordinator_state"] != "up", STOP_SEEN_S)
                page.close()
            if sim is not None:
                sim.stop()
            out.print("\nstopped: the coordinator, the console, the robots", highlight=False)


def _tell(c: Coordinator, page: OperatorConsole, sim: SimulatedFleet,
          library: StrategyLibrary, hold_s: float, deadline: float | None, out) -> int:
    """The story, its summary (printed as soon as it is told), then the fleet live."""
    out.print(f"operator console: {page.url} (open it in a browser)", highlight=False)
    # warnings (a silenced autopilot, say) are in the events panel; on stderr they would
    # tear the live display
    logging.getLogger("coalition_fleet").setLevel(logging.ERROR)
    story = Story(c, sim, library, hold_s, page)
    interrupted = False
    def view(steps: list[Step] | None) -> Group:
        return render(c, library, steps, out.size.height)

    with Live(view(story.steps), console=out, refresh_per_second=4) as live:
        try:
            story.tell(lambda: live.update(view(story.steps)), deadline)
        except KeyboardInterrupt:
            interrupted = True
        live.update(view(story.steps))
    done = [s for s in story.steps if s.took_s is not None]
    summary = Table(title=f"demo summary: {len(done)} of {len(story.steps)} steps")
    for col in ("step", "what happened", "took"):
        summary.add_column(col)
    for s in story.steps:
        summary.add_row(s.name, (s.detail + (f" ({s.why})" if s.why else ""))
                        if s.took_s is not None else f"not reached: {s.expect}"
                        + (f" ({s.detail})" if s.detail else ""),
                        "-" if s.took_s is None else f"{s.took_s:.1f} s")
    out.print()
    out.print(summary)
    out.print(f"each step waited for the fleet; {hold_s:g} s between steps to look. "
              "The same story is in the coordinator's events.", highlight=False)
    if interrupted or (deadline is not None and time.monotonic() >= deadline):
        return 1 if story.failed else 0
    until = "" if deadline is None else f", or in {deadline - time.monotonic():.0f} s"
    out.print(f"the fleet stays up, live here and at {page.url}: Ctrl-C stops{until}",
              highlight=False)
    c.note("demo: the story is told; the fleet stays up until Ctrl-C" + until)
    with Live(view(None), console=out, refresh_per_second=4) as live, \
            contextlib.suppress(KeyboardInterrupt):  # Ctrl-C (or SIGTERM) ends the demo
        while deadline is None or time.monotonic() < deadline:
            live.update(view(None))
            time.sleep(0.25)  # the view's refresh; the fleet runs on its own threads
    return 1 if story.failed else 0


class Story:
    """The demo's steps, each an action and a condition on the fleet to wait for.

    The conditions are about the demo's own robots (those it started and has not killed),
    never a count of the team: robots that join the fleet meanwhile are planned with the
    rest, and a step that kills or silences one of ours judges the plan without it, met or
    short, as the extra robots allow."""

    def __init__(self, c: Coordinator, sim: SimulatedFleet, library: StrategyLibrary,
                 hold_s: float, operator: OperatorConsole | None = None) -> None:
        self.c, self.sim, self.library, self.hold_s = c, sim, library, hold_s
        self.operator = operator  # step 4 submits through it (a query on the bus)
        self.urgent = URGENT["name"]
        self.held_before: dict[str, str] = {}  # agent → task, when step 4 submitted
        self.victim: str | None = None
        self.flyer: str | None = None
        self.failed: Step | None = None  # not done in STEP_TIMEOUT_S, or its request refused
        self._before = 0  # the plan in force when a step acted
        self.steps = [
            Step("1 join", f"start {len(sim.procs)} robot processes",
                 "every robot joins; every requirement met"),
            Step("2 kill", "SIGKILL a ground robot of the debris coalition",
                 "the plan relaxes, and says which trait is short"),
            Step("3 restore", "start that robot again", "every requirement met again"),
            Step("4 priority", f"submit {self.urgent} ({PRIORITY}) to the task service",
                 "robots move to it; its task_state goes active"),
            Step("5 cancel", f"cancel {self.urgent}", "every requirement met again"),
            Step("6 silence", "silence the autopilot of an aerial unit on search_urban",
                 "the unit is planned around; the plan relaxes"),
            Step("7 revive", "the autopilot speaks again", "every requirement met again")]

    @property
    def ours(self) -> set[str]:
        """The robots the demo runs now."""
        return set(self.sim.procs)

    def tell(self, refresh: Callable[[], None], deadline: float | None) -> None:
        c = self.c
        plans = [self._joined, self._kill, self._restore, self._submit, self._cancel,
                 self._silence, self._revive]
        for step, (act, done) in zip(self.steps, (p() for p in plans)):
            if step is not self.steps[0] and not self._pause(refresh, deadline):
                return
            step.started = time.monotonic()
            self._before = c.plan.number
            try:
                act()
            except (ValueError, Unanswered) as exc:  # the task service said no, in a line
                step.detail = f"refused: {exc}"
                self.failed = step
                c.note(f"demo: {step.name}: {step.detail}")
                return
            who = {"2 kill": self.victim, "6 silence": self.flyer}.get(step.name)
            c.note(f"demo: {step.name}: {step.action}" + (f" ({who})" if who else ""))
            while not done(step):
                if deadline is not None and time.monotonic() > deadline:
                    return
                if time.monotonic() - step.started > STEP_TIMEOUT_S:
                    self.failed = step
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
            if not all_met(self.c, self.ours) or not explained(self.c):
                return False
            msg = final_plan(self.c)
            n = len(set(msg.get("assignments", {})) | set(msg.get("idle", ())))
            extra = n - len(self.ours)
            step.detail = f"plan {self.c.plan.number}: {n} robots" + \
                (f" ({extra} not the demo's)" if extra > 0 else "") + ", every task met"
            return True
        return (lambda: None), done

    def _short(self, step: Step, without: str) -> bool:
        """A final plan after the step's action, without `without`, with the rest of ours on
        the team and the explanation in: some task short (said by which traits), or every
        task still met (robots that joined the demo make up for the one lost)."""
        msg = final_plan(self.c)
        if not msg or msg["plan"] <= self._before or without in self.c.plan.assignments:
            return False
        if not self.ours - {without} <= set(msg.get("assignments", {})) | \
                set(msg.get("idle", ())):
            return False
        unmet = [co for co in msg["coalitions"] if not co.get("met")]
        if not explained(self.c):
            return False
        if not unmet:
            step.detail = f"plan {msg['plan']} without {without}: every task still met " \
                          "(robots that joined the demo make up for it)"
            return True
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
                            if t == "move_debris" and a in self.sim.procs and
                            self.sim.species[a].name == "ground")
            self.victim = debris[0]
            self.sim.kill(self.victim)
        return act, lambda step: self._short(step, self.victim)

    def _met_with(self, step: Step, agent: str) -> bool:
        """`agent` back on the team (on a task, or idle where robots that joined the demo
        cover it), every task met, and the plan's explanation in (the view showed
        "explanation follows" at the end of the story)."""
        if not all_met(self.c, self.ours | {agent}) or not explained(self.c):
            return False
        task = self.c.plan.assignments.get(agent)
        step.detail = f"plan {self.c.plan.number}: {agent} " + \
            (f"on {task}" if task else "back, idle") + ", every task met"
        return True

    def _restore(self):
        def act() -> None:
            self.sim.spawn(self.victim, self.sim.species.get(self.victim) or
                           next(s for s in self.sim.spec.species if s.name == "ground"))
        return act, lambda step: self._met_with(step, self.victim)

    def _life(self) -> dict | None:
        """The urgent task's last task_state/1, as the operator console got it off the bus."""
        if self.operator is None:
            return None
        return next((d for d in self.operator.snapshot()["task_lives"]
                     if d["task"] == self.urgent), None)

    def _submit(self):
        def act() -> None:
            self.held_before = dict(self.c.plan.assignments)
            # through the console: a query on coordinator/tasks/submit, as its form sends
            # it; a refusal (one line) fails the step, as a timeout would
            if self.operator is None:
                raise Unanswered("step 4 submits through the operator console: none")
            self.operator.submit_task({**URGENT, "priority": PRIORITY,
                                       "request_id": f"demo-{time.time_ns()}"})

        def done(step: Step) -> bool:
            life, msg = self._life(), final_plan(self.c)
            if not life or life["state"] != "active" or not msg or \
                    msg["plan"] <= self._before or not explained(self.c):
                return False
            held = sorted(a for a, t in msg.get("assignments", {}).items() if t == self.urgent)
            if not held or sorted(life["coalition"]) != held:
                return False
            came: dict[str, list[str]] = {}  # where each robot moved from
            for a in held:
                came.setdefault(self.held_before.get(a) or "idle", []).append(a)
            moved = "; ".join(f"{', '.join(ids)} ← {src}" for src, ids in sorted(came.items()))
            step.detail = f"{self.urgent} ({PRIORITY}) task_state active: {moved}"
            where = URGENT["location"]
            unmet = [co["task"] for co in msg["coalitions"] if not co.get("met")]
            step.why = f"submitted at {where['lat']:.5f}, {where['lon']:.5f}; plan " \
                f"{msg['plan']}: " + (f"{len(unmet)} of {len(msg['coalitions'])} tasks short, "
                                      f"{', '.join(unmet)}" if unmet else "every task met")
            return True
        return act, done

    def _cancel(self):
        def act() -> None:
            if self.operator is None:
                raise Unanswered("step 5 cancels through the operator console: none")
            self.operator.cancel_task({"name": self.urgent})

        def done(step: Step) -> bool:
            life = self._life()
            if not life or life["state"] != "cancelled" or \
                    self.urgent in self.c.plan.assignments.values():
                return False
            if not all_met(self.c, self.ours) or not explained(self.c):
                return False
            ran = life["ended"] - (life["started"] or life["ended"])
            step.detail = f"plan {self.c.plan.number}: {self.urgent} cancelled after " \
                          f"{ran:.0f} s active; every task met"
            return True
        return act, done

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
