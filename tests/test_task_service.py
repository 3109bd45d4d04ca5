"""Tasks as a live service (docs/protocol.md, "Tasks"): submit, cancel and each task's life.

The core with a fake clock (support.fake_shell), then a real coordinator on a loopback bus
with real robots, asked over Zenoh queries as an operator's program would.
"""

from __future__ import annotations

import json
import subprocess
import sys

import zenoh
from support.fake_shell import Driver
from support.fleet import FLEET, LIBRARY, TASKS, free_port, start_agents, subscribed, wait

from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.coordinator import commands as cmd
from coalition_fleet.coordinator import events as ev
from coalition_fleet.coordinator.task_book import parse_request
from coalition_fleet.protocol import Keys, decode

# twice what one aerial unit brings: a unit moved here gains more than any task loses by it
# (a strategy that asks for a part of a robot's traits may be left unstaffed, since the
# surplus traits a robot brings count against the mismatch as much as missing ones)
AERIAL = next(sp for sp in FLEET.species if sp.name == "aerial")
NEW = {"request_id": "r-1", "name": "survey", "location": {"lat": 33.77, "lon": -84.39},
       "strategies": [[2.0 * AERIAL.traits[t] for t in LIBRARY.traits]]}


def answers(d: Driver) -> list[cmd.Answer]:
    return [c for c in d.commands if isinstance(c, cmd.Answer)]


def states(d: Driver, task: str) -> list[str]:
    return [c.message["state"] for c in d.commands
            if isinstance(c, cmd.TaskState) and c.message["task"] == task]


def test_a_submitted_task_is_queued_then_active_and_a_cancelled_one_frees_its_robots():
    d = Driver()
    d.join()
    d.settle()
    d.feed(ev.TaskSubmitted(NEW, "q1"))
    assert answers(d)[-1].document["state"] == "queued" and answers(d)[-1].error is None
    d.settle()
    assert states(d, "survey") == ["queued", "active"]
    held = [a for a, t in d.last["assignments"].items() if t == "survey"]
    assert held and "submitted" in d.last["reason"]
    active = [c.message for c in d.commands if isinstance(c, cmd.TaskState)][-1]
    assert set(active["coalition"]) == set(held) and active["started"] is not None
    # the same request again is the same task, not a second one
    d.feed(ev.TaskSubmitted(NEW, "q2"))
    assert answers(d)[-1].document["state"] == "active" and len(states(d, "survey")) == 2
    d.feed(ev.TaskCancelRequested({"name": "survey"}, "q3"))
    assert answers(d)[-1].document["state"] == "cancelled"
    d.settle()
    assert "survey" not in d.last["assignments"].values()
    assert states(d, "survey")[-1] == "cancelled"
    d.feed(ev.TaskCancelRequested({"name": "survey"}, "q4"))  # again: the same answer
    assert answers(d)[-1].document["state"] == "cancelled"


def test_bad_requests_are_refused_in_one_line_and_counted():
    d = Driver()
    bad = [None, [], {"name": "x"}, {**NEW, "name": "a b"}, {**NEW, "strategies": [[1.0]]},
           {**NEW, "strategies": [[-1.0] * len(LIBRARY.traits)]}, {**NEW, "priority": "vip"},
           {**NEW, "location": {"lat": 91, "lon": 0}}, {**NEW, "location": {"lat": 1}},
           {**NEW, "extra": 1},
           {"request_id": "r-9", "name": "unknown_task"},
           {"request_id": "r-10", "name": TASKS[0].name}]  # exists already
    for doc in bad:
        d.feed(ev.TaskSubmitted(doc, "q"))
    refused = answers(d)
    assert len(refused) == len(bad) and all(a.error and "\n" not in a.error for a in refused)
    assert d.core.fleet.rejections.total == len(bad)
    d.feed(ev.TaskCancelRequested({"name": "nothing"}, "q"))
    assert answers(d)[-1].error == "no live task 'nothing'"


def test_a_flood_of_requests_is_rationed_per_requester_and_in_all():
    d = Driver()
    for k in range(15):  # one requester (its key's): its bucket of 10, then busy
        d.feed(ev.TaskSubmitted({**NEW, "request_id": f"a{k}", "name": f"a{k}"}, "q", "alice"))
    got = answers(d)
    assert [a.error is None for a in got] == [True] * 10 + [False] * 5
    assert all(a.error.startswith("busy") and "one requester" in a.error for a in got[10:])
    for k in range(40):  # others still get through, up to 20 a second in all
        d.feed(ev.TaskSubmitted({**NEW, "request_id": f"b{k}", "name": f"b{k}"}, "q",
                                f"r{k % 8}"))
    got = answers(d)[15:]
    assert sum(a.error is None for a in got) == 10
    assert any("in all" in (a.error or "") for a in got)
    assert d.core.fleet.rejections.total == 5 + 30


def test_a_library_task_can_be_submitted_by_name_and_the_file_watch_keeps_requested_tasks():
    d = Driver()
    first = TASKS[0].name
    d.feed(ev.TasksChanged(tuple(TASKS[1:])))
    d.feed(ev.TaskSubmitted({"request_id": "again", "name": first}, "q"))
    assert answers(d)[-1].error is None
    d.feed(ev.TaskSubmitted(NEW, "q"))
    d.feed(ev.TasksChanged(tuple(TASKS[1:2])))  # the file shrinks: requested tasks stay
    names = {t.name for t in d.core.fleet.tasks}
    assert names == {TASKS[1].name, first, "survey"}
    assert states(d, TASKS[2].name)[-1] == "cancelled"


def test_a_request_parses_to_a_record():
    req = parse_request({**NEW, "deadline": 1.8e9}, tuple(LIBRARY.traits))
    assert req.name == "survey" and req.deadline == 1.8e9
    assert req.strategies == (tuple(NEW["strategies"][0]),)


def test_an_operator_submits_and_cancels_over_the_bus():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys("robotarium")
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([ep]), debounce_s=0.02,
                     settle_s=0.5, settle_quiet_s=0.2) as c:
        agents = start_agents(port)
        try:
            assert wait(lambda: c.plan.number > 0 and len(c.plan.assignments) > 0, 30)
            from coalition_agent import client_config

            seen: list[dict] = []
            with zenoh.open(client_config([ep])) as s:
                sub = s.declare_subscriber(keys.task_state("*"), lambda smp: seen.append(
                    decode(smp.payload.to_bytes(), "task_state/1")))
                # the coordinator publishes on its publishing session (sessions.py): it must
                # know of this subscriber before the task's first state goes out
                assert subscribed(c._publishing or c.session, keys.task_state("survey"))
                reply = next(iter(s.get(keys.coordinator("tasks/submit"),
                                        payload=json.dumps(NEW).encode(), timeout=10)))
                assert reply.ok is not None, reply.err.payload.to_bytes()
                task = json.loads(reply.ok.payload.to_bytes())
                assert task["task"] == "survey" and task["state"] == "queued"
                assert wait(lambda: any(m["task"] == "survey" and m["state"] == "active"
                                        for m in seen), 30)
                assert wait(lambda: "survey" in c.plan.assignments.values(), 30)
                lib = json.loads(next(iter(s.get(keys.coordinator("strategies"), timeout=10)))
                                 .ok.payload.to_bytes())  # the library with its strategies
                assert "survey" in {t["name"] for t in lib["tasks"]}
                bad = next(iter(s.get(keys.coordinator("tasks/submit"), payload=b"{",
                                      timeout=10)))
                assert bad.err is not None and b"JSON" in bad.err.payload.to_bytes()
                gone = next(iter(s.get(keys.coordinator("tasks/cancel"),
                                       payload=json.dumps({"name": "survey"}).encode(),
                                       timeout=10)))
                assert json.loads(gone.ok.payload.to_bytes())["state"] == "cancelled"
                assert wait(lambda: "survey" not in c.plan.assignments.values(), 30)
                assert wait(lambda: [m["state"] for m in seen if m["task"] == "survey"][-1:]
                            == ["cancelled"], 30)
                sub.undeclare()
            # the same from the command line
            cli = [sys.executable, "-m", "coalition_fleet.cli", "task"]
            where = ["--fleet", "robotarium", "--connect", ep]
            out = subprocess.run([*cli, "submit", "survey2", *where, "--strategies",
                                  json.dumps(NEW["strategies"]), "--lat", "33.7", "--lon", "-84.4"],
                                 capture_output=True, text=True, timeout=120)
            assert out.returncode == 0 and "survey2" in out.stdout, out.stderr
            out = subprocess.run([*cli, "list", *where], capture_output=True, text=True,
                                 timeout=120)
            assert out.returncode == 0 and "survey2" in out.stdout and "cancelled" in out.stdout
            out = subprocess.run([*cli, "cancel", "nothing", *where], capture_output=True,
                                 text=True, timeout=120)
            assert out.returncode == 2 and "no live task 'nothing'" in out.stderr
            assert "Traceback" not in out.stderr
        finally:
            for a in agents:
                a.close()


def test_a_request_carries_a_priority_and_a_weight():
    req = parse_request({**NEW, "priority": "must", "weight": 2.5}, tuple(LIBRARY.traits))
    assert req.priority == "must" and req.weight == 2.5
    for bad in ({"priority": "urgent"}, {"weight": 0}, {"weight": True}, {"weight": 1e4}):
        try:
            parse_request({**NEW, **bad}, tuple(LIBRARY.traits))
        except ValueError as exc:
            assert "\n" not in str(exc)
        else:
            raise AssertionError(f"accepted {bad}")


def test_tasks_toml_gives_priorities_and_the_task_state_says_them(tmp_path):
    from coalition_fleet.fleets import read_tasks

    path = tmp_path / "TASKS.toml"
    path.write_text('[[task]]\nname = "move_debris"\npriority = "must"\n'
                    '[[task]]\nname = "search_urban"\nweight = 0.5\n')
    tasks = read_tasks(path)
    assert [(t.priority, t.weight) for t in tasks] == [("must", None), ("normal", 0.5)]
    d = Driver(tasks=tasks)
    book = d.core.fleet.book.tasks
    assert book["move_debris"].message()["priority"] == "must"
    assert book["search_urban"].message()["weight"] == 0.5
    assert "weight" not in book["move_debris"].message()  # the priority's applies
    for bad in ('priority = "vip"', "weight = -1", 'weight = "x"'):
        path.write_text(f'[[task]]\nname = "move_debris"\n{bad}\n')
        try:
            read_tasks(path)
        except ValueError as exc:
            assert "\n" not in str(exc) and "task[0]" in str(exc)
        else:
            raise AssertionError(f"accepted {bad}")


def test_a_must_task_takes_the_robots_a_normal_task_had_over_the_bus():
    """Three aerial units and move_debris (normal), which wants five: it holds all three.
    `survey` asks for two; submitted as normal it stays queued (the paper's objective keeps
    move_debris's three: 440 + 420 in mismatch, against 1620 shared), submitted as must it
    is met, with two of move_debris's units, and the explanation says why move_debris went
    short."""
    from coalition_agent import FleetAgent, client_config

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    keys = Keys("robotarium")
    units = [f"aerial-{i}" for i in (1, 2, 3)]
    with Coordinator("robotarium", [TASKS[0]], LIBRARY, router_config([ep]), debounce_s=0.02,
                     settle_s=0.5, settle_quiet_s=0.2) as c:
        assert TASKS[0].name == "move_debris"
        agents = [FleetAgent("robotarium", aid, "aerial", AERIAL.traits, connect=[ep],
                             advertise_every_s=0).start() for aid in units]
        try:
            assert wait(lambda: sorted(c.plan.assignments) == units and
                        set(c.plan.assignments.values()) == {"move_debris"}, 30)
            seen: list[dict] = []
            with zenoh.open(client_config([ep])) as s:
                sub = s.declare_subscriber(keys.task_state("*"), lambda smp: seen.append(
                    decode(smp.payload.to_bytes(), "task_state/1")))
                assert subscribed(c._publishing or c.session, keys.task_state("survey"))

                def submit(doc: dict) -> dict:
                    reply = next(iter(s.get(keys.coordinator("tasks/submit"),
                                            payload=json.dumps(doc).encode(), timeout=10)))
                    assert reply.ok is not None, reply.err.payload.to_bytes()
                    return json.loads(reply.ok.payload.to_bytes())

                normal = {**NEW, "request_id": "p-1"}
                before = c.plan.number
                assert submit(normal)["priority"] == "normal"
                assert wait(lambda: c.plan.number > before and
                            "submitted" in (c.plan.message or {}).get("reason", "") and
                            not (c.plan.message or {}).get("improving"), 30)
                assert set(c.plan.assignments.values()) == {"move_debris"}
                assert [m["state"] for m in seen if m["task"] == "survey"] == ["queued"]
                gone = next(iter(s.get(keys.coordinator("tasks/cancel"),
                                       payload=json.dumps({"name": "survey"}).encode(),
                                       timeout=10)))
                assert gone.ok is not None
                must = {**NEW, "request_id": "p-2", "name": "rescue", "priority": "must"}
                assert submit(must)["priority"] == "must"
                assert wait(lambda: any(m["task"] == "rescue" and m["state"] == "active"
                                        for m in seen), 30)
                active = [m for m in seen if m["task"] == "rescue" and m["state"] == "active"]
                assert len(active[0]["coalition"]) == 2 and set(active[0]["coalition"]) < \
                    set(units)  # two of the units move_debris held
                assert wait(lambda: sorted(c.plan.assignments.values()) ==
                            ["move_debris", "rescue", "rescue"], 30)
                coalition = {x["task"]: x for x in c.plan.message["coalitions"]}
                assert coalition["rescue"]["met"] and not coalition["move_debris"]["met"]
                assert wait(lambda: "rescue (must" in (c.plan.message or {}).get(
                    "explanation", {}).get("summary", ""), 30), c.plan.message["explanation"]
                sub.undeclare()
        finally:
            for a in agents:
                a.close()


def test_a_priority_changed_in_the_tasks_file_replans_and_restates():
    from dataclasses import replace

    d = Driver()
    d.join()
    d.settle()
    before = len(d.plans)
    raised = (replace(TASKS[0], priority="must"), *TASKS[1:])
    d.feed(ev.TasksChanged(raised))
    assert d.core.fleet.book.tasks[TASKS[0].name].priority == "must"
    d.settle()
    assert len(d.plans) > before and "task set changed" in d.last["reason"]
