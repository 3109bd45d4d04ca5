"""Durable tasks (docs/protocol.md, "Durable tasks"): the task book survives a fail-over and a
restart, kept on the bus by the standbys and the recorder; the book is a queue the allocator
plans 32 tasks of at a time; `coalition-fleet log tasks` reads each task's life back.

The core with a fake clock first (two cores: a leader and its standby), then real
coordinators, SIGKILLed right after a submit, on a loopback bus with real robots and a real
recorder writing a real MCAP file.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest
import zenoh
from coalition_agent import FleetAgent, client_config
from support.fake_shell import Driver
from support.fleet import FLEET, LIBRARY, TASKS, free_port, wait
from test_reliability import coordinator_process, files, router  # noqa: F401 (fixtures)
from test_task_service import NEW, answers, states

from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.coordinator import commands as cmd
from coalition_fleet.coordinator import events as ev
from coalition_fleet.coordinator.task_book import MAX_LIVE_TASKS, TaskBook
from coalition_fleet.logs.recorder import Recorder
from coalition_fleet.logs.tasks import task_lives
from coalition_fleet.protocol import Keys, decode, encode

KEYS = Keys("robotarium")


def books(d: Driver) -> list[dict]:
    return [dict(c.message) for c in d.commands if isinstance(c, cmd.PublishBook)]


# ---------------------------------------------------------------------- the core
def test_the_book_goes_out_before_the_answer_and_a_standby_that_takes_over_plans_it():
    leader = Driver()
    leader.join()
    leader.settle()
    out = leader.feed(ev.TaskSubmitted(NEW, "q1", "alice"))
    kinds = [type(c) for c in out]
    assert cmd.PublishBook in kinds and kinds.index(cmd.PublishBook) < kinds.index(cmd.Answer)
    book = books(leader)[-1]
    decode(encode(book), "task_book/1")  # the schema holds it
    survey = next(t for t in book["tasks"] if t["task"] == "survey")
    assert survey["requester"] == "alice" and survey["strategies"] == NEW["strategies"]
    standby = Driver(lead=False)
    standby.join()
    standby.feed(ev.BookHeard(book))
    assert "survey" in {t.name for t in standby.core.fleet.tasks}
    standby.feed(ev.BookHeard({**book, "tasks": []}))  # older or equal: ignored
    assert "survey" in standby.core.fleet.book.tasks
    # the leader is gone: the standby leads (later: its epoch is newer), plans the
    # requested task with its strategies
    standby.t = leader.t + 10.0
    standby.feed(ev.Started())
    standby.settle()
    assert "survey" in standby.last["assignments"].values()
    # the requester, unsure, asks again with the same id: the same task, not a second one
    standby.feed(ev.TaskSubmitted(NEW, "q2", "alice"))
    again = answers(standby)[-1]
    assert again.error is None and again.document["request_id"] == NEW["request_id"]
    assert states(standby, "survey")[-1] == "active" and len(standby.core.fleet.book.tasks) \
        == len(TASKS) + 1
    # its first book, as the new leader, is newer than the old leader's
    mine = books(standby)[0]
    assert (mine["epoch"], mine["seq"]) > (book["epoch"], book["seq"])


def test_the_book_is_a_queue_planned_32_tasks_at_a_time_by_priority_then_age():
    d = Driver()
    d.join()
    d.settle()
    for k in range(40):
        d.t += 0.2  # apart in age, and under the rate
        d.feed(ev.TaskSubmitted({**NEW, "request_id": f"q{k}", "name": f"t{k:02}"}, "q",
                                f"r{k}"))
    assert all(a.error is None for a in answers(d))
    d.settle()
    planned = {t.name for t in d.core.fleet.active_tasks()}
    assert len(planned) == 32 and {t.name for t in TASKS} <= planned  # the file's are oldest
    waiting = [t for t in d.core.fleet.book.tasks.values() if t.why.startswith("waiting")]
    assert {t.name for t in waiting} == {f"t{k:02}" for k in range(32 - len(TASKS), 40)}
    assert all(t.state == "queued" for t in waiting)
    # one ends: the oldest waiting task moves up
    d.feed(ev.TaskCancelRequested({"name": "t00"}, "q"))
    d.settle()
    assert f"t{32 - len(TASKS):02}" in {t.name for t in d.core.fleet.active_tasks()}
    assert MAX_LIVE_TASKS >= 256


def test_a_book_round_trips_through_its_document():
    d = Driver()
    d.feed(ev.TaskSubmitted(NEW, "q1", "alice"))
    d.feed(ev.TaskCancelRequested({"name": TASKS[0].name}, "q2"))
    doc = d.core.fleet.book.document(7, 3, "me")
    copy = TaskBook.from_document(decode(encode(doc), "task_book/1"))
    assert copy.tasks == d.core.fleet.book.tasks
    assert list(copy.ended) == [TASKS[0].name] and copy.requests["r-1"] == "survey"


# ---------------------------------------------------------------------- on the bus
def submit(endpoint: str, doc: dict, requester: str = "ops") -> dict:
    with zenoh.open(client_config([endpoint])) as s:
        reply = next(iter(s.get(KEYS.coordinator(f"tasks/submit/{requester}"),
                                payload=json.dumps(doc).encode(), timeout=10)))
    assert reply.ok is not None, reply.err.payload.to_bytes()
    return json.loads(reply.ok.payload.to_bytes())


def book_of(c: Coordinator) -> list[str]:
    return [t["task"] for t in c.status()["task_book"] if t["state"] in ("queued", "active")]


@pytest.fixture
def robots(router):  # noqa: F811
    agents = [FleetAgent("robotarium", aid, sp.name, sp.traits, connect=[router]).start()
              for aid, sp in FLEET.agents()]
    yield agents
    for a in agents:
        a.close()


def holding(agents, task: str) -> list[str]:
    return [a.id for a in agents if (a.assignment or {}).get("task") == task]


@pytest.mark.slow
def test_a_leader_killed_right_after_a_submit_loses_and_doubles_nothing(
        router, files, robots):  # noqa: F811
    first = coordinator_process(files, router)
    standby = None
    try:
        assert wait(lambda: sum(bool(holding(robots, t.name)) for t in TASKS) > 0, 30)
        standby = Coordinator("robotarium", TASKS, LIBRARY,
                              router_config([f"tcp/127.0.0.1:{free_port()}"], [router]),
                              debounce_s=0.02).start()
        assert wait(lambda: len(standby.candidates) == 2 and not standby.leading, 10)
        task = submit(router, NEW)
        first.send_signal(signal.SIGKILL)  # right after the answer
        first.wait(timeout=10)
        assert task["state"] == "queued" and task["request_id"] == NEW["request_id"]
        assert wait(lambda: standby.leading, 15)
        assert book_of(standby).count("survey") == 1
        assert wait(lambda: len(holding(robots, "survey")) > 0, 30)  # planned, by the standby
        again = submit(router, NEW)  # the same request id: the same task
        assert again["task"] == "survey" and again["submitted"] == task["submitted"]
        assert book_of(standby).count("survey") == 1
    finally:
        if standby is not None:
            standby.close()
        if first.poll() is None:
            first.kill()
            first.wait()


@pytest.mark.slow
def test_a_sole_coordinator_restarted_recovers_its_book_from_the_recorder_and_the_log_tells(
        router, files, robots, tmp_path):  # noqa: F811
    log = tmp_path / "fleet.mcap"
    session = zenoh.open(client_config([router]))
    recorder = Recorder(session, "robotarium", log).start()
    first = coordinator_process(files, router)
    second = None
    try:
        assert wait(lambda: sum(bool(holding(robots, t.name)) for t in TASKS) > 0, 30)
        submit(router, NEW)
        assert wait(lambda: len(holding(robots, "survey")) > 0, 30)
        assert wait(lambda: any(t["task"] == "survey" for t in
                                (recorder.last(KEYS.book) or {}).get("tasks", [])), 10)
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        second = coordinator_process(files, router)
        with zenoh.open(client_config([router])) as s:
            def status() -> dict | None:
                for r in s.get(KEYS.coordinator("status"), timeout=5):
                    if r.ok is not None:
                        return json.loads(r.ok.payload.to_bytes())
                return None
            assert wait(lambda: (st := status()) is not None and st.get("role") == "leader"
                        and any(t["task"] == "survey" and t["state"] == "active"
                                for t in st["task_book"]), 30)
        cancel = subprocess.run(
            [sys.executable, "-m", "coalition_fleet.cli", "task", "cancel", "survey",
             "--fleet", "robotarium", "--connect", router, "--requester", "ops"],
            capture_output=True, text=True, timeout=120)
        assert cancel.returncode == 0 and "cancelled" in cancel.stdout, cancel.stderr
        assert wait(lambda: (recorder.last(KEYS.task_state("survey")) or {}).get("state")
                    == "cancelled", 10)
    finally:
        for p in (first, second):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGKILL)
                p.wait()
        recorder.close()
        session.close()
    lives = {life.task: life for life in task_lives(log)}
    survey = lives["survey"]
    assert survey.requester == "ops" and survey.source == "request"
    assert survey.states[0] == "queued" and "active" in survey.states
    assert survey.state == "cancelled" and survey.waited_s >= 0 and survey.ran_s > 0
    out = subprocess.run([sys.executable, "-m", "coalition_fleet.cli", "log", "tasks", str(log)],
                         capture_output=True, text=True, timeout=120,
                         env={**__import__("os").environ, "COLUMNS": "200"})
    assert out.returncode == 0, out.stderr
    assert "survey" in out.stdout and "cancelled" in out.stdout and "ops" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "coalition_fleet.cli", "log", "tasks",
                          str(files / "tasks.toml")], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
