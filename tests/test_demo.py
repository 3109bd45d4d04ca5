"""`coalition-fleet demo` as a user runs it: a real demo process, its real console in
Debian's headless Chromium, and a robot of the user's own (the SDK's) on the demo's bus."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys

import pytest
from coalition_agent import FleetAgent
from support.fleet import FLEET, free_port, interrupt, wait
from support.process import Lines

from coalition_fleet.demo import PRIORITY, URGENT

STORY_S = 240  # how long to keep looking for the story's end on a loaded machine


def _demo(ep: str, tmp_path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "coalition_fleet.cli", "demo",
                             "--listen", ep, "--console-port", "0", *args],
                            stdout=subprocess.PIPE, stderr=open(tmp_path / "demo.err", "w"),
                            text=True, env={**os.environ, "COLUMNS": "100"})


@pytest.mark.slow
def test_the_demo_stays_up_plans_a_visitor_and_its_console_shows_the_coordinatorinterrupt(
        browser, tmp_path):
    """Issue 35, "the demo stays up": the story, with a robot that is not the demo's on the
    bus from the start (step 1 waited for exactly 13 robots, and stalled), then the fleet
    stays up with its console live until Ctrl-C; the open page then says the coordinator
    stopped (it kept "coordinator up" green, and "plan N: empty" green)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = _demo(ep, tmp_path)
    out = Lines(proc)
    visitor = None
    try:
        url = re.search(r"http://127\.0\.0\.1:\d+/", out.until("operator console:", 60))[0]
        ground = next(sp for _, sp in FLEET.agents() if sp.name == "ground")
        visitor = FleetAgent("robotarium", "visitor-1", "ground", ground.traits,
                             connect=[ep]).start()
        page = browser.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        # step 4's task, submitted over the bus mid-story: the page shows its life
        for state in ("active", "cancelled"):
            page.wait_for_selector(f'#timeline li[data-task="{URGENT["name"]}"]'
                                   f'[data-state="{state}"]', state="attached",
                                   timeout=STORY_S * 1000)
        out.until("the fleet stays up", STORY_S)
        summary = " ".join(out.text[out.text.index("demo summary"):].split())
        assert "7 of 7 steps" in summary, out.text[-3000:]
        assert re.search(r"1 join │ plan \d+: 14 robots \(1 not the demo's\), every task met",
                         summary), summary
        assert proc.poll() is None  # after the story: up
        assert wait(lambda: visitor.assignment is not None, 30)  # planned with the rest
        # the page is live after the story: the coordinator up, its plan in force, and news
        # still coming (the coordinator's status, asked every second)
        page.wait_for_selector("#bus.ok:has-text('live')", timeout=20_000)
        page.wait_for_selector("#coordinator.ok:has-text('coordinator up')", timeout=20_000)
        page.wait_for_selector("#plan.ok", timeout=20_000)
        version = int(page.evaluate("document.body.dataset.version"))
        page.wait_for_function(f"() => Number(document.body.dataset.version) > {version}",
                               timeout=20_000)
        assert page.locator('tr[data-agent="visitor-1"] .state.online').count() == 1
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        page.wait_for_selector("#coordinator.bad:has-text('coordinator stopped')",
                               timeout=30_000)
        page.wait_for_selector("#bus.bad:has-text('console stopped')", timeout=30_000)
        plan = page.locator("#plan")
        assert "stale" in plan.get_attribute("class"), plan.get_attribute("class")
        assert "the last before the coordinator stopped" in plan.inner_text()
        assert proc.wait(timeout=60) == 0, (tmp_path / "demo.err").read_text()[-3000:]
        out.until("stopped: the coordinator, the console, the robots", 10)
        assert errors == []
    finally:
        if visitor is not None:
            visitor.close()
        interrupt(proc)


@pytest.mark.slow
def test_the_demo_tells_its_story_then_stays_up_until_seconds_after_the_start(tmp_path):
    """Every step of the story happens, the summary (printed as the story ends) says what the
    fleet did (step 4: which robots moved to the task it submitted), and with `--seconds N`
    the fleet stays up until N seconds from the start (it only ever stopped early: everything
    was torn down 3 s after the last step)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = _demo(ep, tmp_path, "--seconds", "120")
    out = Lines(proc)
    try:
        line = out.until("the fleet stays up", STORY_S)
        summary = out.text[out.text.index("demo summary"):]
        assert "7 of 7 steps" in summary
        lines = " ".join(summary.split())  # the table wraps: compare words
        assert "1 join │ plan" in lines and "13 robots, every task met" in lines
        assert re.search(r"2 kill │ plan \d+ relaxed without ground-\d", lines)
        assert re.search(r"3 restore │ plan \d+: ground-\d on \w+, every task met", lines)
        # a priority task submitted to the task service: who moved to it, its state active
        name = URGENT["name"]
        assert re.search(rf"4 priority │ {name} \({PRIORITY}\) task_state active: "
                         r"\w+-\d(, \w+-\d)* ← \w+", lines), lines
        assert re.search(rf"5 cancel │ plan \d+: {name} cancelled after \d+ s active; "
                         r"every task met", lines), lines
        assert re.search(r"6 silence │ plan \d+ relaxed without aerial-\d", lines)
        assert re.search(r"7 revive │ plan \d+: aerial-\d on \w+, every task met", lines)
        assert "short of" in lines  # the relaxed plans say which trait is short
        assert out.text.count("operator console: http://127.0.0.1:") == 1
        left = int(re.search(r"or in (\d+) s", line)[1])
        assert 0 < left < 120, line
        assert proc.poll() is None
        assert proc.wait(timeout=left + 60) == 0, (tmp_path / "demo.err").read_text()[-3000:]
        out.until("stopped: the coordinator, the console, the robots", 10)
    finally:
        interrupt(proc)


@pytest.mark.slow
def test_the_live_view_fits_80_by_24_with_the_whole_team_planned():
    """Issue 35: the demo's live view did not fit 80×24 (rich's Live cut it with "...").
    Drawn from a real coordinator planning the 13 robots (aerial units over MAVLink), with
    every step of the story told at its longest, it fits: at most 23 rows (the last is the
    cursor's), none wider than 80, and every task, aerial unit and step is on it."""
    import io

    from rich.console import Console as RichConsole
    from support.fleet import ARRIVAL_QUIET_S, SITED_TASKS

    from coalition_fleet.coordinator import Coordinator, router_config
    from coalition_fleet.demo import Story, all_met, explained, paper_library, render
    from coalition_fleet.simulation.fleet import SimulatedFleet

    ep = f"tcp/127.0.0.1:{free_port()}"
    library = paper_library()
    with Coordinator("robotarium", SITED_TASKS, library, router_config([ep]),
                     settle_quiet_s=ARRIVAL_QUIET_S) as c, \
            SimulatedFleet(FLEET, [ep]) as sim:
        aerial = {a for a, sp in FLEET.agents() if sp.mavlink}
        assert wait(lambda: all_met(c, set(sim.procs)) and explained(c) and
                    set(c.bridge.states()) == aerial, 120), c.events[-10:]
        story = Story(c, sim, library, 0)
        long = ("plan 4 relaxed without ground-1: 3 of 3 tasks short (move_debris short of "
                "aerial by 1; search_urban short of coverage_m2 by 4, ground by 2)")
        for i, step in enumerate(story.steps):
            step.started, step.took_s, step.detail = 0.0, 1.5, long if i % 2 else long[:40]
        story.steps[-1].took_s = None  # the last one still waited for
        for steps in (story.steps, None):
            out = io.StringIO()
            RichConsole(file=out, width=80, height=24, color_system=None).print(
                render(c, library, steps, 24))
            rows = out.getvalue().rstrip("\n").split("\n")
            assert len(rows) <= 23, out.getvalue()
            assert max(map(len, rows)) <= 80, out.getvalue()
            text = out.getvalue()
            assert all(t.name in text for t in SITED_TASKS) and all(a in text for a in aerial)
            for aid in aerial:  # the aerial table agrees with the plan table
                row = next(r for r in rows if r.startswith(aid + " "))
                task = c.plan.assignments.get(aid)
                assert (task in row.split()) if task else \
                    not any(t.name in row for t in SITED_TASKS), (row, text)
            if steps is not None:
                assert all(s.name in text for s in steps), text


def test_the_demo_submits_the_highest_priority_the_task_service_offers():
    """Step 4's priority is one constant, demo.PRIORITY: the last (highest) of the task
    request schema's priorities, lowest first.  When priorities are added to the schema this
    fails until that one line follows."""
    from coalition_fleet.allocation.documents import schema

    enum = schema("task-request")["properties"]["priority"]["enum"]
    assert PRIORITY == enum[-1], f"demo.PRIORITY should be {enum[-1]!r} (of {enum})"


@pytest.mark.parametrize("objective, idle", [("shortfall-first", 0), ("mismatch", 3)])
def test_after_the_kill_the_demo_s_objective_leaves_no_healthy_robot_idle(objective, idle):
    """Step 2's team (one ground robot lost) under the demo's objective: every healthy robot
    works; under the paper's, three ground robots would stay idle (README)."""
    import numpy as np

    from coalition_fleet.allocation.documents import load_json, parse_strategies
    from coalition_fleet.allocation.solver import allocate
    from coalition_fleet.demo import OBJECTIVE

    assert OBJECTIVE == "shortfall-first"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    lib = parse_strategies(load_json(os.path.join(root, "examples", "robotarium.json")))
    Q = np.array([[sp.traits.get(t, 0.0) for t in lib.traits] for sp in FLEET.species])
    N = np.array([sp.count - (sp.name == "ground") for sp in FLEET.species])
    a = allocate(Q, N, [t.requirements for t in lib.tasks], "auto", None, 2000,
                 objective=objective)
    assert a.relaxed and int((N - np.asarray(a.X).sum(axis=0)).sum()) == idle
