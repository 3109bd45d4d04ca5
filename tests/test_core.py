"""The coordinator's functional core with a fake clock and no Zenoh (coordinator/core.py).

The core takes typed events and returns typed commands; `support.fake_shell.Driver` plays the
daemon around it (a fake clock, the real solver, node-bounded).  The plans checked here are
what the daemon publishes: the same core runs there.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support.fake_shell import CONFIG, ROBOTS, WALL0, Driver, advert

from coalition_fleet.coordinator import commands as cmd
from coalition_fleet.coordinator import events as ev


def test_a_new_leader_waits_for_the_team_then_plans_for_all_of_it():
    d = Driver()
    assert isinstance(d.commands[0], cmd.Lead)
    d.join()
    d.advance(0.5)  # within the quiet time: no search yet
    assert not any(isinstance(c, cmd.Solve) for c in d.commands)
    d.advance(0.6)
    assert [c for c in d.commands if isinstance(c, cmd.Solve)]
    d.search()
    msg = d.last
    assert msg["status"] == "optimal" and all(co["met"] for co in msg["coalitions"])
    assert set(msg["assignments"]) | set(msg["idle"]) == {a for a, _ in ROBOTS}
    told = {a for a, _ in d.plans[-1].assignments}
    assert told == {a for a, _ in ROBOTS}  # a new leader tells everyone, idle ones too


def test_a_loss_replans_without_the_robot_and_tells_only_those_whose_work_changed():
    d = Driver()
    d.join()
    d.settle()
    before = d.last["assignments"]
    victim = sorted(before)[0]
    d.feed(ev.Presence(victim, False))
    assert [c for c in d.commands if isinstance(c, cmd.Detach) and c.agent == victim]
    d.settle()
    msg = d.last
    assert victim not in msg["assignments"] and victim not in msg["idle"]
    assert "lost" in msg["reason"]
    told = {a for a, _ in d.plans[-1].assignments}
    changed = {a for a in set(before) | set(msg["assignments"])
               if before.get(a) != msg["assignments"].get(a)}
    assert changed <= told and victim in told or victim not in before


def test_a_restarted_robot_is_told_again_and_a_trait_change_replans():
    d = Driver()
    d.join()
    d.settle()
    aid, sp = ROBOTS[0]
    n = len(d.plans)
    d.feed(advert(aid, sp, session="s2"))  # the same id in a new process
    d.settle()
    assert len(d.plans) == n + 1 and aid in {a for a, _ in d.plans[-1].assignments}
    assert "restarted" in d.last["reason"]
    drained = {t: v / 2 for t, v in sp.traits.items()}
    d.feed(advert(aid, sp, session="s2", traits=drained))
    d.settle()
    assert "changed traits" in d.last["reason"]
    assert any("~" in s for s in d.last["team"])  # a variant species


def test_a_periodic_repeat_is_not_applied_twice():
    d = Driver()
    d.join()
    d.settle()
    n = len(d.plans)
    aid, sp = ROBOTS[0]
    d.feed(advert(aid, sp))
    d.settle()
    assert len(d.plans) == n


def test_a_refused_advertisement_is_answered_rationed_and_counted():
    d = Driver()
    aid, sp = ROBOTS[0]
    d.feed(ev.Presence(aid, True))
    bad = {t: -1.0 for t in sp.traits}
    for _ in range(3):
        d.feed(advert(aid, sp, traits=bad))
    refusals = [c for c in d.commands if isinstance(c, cmd.Refuse)]
    assert len(refusals) == 1 and refusals[0].agent == aid  # once a second at most
    assert "outside" in refusals[0].message["reason"]
    assert d.core.fleet.rejections.total == 3
    d.advance(6.0)
    d.feed(advert(aid, sp, traits=bad))
    assert len([c for c in d.commands if isinstance(c, cmd.Refuse)]) == 2


def test_the_budget_publishes_the_best_so_far_and_a_better_allocation_follows():
    d = Driver(node_limit=2000)
    d.join()
    d.advance(1.1)
    ticket = max(d.searches)
    d.search(ticket, first_only=True)
    assert not d.plans  # the budget is not spent: the search may still prove
    d.advance(0.3)
    assert d.last["status"] == "improving" and d.last["improving"]
    first = d.plans[-1].record.number
    d.search(ticket)  # the search ends
    assert d.plans[-1].record.number == first + 1
    assert d.last["status"] in ("optimal", "kept") and not d.last["improving"]
    assert any(isinstance(c, cmd.Explain) for c in d.commands)


def test_a_search_that_ends_within_the_budget_goes_out_at_once_as_final():
    d = Driver()
    d.join()
    d.advance(1.1)
    d.search()
    assert d.last["status"] == "optimal" and len(d.plans) == 1


def test_a_robot_lost_during_the_search_is_left_out_of_its_plan():
    d = Driver()
    d.join()
    d.advance(1.1)
    ticket = max(d.searches)
    d.feed(ev.Presence(ROBOTS[-1][0], False))  # the team changes under the search
    d.search(ticket)
    for p in d.plans:
        assert ROBOTS[-1][0] not in p.record.message["assignments"]
    d.settle()
    assert ROBOTS[-1][0] not in d.last["idle"]


def test_an_older_coordinator_takes_the_lead_and_this_one_stands_by_silently():
    d = Driver()
    d.join()
    d.settle()
    older = f"{int((WALL0 - 60) * 1e9)}-other-1"
    out = d.feed(ev.CandidateSeen(older, True))
    assert [c for c in out if isinstance(c, cmd.Verify) and c.name == older]
    out = d.feed(ev.CandidateVerified(older, "other"))
    assert [c for c in out if isinstance(c, cmd.StandBy)]
    n = len(d.plans)
    d.feed(ev.Presence(ROBOTS[0][0], False))
    d.settle()
    assert len(d.plans) == n and not d.core.leading  # a standby publishes nothing
    d.feed(ev.CandidateSeen(older, False))  # it went: this one leads again
    assert d.core.leading
    d.settle()
    assert len(d.plans) == n + 1


def test_a_standby_takes_the_leader_s_task_reports_as_news_not_as_bad_input():
    """Issue 35: a standby counted every task_status/1 of the leader's plan as a rejection
    (it holds no plan), some 4 a second beside the Robotarium team (~184 in 50 s).  Reports on
    a task it does not know are still bad input."""
    d = Driver()
    older = f"{int((WALL0 - 60) * 1e9)}-other-1"
    d.feed(ev.CandidateSeen(older, True))
    d.feed(ev.CandidateVerified(older, "other"))
    assert not d.core.leading
    d.join()
    d.settle()
    assert not d.plans  # it made no plan: the leader's robots hold the leader's tasks
    tasks = [t.name for t in d.core.fleet.tasks]
    assignments = {aid: tasks[i % len(tasks)] for i, (aid, _) in enumerate(ROBOTS)}
    for _ in range(50):  # the leader's robots at work
        for aid, task in assignments.items():
            d.feed(ev.Reported(aid, {"schema": "task_status/1", "agent": aid, "task": task,
                                     "state": "underway", "progress": 0.5}))
    assert d.core.fleet.rejections.total == 0, d.core.fleet.rejections.counts
    aid = next(iter(assignments))
    d.feed(ev.Reported(aid, {"schema": "task_status/1", "agent": aid, "task": "nonsense",
                             "state": "underway"}))
    assert d.core.fleet.rejections.total == 1


def test_a_younger_coordinator_makes_the_leader_restamp_and_tell_everyone():
    d = Driver()
    d.join()
    d.settle()
    epoch = d.core.election.epoch
    younger = f"{int((WALL0 + 50) * 1e9)}-young-1"
    d.feed(ev.CandidateSeen(younger, True))
    d.t += 1.0
    d.feed(ev.CandidateVerified(younger, "young"))
    assert d.core.leading and d.core.election.epoch > epoch
    d.settle()
    told = dict(d.plans[-1].assignments)
    assert set(told) == {a for a, _ in ROBOTS}  # idle ones too
    assert {m["epoch"] for m in told.values()} == {d.core.election.epoch}


def test_an_unverified_candidate_changes_nothing():
    d = Driver()
    stray = f"{int((WALL0 - 60) * 1e9)}-stray-1"
    d.feed(ev.CandidateSeen(stray, True))
    d.feed(ev.CandidateVerified(stray, "somebody-else"))
    assert d.core.leading and d.core.election.ignored == 1


def test_a_released_assignment_and_a_completed_task_replan():
    d = Driver()
    d.join()
    d.settle()
    aid, task = sorted(d.last["assignments"].items())[0]
    epoch = d.core.election.epoch
    d.feed(ev.Acked(aid, {"schema": "ack/1", "agent": aid, "epoch": epoch,
                          "plan": d.last["plan"], "task": task, "state": "released"}))
    d.settle()
    assert aid not in d.last["assignments"] and "released" in d.last["reason"]
    other, task2 = sorted(d.last["assignments"].items())[0]
    d.feed(ev.Reported(other, {"schema": "task_status/1", "agent": other, "task": task2,
                               "state": "completed"}))
    d.settle()
    assert task2 not in {co["task"] for co in d.last["coalitions"]}
    assert d.core.fleet.finished == {task2: "completed"}
    bad = d.core.handle(ev.Reported(other, {"schema": "task_status/1", "agent": other,
                                            "task": "nonsense", "state": "underway"}),
                        d.t, d.wall)
    assert not bad and d.core.fleet.rejections.total == 1


def test_a_vehicle_lost_is_planned_around_and_a_refused_mission_is_retried():
    d = Driver()
    aerial = [(a, sp) for a, sp in ROBOTS if sp.name == "aerial"]
    ground = [(a, sp) for a, sp in ROBOTS if sp.name != "aerial"]
    d.join(ground)
    for i, (aid, sp) in enumerate(aerial):
        d.feed(ev.Presence(aid, True))
        d.feed(advert(aid, sp, mavlink={"system": 10 + i, "component": 1,
                                        "endpoint": f"udpout:127.0.0.1:{14600 + i}"}))
    attached = {c.agent for c in d.commands if isinstance(c, cmd.Attach)}
    assert attached == {a for a, _ in aerial}
    d.settle()
    assert [c for c in d.commands if isinstance(c, cmd.Mission)]
    from coalition_fleet.mavlink.bridge import MissionEvent

    gone = aerial[0][0]
    d.feed(ev.VehicleNews(MissionEvent(gone, "lost", detail="no heartbeat"), {}))
    d.settle()
    assert gone not in d.last["assignments"] and gone in d.core.fleet.members.vehicle_lost
    d.feed(ev.VehicleNews(MissionEvent(gone, "online"), {}))
    d.settle()
    held = d.last["assignments"]
    unit = next((a for a, _ in aerial if a in held), None)
    if unit is not None:
        d.feed(ev.VehicleNews(MissionEvent(unit, "refused", task=held[unit],
                                           result="MAV_MISSION_DENIED"), {}))
        d.settle()
        assert unit not in d.last["assignments"]
        d.advance(CONFIG.refusal_retry_s + 1)
        d.settle()
        assert "trying its vehicle again" in d.last["reason"]


def test_the_same_vehicle_cannot_be_two_agents():
    d = Driver()
    (a, sp), (b, _) = [(x, s) for x, s in ROBOTS if s.name == "aerial"][:2]
    mav = {"system": 7, "component": 1, "endpoint": "127.0.0.1:14700"}
    for aid in (a, b):
        d.feed(ev.Presence(aid, True))
        d.feed(advert(aid, sp, mavlink=mav))
    assert a in d.core.fleet.members.registry.agents
    assert b not in d.core.fleet.members.registry.agents
    assert any("already agent" in r for r in d.core.fleet.rejections.recent)


# ---------------------------------------------------------------------- properties
EVENTS = st.lists(st.tuples(
    st.sampled_from(["join", "leave", "advert", "drain", "tick", "search", "first",
                     "release", "restart"]),
    st.integers(0, len(ROBOTS) - 1),
    st.floats(0.0, 2.0)), min_size=1, max_size=40)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(EVENTS)
def test_random_event_sequences_keep_the_plan_s_invariants(script):
    """No robot in two coalitions, no plan names an absent robot, plan numbers only grow
    (Driver.check, on every plan); and once the fleet is quiet, every present, accepted
    robot is either assigned or listed idle."""
    d = Driver(node_limit=150)
    for what, i, dt in script:
        aid, sp = ROBOTS[i]
        if what == "join":
            d.feed(ev.Presence(aid, True))
            d.feed(advert(aid, sp))
        elif what == "leave":
            d.feed(ev.Presence(aid, False))
        elif what == "advert":
            d.feed(advert(aid, sp))
        elif what == "drain":
            d.feed(advert(aid, sp, traits={t: v * 0.5 for t, v in sp.traits.items()}))
        elif what == "restart":
            d.feed(advert(aid, sp, session=f"s{i}{dt}"))
        elif what == "release":
            held = d.core.planner.held(aid)
            d.feed(ev.Acked(aid, {"schema": "ack/1", "agent": aid, "state": "released",
                                  "epoch": d.core.election.epoch, "plan": 1, "task": held}))
        elif what in ("search", "first") and d.searches:
            ticket = max(d.searches)
            if what == "first" and d.searches[ticket][0]:
                d.search(ticket, first_only=True)
            else:
                d.search(ticket)
        d.advance(dt)
    d.settle()
    m = d.core.fleet.members
    accepted = {a for a in m.registry.agents if m.available(a)}
    if d.plans:
        msg = d.last
        assert accepted == set(msg["assignments"]) | set(msg["idle"])
    else:
        assert not accepted
    numbers = [p.record.number for p in d.plans]
    assert numbers == sorted(set(numbers))
    assert np.all(np.diff(numbers) > 0) if len(numbers) > 1 else True


def test_the_configuration_is_checked_once_and_the_cli_takes_its_defaults_from_it():
    import pytest

    from coalition_fleet.cli import build_parser
    from coalition_fleet.coordinator.config import CoordinatorConfig

    with pytest.raises(ValueError, match="planning_budget_s = 0.0 is outside its range"):
        CoordinatorConfig(planning_budget_s=0.0)
    with pytest.raises(ValueError, match="settle_quiet_s"):
        CoordinatorConfig(settle_s=1.0, settle_quiet_s=2.0)
    with pytest.raises(ValueError, match="grouping"):
        CoordinatorConfig(grouping="colour")
    args = build_parser().parse_args(["coordinator", "--tasks", "t", "--strategies", "s"])
    default = CoordinatorConfig()
    assert (args.grouping, args.mavlink_lost_after, args.planning_budget,
            args.improve_threshold, args.settle, args.settle_quiet) == (
        default.grouping, default.mavlink_lost_after_s, default.planning_budget_s,
        default.improve_threshold, default.settle_s, default.settle_quiet_s)
