"""The fleet middleware on real Zenoh sessions over loopback (multicast scouting off)."""

from __future__ import annotations

import json
import time
from functools import partial

import msgpack
import numpy as np
import pytest
import zenoh
from coalition_agent import FleetAgent
from coalition_agent.keys import message_type
from support.fleet import (
    ARRIVAL_QUIET_S,
    FLEET,
    LIBRARY,
    ROOT,
    TASKS,
    explained,
    settled,
    start_agents,
    subscribed,
    wait,
)

from coalition_fleet.allocation.documents import load_json, validate
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.coordinator.assign import assign_agents, moved
from coalition_fleet.coordinator.membership import Agent, Registry
from coalition_fleet.fleets import FleetSpec, SpeciesSpec, TaskSpec
from coalition_fleet.protocol import MAX_PAYLOAD, Keys, encode
from coalition_fleet.simulation.fleet import SimulatedFleet


def test_agents_join_and_each_holds_a_consistent_assignment(coordinator, port):
    agents = start_agents(port)
    try:
        assert wait(lambda: settled(coordinator, agents))
        plan = coordinator.plan.message
        assert plan["status"] == "optimal" and not plan["relaxed"]
        # the coalitions published are the assignments, and they respect the team
        members = [m for co in plan["coalitions"] for m in co["members"]]
        assert len(members) == len(set(members)) == len(plan["assignments"])
        assert all(co["met"] for co in plan["coalitions"])
        assert plan["idle"] == ["mini_aerial-1"]
        assert wait(lambda: explained(coordinator))  # the explanation follows the plan
        assert "binding" in coordinator.plan.message["explanation"]["summary"]
        assert wait(lambda: all(coordinator.acks.get(a.id) for a in agents
                                if a.id in coordinator.plan.assignments))
    finally:
        for a in agents:
            a.close()


@pytest.mark.slow
def test_a_killed_agent_process_is_planned_around(coordinator, port):
    # how fast: benchmarks/bus.py (loss → new assignments), not a wall-clock bound here
    spec = FleetSpec("robotarium", FLEET.species)
    with SimulatedFleet(spec, [f"tcp/127.0.0.1:{port}"]) as sim:
        assert wait(lambda: len(coordinator.plan.assignments) == 12, timeout=20)
        victim = sorted(coordinator.plan.assignments)[0]
        n = coordinator.plan.number
        sim.kill(victim)
        assert wait(lambda: coordinator.plan.number > n and victim not in
                    coordinator.plan.assignments)
        assert victim not in coordinator.registry.agents


@pytest.mark.slow
def test_a_trait_update_moves_the_plan_and_bad_input_is_counted_not_obeyed(coordinator, port):
    agents = start_agents(port)
    try:
        assert wait(lambda: settled(coordinator, agents))
        before = dict(coordinator.plan.assignments)
        # ground robots lose their payload: debris must go to the aerial robots (strategy 0)
        n = coordinator.plan.number
        for a in agents:
            if a.species == "ground":
                a.update_traits(payload_lb=0.0)
        def all_updated() -> bool:  # a plan made after all five updates (one variant of 5)
            team = coordinator.plan.message.get("team", {})
            return any(s.startswith("ground~") and k == 5 for s, k in team.items())
        assert wait(lambda: coordinator.plan.number > n and all_updated() and coordinator.plan
                    .message["coalitions"][0]["strategy"] == 0 and settled(coordinator, agents))
        assert coordinator.plan.assignments != before
        # malformed, oversized and wrong-schema payloads: rejected, counted, plan untouched
        plan_no = coordinator.plan.number
        keys = Keys("robotarium")
        with zenoh.open(_client(port)) as s:
            assert subscribed(s, keys.agent("ground-1", "advertisement"))
            assert subscribed(s, keys.agent("ground-1", "status"))
            # BLOCK: the default (drop when the queue is full) may drop the small messages
            # behind the oversized one on a busy machine, and this test counts every one
            put = partial(s.put, congestion_control=zenoh.CongestionControl.BLOCK)
            put(keys.agent("ground-1", "advertisement"), b"\xc1not msgpack")
            put(keys.agent("ground-1", "advertisement"), b"\x00" * (MAX_PAYLOAD + 1))
            put(keys.agent("ground-1", "advertisement"),
                msgpack.packb({"schema": "advertisement/1", "id": "ground-1"}))
            put(keys.agent("ground-1", "advertisement"),  # someone else's key
                msgpack.packb({"schema": "advertisement/1", "id": "aerial-1",
                               "species": "aerial", "traits": {"aerial": 1.0}}))
            put(keys.agent("ground-1", "status"), encode(
                {"schema": "task_status/1", "agent": "ground-1", "task": "nope",
                 "state": "failed"}))
            # a robot that spells its key with another id's shard names no agent
            wrong = keys.agent("aerial-1", "advertisement").replace("/aerial-1/", "/ground-9/")
            put(wrong, msgpack.packb({"schema": "advertisement/1", "id": "ground-9",
                                      "species": "ground", "traits": {"payload_lb": 1.0}}))
            assert wait(lambda: coordinator.rejections.total >= 6)
        # the event thread has applied all six (status is answered after them), in order
        assert coordinator.plan.number == plan_no
        assert "ground-9" not in coordinator.registry.agents
        status = coordinator.status()
        assert status["rejections"]["total"] == 6
        assert any("not msgpack" in r for r in status["rejections"]["recent"])
        assert any("is no agent's key" in r for r in status["rejections"]["recent"])
    finally:
        for a in agents:
            a.close()


def test_a_refused_robot_hears_why_and_what_an_advertisement_needs(coordinator, port):
    """Issue 16, item 4: a robot whose advertisement lacked a library trait heard nothing;
    the reason was only in the coordinator's status.  Now it gets refusal/1 on its own key
    (the SDK's `refusal` and `on_refusal`), joins once it advertises what is needed, and a
    flood of bad advertisements is answered at most once a second."""
    sp = FLEET.species[0]
    lacking = {t: v for t, v in sp.traits.items() if t != "payload_lb"}
    heard: list[dict] = []
    keys = Keys("robotarium")
    with zenoh.open(_client(port)) as raw:
        on_wire: list[dict] = []
        raw.declare_subscriber(keys.agents("refusal"), lambda s: on_wire.append(
            msgpack.unpackb(s.payload.to_bytes())))
        assert subscribed(raw, keys.agent("probe", "refusal"))
        robot = FleetAgent("robotarium", "lacking-1", sp.name, lacking, advertise_every_s=0,
                           connect=[f"tcp/127.0.0.1:{port}"], on_refusal=heard.append).start()
        try:
            assert wait(lambda: heard), coordinator.status()["rejections"]
            r = heard[0]
            validate(r, "refusal")
            assert r["agent"] == "lacking-1" and "payload_lb" in r["reason"]
            assert r["traits"] == list(LIBRARY.traits) and robot.refusal == r
            assert r["epoch"] == coordinator.election.epoch
            robot.update_traits(payload_lb=sp.traits["payload_lb"])  # now it gives them all
            assert wait(lambda: robot.assignment is not None and robot.refusal is None)
            assert coordinator.plan.message["team"] == {sp.name: 1}
            # someone floods a key with bad advertisements: the coordinator rations replies
            n_before = len(on_wire)
            put = partial(raw.put, congestion_control=zenoh.CongestionControl.BLOCK)
            for i in range(200):
                put(keys.agent("flooder", "advertisement"), b"\xc1garbage %d" % i)
            assert wait(lambda: coordinator.rejections.total >= 201)
            told = [m for m in on_wire[n_before:] if m["agent"] == "flooder"]
            assert 1 <= len(told) <= 10, told  # one a second while the flood lasts, not 200
            assert all("not msgpack" in m["reason"] for m in told)
        finally:
            robot.close()


@pytest.mark.slow
def test_two_fleets_on_one_router_stay_apart(coordinator, port):
    other = Coordinator("second", TASKS, LIBRARY, _client(port),
                        settle_quiet_s=ARRIVAL_QUIET_S).start()
    small = FleetSpec("second", (SpeciesSpec("ground", 5, FLEET.species[0].traits),))
    ours = start_agents(port)
    theirs = start_agents(port, "second", small)
    try:
        assert wait(lambda: settled(coordinator, ours))
        assert wait(lambda: other.plan.message is not None and
                    sum(other.plan.message.get("team", {}).values()) == 5)
        assert set(other.registry.agents) == {f"ground-{i}" for i in range(1, 6)}
        assert len(coordinator.registry.agents) == 13
        assert other.plan.message["relaxed"]  # five ground robots cannot do it all
    finally:
        for a in ours + theirs:
            a.close()
        other.close()


def test_queryables_answer_status_plan_tasks_and_solve(coordinator, port):
    agents = start_agents(port)
    try:
        assert wait(lambda: settled(coordinator, agents))
        keys = Keys("robotarium")
        with zenoh.open(_client(port)) as s:
            def ask(leaf, payload=None):
                replies = list(s.get(keys.coordinator(leaf), payload=payload, timeout=5))
                return replies[0]
            assert json.loads(ask("status").ok.payload.to_bytes())["agents"]
            assert json.loads(ask("plan").ok.payload.to_bytes())["status"] == "optimal"
            tasks = json.loads(ask("tasks").ok.payload.to_bytes())["tasks"]
            assert [t["name"] for t in tasks] == list(LIBRARY.task_names)
            problem = load_json(ROOT / "examples" / "robotarium.json")
            res = json.loads(ask("solve", json.dumps(problem).encode()).ok.payload.to_bytes())
            assert res["status"] == "optimal"
            bad = ask("solve", b"{not json")
            assert bad.err is not None
    finally:
        for a in agents:
            a.close()


def test_a_plan_is_published_before_its_assignments_and_explained_after(coordinator, port):
    seen: list[tuple[str, int]] = []  # (message type, plan number), in arrival order
    with zenoh.open(_client(port)) as s:
        def on_sample(sample):
            tag = message_type(str(sample.key_expr))
            if tag in ("plan/1", "assignment/1", "explanation/1"):
                seen.append((tag, msgpack.unpackb(sample.payload.to_bytes())["plan"]))
        sub = s.declare_subscriber("coalition/robotarium/**", on_sample)
        assert subscribed(s, "coalition/robotarium/plan")
        agents = start_agents(port)
        try:
            assert wait(lambda: settled(coordinator, agents) and explained(coordinator))
            before = coordinator.plan.number
            agents[0].close()  # one more plan, for a fleet already assigned
            assert wait(lambda: coordinator.plan.number > before
                        and ("explanation/1", coordinator.plan.number) in seen)
        finally:
            for a in agents[1:]:
                a.close()
            sub.undeclare()
    plans = [n for tag, n in seen if tag == "plan/1"]
    assert len(plans) >= 2 and any(tag == "assignment/1" for tag, _ in seen)
    for i, (tag, n) in enumerate(seen):  # one publisher, one link: arrival order is send order
        if tag != "plan/1":
            assert ("plan/1", n) in seen[:i], f"{tag} of plan {n} came before its plan"


@pytest.mark.slow
def test_a_full_solve_worker_refuses_with_a_reason_and_the_coordinator_goes_on(coordinator,
                                                                              port):
    from coalition_fleet.paper.instances import numerical_design

    inst = numerical_design(np.random.default_rng(1), 1, S=10, U=6, M=8, P=5, n_min=20,
                            n_max=100)[0]  # fleet scale: each solve runs to its 1 s limit
    problem = {"traits": [f"t{u}" for u in range(6)], "time_limit_s": 1.0,
               "species": [{"name": f"s{k}", "count": int(n), "traits": q.tolist()}
                           for k, (q, n) in enumerate(zip(inst.Q, inst.N))],
               "tasks": [{"name": f"task{m}", "strategies": Ym.tolist()}
                         for m, Ym in enumerate(inst.Y)]}
    keys = Keys("robotarium")
    with zenoh.open(_client(port)) as s:
        pending = [s.get(keys.coordinator("solve"), payload=json.dumps(problem).encode(),
                         timeout=30) for _ in range(6)]  # one solving, two waiting, 3 more
        replies = [r for handler in pending for r in handler]
        busy = [r.err.payload.to_bytes().decode() for r in replies if r.err is not None]
        solved = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
        assert busy and all(b.startswith("busy:") and "\n" not in b for b in busy)
        assert 1 <= len(solved) <= 3 and len(busy) + len(solved) == 6
        assert all(r["status"] in ("optimal", "time_limit") for r in solved)
        status = json.loads(next(iter(s.get(keys.coordinator("status"), timeout=10)))
                            .ok.payload.to_bytes())
    assert status["rejections"]["total"] == len(busy)


def test_a_robot_obeys_no_forged_epoch_and_its_thread_survives_any_message(coordinator,
                                                                          port):
    """A forged epoch of 2**64-1 was adopted and outranked every coordinator for good, and
    an epoch of NaN stopped the SDK's thread (issue 15): both are ignored now."""
    agents = start_agents(port)
    try:
        assert wait(lambda: settled(coordinator, agents))
        crew = next(c["members"] for c in coordinator.plan.message["coalitions"]
                    if len(c["members"]) >= 2)  # the robot, and a teammate to lose
        robot, mate = (next(a for a in agents if a.id == i) for i in crew[:2])
        held = dict(robot.assignment)
        key = Keys("robotarium").agent(robot.id, "assignment")
        forged = {**held, "task": None, "plan": held["plan"] + 1}
        with zenoh.open(_client(port)) as s:
            assert subscribed(s, key)
            put = partial(s.put, congestion_control=zenoh.CongestionControl.BLOCK)
            for bad in ({**forged, "epoch": 2**64 - 1}, {**forged, "epoch": float("nan")},
                        {**forged, "epoch": time.time_ns() + 10**15}, {**forged, "plan": -1},
                        {**forged, "coalition": "everyone"}, [1, 2], b"\xc1"):
                put(key, bad if isinstance(bad, bytes) else msgpack.packb(bad))
            # the real coordinator's next plan still reaches it: its thread lives on
            n = coordinator.plan.number
            mate.close()  # its coalition changes: the robot is told
            assert wait(lambda: coordinator.plan.number > n and robot.assignment["plan"] > n)
        assert robot.assignment["epoch"] == coordinator.epoch
        assert robot._thread.is_alive()
    finally:
        for a in agents:
            a.close()


def _client(port) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


def test_registry_groups_species_and_rejects_disagreeing_members():
    r = Registry(("a", "b"))
    assert r.upsert(Agent("x1", "x", {"a": 1.0, "b": 2.0}))
    assert not r.upsert(Agent("x1", "x", {"a": 1.0, "b": 2.0}))  # same again: no change
    with pytest.raises(ValueError, match="disagree"):
        r.upsert(Agent("x2", "x", {"a": 5.0, "b": 2.0}))  # joining with other traits
    r.upsert(Agent("x3", "x", {"a": 1.0, "b": 2.0}))
    assert r.upsert(Agent("x3", "x", {"a": 0.5, "b": 2.0}))  # a member's traits change
    assert r.species_of(r.agents["x3"]).startswith("x~")
    r.remove("x3")
    with pytest.raises(ValueError, match="does not advertise"):
        r.upsert(Agent("y1", "y", {"a": 1.0}))
    with pytest.raises(ValueError, match="finite"):
        r.upsert(Agent("y1", "y", {"a": float("nan"), "b": 1.0}))
    r.upsert(Agent("y1", "y", {"a": 0.0, "b": 1.0}))
    team, members = r.team()
    assert team.species == ("x", "y") and list(team.N) == [1, 1]
    by_traits = Registry(("a",), grouping="traits")
    by_traits.upsert(Agent("p", "whatever", {"a": 1.0}))
    by_traits.upsert(Agent("q", "other", {"a": 1.0}))
    assert list(by_traits.team()[0].N) == [2]


def test_assignment_keeps_agents_where_they_are():
    members = {"g": ["g1", "g2", "g3"]}
    first = assign_agents(np.array([[2], [1]]), ["a", "b"], ["g"], members, {})
    assert sorted(first.values()) == ["a", "a", "b"]
    again = assign_agents(np.array([[1], [2]]), ["a", "b"], ["g"], members, first)
    assert len(moved(first, again)) == 1  # one robot changes task, not three
    with pytest.raises(ValueError, match="has 3"):
        assign_agents(np.array([[4], [0]]), ["a", "b"], ["g"], members, {})


def test_a_failed_task_frees_its_coalition_and_a_release_is_planned_around(coordinator, port):
    agents = start_agents(port)
    try:
        assert wait(lambda: settled(coordinator, agents))
        by_id = {a.id: a for a in agents}
        debris = [a for a, t in coordinator.plan.assignments.items() if t == "move_debris"]
        n = coordinator.plan.number
        by_id[debris[0]].report("failed", "debris too heavy")
        assert wait(lambda: coordinator.plan.number > n and "move_debris" not in
                    {c["task"] for c in coordinator.plan.message["coalitions"]})
        assert coordinator.status()["finished"] == {"move_debris": "failed"}
        assert wait(lambda: all(by_id[a].assignment["task"] != "move_debris" for a in debris))
        # an agent gives its assignment back: it is left out until its traits change
        holder = sorted(coordinator.plan.assignments)[0]
        n = coordinator.plan.number
        by_id[holder].release()
        assert wait(lambda: coordinator.plan.number > n and holder not in
                    coordinator.plan.assignments)
        assert holder in coordinator.status()["released"]
    finally:
        for a in agents:
            a.close()


def test_a_changed_task_set_is_planned_for(coordinator, port):
    agents = start_agents(port)
    try:
        assert wait(lambda: settled(coordinator, agents))
        n = coordinator.plan.number
        coordinator.set_tasks([TaskSpec("search_urban")])
        assert wait(lambda: coordinator.plan.number > n and [
            c["task"] for c in coordinator.plan.message["coalitions"]] == ["search_urban"])
        assert wait(lambda: settled(coordinator, agents))
        with pytest.raises(ValueError, match="no strategies"):
            coordinator.set_tasks([TaskSpec("cook_dinner")])
    finally:
        for a in agents:
            a.close()


def test_one_member_whose_traits_change_is_planned_as_its_own_variant(coordinator, port):
    agents = start_agents(port)
    try:
        assert wait(lambda: settled(coordinator, agents))
        n = coordinator.plan.number
        next(a for a in agents if a.id == "ground-1").update_traits(payload_lb=0.0)
        assert wait(lambda: coordinator.plan.number > n and any(
            s.startswith("ground~") for s in coordinator.plan.message.get("team", {})))
        team = coordinator.plan.message["team"]
        assert team["ground"] == 4 and sum(v for s, v in team.items()
                                           if s.startswith("ground~")) == 1
        assert all(c["met"] or c["relaxed"] for c in coordinator.plan.message["coalitions"])
    finally:
        for a in agents:
            a.close()


@pytest.mark.slow
def test_restarts_of_the_coordinator_or_of_an_agent_leave_nobody_with_a_stale_task(port):
    cfg = router_config([f"tcp/127.0.0.1:{port}"])
    first = Coordinator("robotarium", TASKS, LIBRARY, cfg, debounce_s=0.02,
                        settle_quiet_s=ARRIVAL_QUIET_S).start()
    agents = []
    try:
        agents = start_agents(port)
        assert wait(lambda: settled(first, agents))
        first.close()
        # agents reconnect to the new router on the same port by themselves
        second = Coordinator("robotarium", [TaskSpec("search_urban")], LIBRARY,
                             router_config([f"tcp/127.0.0.1:{port}"]), debounce_s=0.02,
                             settle_quiet_s=ARRIVAL_QUIET_S).start()
        try:
            def readvertise():  # what the periodic advertisement does, once reconnected
                for a in agents:
                    a.advertise()
                time.sleep(0.2)
                return settled(second, agents)
            assert wait(readvertise, timeout=15)
            held = {a.id: (a.assignment or {}).get("task") for a in agents}
            assert set(held.values()) <= {"search_urban", None}
            # the same id in a new process, while the old one is still closing
            old = next(a for a in agents if held[a.id] == "search_urban")
            new = FleetAgent("robotarium", old.id, old.species, old.traits,
                             connect=[f"tcp/127.0.0.1:{port}"], advertise_every_s=0).start()
            old.close()
            agents[agents.index(old)] = new
            assert wait(lambda: (new.assignment or {}).get("task") ==
                        second.plan.assignments.get(new.id), timeout=5)
        finally:
            second.close()
    finally:
        for a in agents:
            a.close()


@pytest.mark.slow
def test_every_queryable_reply_validates_at_start_up_during_plans_and_after_a_restart(port):
    """Issue 16, item 3: the status reply had no schema, and before the first plan the plan
    reply broke plan.schema.json.  Each answer validates now (or is an error reply)."""
    from coalition_fleet.allocation.documents import validate

    keys = Keys("robotarium")
    kinds = {"status": "status", "plan": "plan", "tasks": "task-set",
             "strategies": "strategies"}

    def check_all(s) -> dict[str, bool]:
        answered = {}
        for leaf, kind in kinds.items():
            reply = next(iter(s.get(keys.coordinator(leaf), timeout=10)))
            if reply.ok is None:  # only the plan, before there is one
                assert leaf == "plan" and "no plan yet" in reply.err.payload.to_bytes().decode()
                answered[leaf] = False
                continue
            validate(json.loads(reply.ok.payload.to_bytes()), kind)
            answered[leaf] = True
        return answered

    for _restart in range(2):
        with Coordinator("robotarium", TASKS, LIBRARY, router_config([f"tcp/127.0.0.1:{port}"]),
                         debounce_s=0.02,
                         settle_quiet_s=ARRIVAL_QUIET_S) as c, zenoh.open(_client(port)) as s:
            assert wait(lambda: bool(list(s.get(keys.coordinator("status"), timeout=2))))
            check_all(s)  # at start-up
            agents = start_agents(port)
            try:
                assert wait(lambda c=c: c.plan.number > 0)
                check_all(s)  # while plans are made
                assert wait(lambda c=c, agents=agents: settled(c, agents))
                assert all(check_all(s).values())
            finally:
                for a in agents:
                    a.close()


def test_a_stray_plausible_candidate_token_does_not_silence_the_leader(coordinator, port):
    """Issue 15, finding 5: a liveliness token on `coordinator/candidate/<older name>`
    silenced the leader.  Only a candidate whose own session answers for it counts."""
    keys = Keys("robotarium")
    assert wait(lambda: coordinator.leading)
    forged = f"{coordinator.epoch - 10**9}-{'ab' * 16}-0"  # older, plausible, and hollow
    with zenoh.open(_client(port)) as s:
        token = s.liveliness().declare_token(keys.coordinator(f"candidate/{forged}"))
        assert wait(lambda: coordinator.status()["ignored_candidates"] >= 1, 10)
        assert coordinator.leading and forged not in coordinator.candidates
        token.undeclare()
