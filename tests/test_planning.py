"""The coordinator's collaborators without Zenoh: membership, election and planning are
plain objects and functions, tested here on their own."""

from __future__ import annotations

import time

import numpy as np
import pytest
from support.fake_shell import Driver
from support.fleet import FLEET, LIBRARY, TASKS

from coalition_fleet.allocation.requirements import FEAS_TOL, met, shortfall, tolerance
from coalition_fleet.allocation.solver import allocate
from coalition_fleet.coordinator import events as ev
from coalition_fleet.coordinator import planning
from coalition_fleet.coordinator.leadership import Election, candidate_session, seniority
from coalition_fleet.coordinator.membership import Agent, Membership


def robotarium_members() -> Membership:
    m = Membership.of(tuple(LIBRARY.traits))
    for aid, sp in FLEET.agents():
        m.appeared(aid)
        m.admit(Agent(aid, sp.name, dict(sp.traits)))
    return m


def test_membership_plans_only_for_available_agents():
    m = robotarium_members()
    assert len(m.planned().agents) == 13
    m.released.add("ground-1")
    m.vehicle_lost.add("aerial-1")
    m.mission_refused["aerial-2"] = ("refused", 0.0)
    assert {"ground-1", "aerial-1", "aerial-2"}.isdisjoint(m.planned().agents)
    assert m.vanished("ground-2") and "ground-2" not in m.registry.agents
    assert not m.vanished("nobody")
    counts, traits = m.team_maps()
    assert sum(counts.values()) == 9 and set(traits) == set(counts)
    # a new process under a known id is told again; the same process is not
    assert not m.restarted("ground-3", "p1") and not m.restarted("ground-3", "p1")
    assert m.restarted("ground-3", "p2")


def test_the_oldest_candidate_leads_and_a_newcomer_restamps_the_epoch():
    now = time.time_ns()
    old, young = Election(epoch=now - 2000), Election(epoch=now - 1000)
    assert seniority(old.name) < seniority(young.name)
    for e in (old, young):
        for name in (old.name, young.name):
            if e.seen(name, True):  # the other one: verified by its session's answer
                e.verified(name, candidate_session(name))
    assert old.decide() == "lead" and old.leading
    assert young.decide() is None and not young.leading
    epoch = old.epoch
    assert old.decide(joined=True) == "re-stamp" and old.epoch > epoch
    young.seen(old.name, False)  # the leader is gone
    assert young.decide() == "lead"
    elder = f"{now - 5000}-1-1"  # an even older candidate appears
    assert old.seen(elder, True) and old.decide() is None and old.leading  # not yet verified
    old.verified(elder, "1")
    assert old.decide() == "stand by" and not old.leading


def test_a_leader_does_not_restamp_while_an_older_candidate_awaits_its_answer():
    """After a healed split the standby that led sees the old leader's token first as a
    pending candidate.  Re-stamping then (CI, 2026-12-22: a third epoch from a coordinator
    about to stand by) could out-date the old leader's own re-stamp.  The re-stamp is owed
    instead: made if the older one proves a stray, dropped if it is verified."""
    now = time.time_ns()
    standby = Election(epoch=now - 1000)
    assert standby.decide() == "lead"
    epoch = standby.epoch
    elder = f"{now - 5000}-1-1"
    assert standby.seen(elder, True)
    assert standby.decide(joined=True) is None and standby.epoch == epoch and standby.owed
    standby.verified(elder, "1")
    assert standby.decide(joined=True) == "stand by" and standby.epoch == epoch
    assert not standby.owed
    leader = Election(epoch=now - 1000)  # the same, but the older token is a stray
    assert leader.decide() == "lead"
    epoch = leader.epoch
    newcomer = f"{now}-2-2"  # a younger candidate joins meanwhile: it is owed its re-stamp
    assert leader.seen(elder, True) and leader.seen(newcomer, True)
    leader.verified(newcomer, "2")
    assert leader.decide(joined=True) is None and leader.epoch == epoch
    leader.verified(elder, None)
    assert leader.decide() == "re-stamp" and leader.epoch > epoch and not leader.owed


def test_a_stray_candidate_token_cannot_take_the_lead():
    """`coordinator/candidate/0-0-0` once silenced the leader for good (issue 15)."""
    e = Election()
    for stray in ("0-0-0", "1-0-0", "abc", f"{time.time_ns() + 10**15}-1-1", "9" * 40 + "-1"):
        e.seen(stray, True)
    assert e.decide() == "lead" and e.ignored == 5 and not e.candidates


def test_a_plausible_token_counts_only_if_its_own_session_answers_for_it():
    """A stray token with a plausible, older name (nothing stands behind a token) must not
    silence the leader either: a candidate counts once a query on its key is answered by
    the session its name names."""
    now = time.time_ns()
    leader, newcomer = Election(epoch=now - 1000), Election(epoch=now)
    assert leader.decide() == "lead"
    forged = f"{now - 10**9}-4242-0"
    for e in (leader, newcomer):
        assert e.seen(forged, True)
    assert leader.decide() is None and leader.leading  # a leader leads on while it asks
    assert newcomer.decide() is None and not newcomer.leading  # a newcomer waits to know
    leader.verified(forged, None)  # nobody answered
    newcomer.verified(forged, "another-session")  # someone else answered for it
    assert leader.leading and leader.ignored == 1 and forged not in leader.candidates
    assert newcomer.ignored == 1 and newcomer.decide() == "lead"  # it is alone after all


def test_a_plan_meets_its_requirements_by_the_solver_s_own_rule():
    """Through the core, the path the daemon runs (support.fake_shell)."""
    d = Driver(node_limit=10_000)
    d.join()
    d.settle()
    record = d.plans[-1].record
    msg = record.message
    assert record.number == 1 and msg["status"] == "optimal"
    m = d.core.fleet.members
    assert set(record.assignments) | set(msg["idle"]) == set(m.registry.agents)
    team, _ = m.planned().team()
    Y = LIBRARY.requirements()
    tol = tolerance(team.Q, Y)
    for k, c in enumerate(msg["coalitions"]):
        provided = np.array([c["provided"][t] for t in LIBRARY.traits])
        required = Y[k][c["strategy"]]
        assert c["met"] == met(provided, required, tol)
        assert c["shortfall"] == dict(zip(LIBRARY.traits, shortfall(provided, required, tol)))
        assert len(c["members"]) == sum(c["counts"].values())
    # the next plan keeps agents where the allocation allows: nobody moves for nothing
    d.feed(ev.TasksChanged(tuple(reversed(TASKS))))
    d.settle()
    again = d.plans[-1]
    assert again.record.number == 2 and again.record.assignments == record.assignments
    assert not again.assignments  # nobody is told anything new
    held, tell = planning.dispatch({}, record.assignments, msg, set())
    assert set(held) == set(record.assignments) and set(tell) == set(record.assignments)


def test_a_coalition_message_says_what_is_short_by_the_plan_s_tolerance():
    """At the tolerance's edge: a trait tol/2 below its requirement is met (shortfall 0),
    one 2·tol below is short by its whole gap, and `met` says the same as the shortfalls;
    both messages are valid coalition/1 (encode checks the schema)."""
    from coalition_fleet.protocol import encode

    Q, Y = np.array([[10.0, 10.0, 1.0]]), [np.array([[10.0, 10.0, 0.5]])]
    tol = tolerance(Q, Y)
    assert tol == FEAS_TOL * 10.0
    traits = ("payload", "coverage", "speed")
    required = np.array([10.0, 10.0, 0.5])
    edge = np.array([10.0 - tol / 2, 10.0 - 2 * tol, 0.75])
    msg = planning.coalition_message(4, "lift", ["g1"], True, traits=traits, strategy=0,
                                     counts={"ground": 1}, required=required, provided=edge,
                                     tol=tol)
    assert msg["shortfall"] == {"payload": 0.0, "coverage": 10.0 - edge[1], "speed": 0.0}
    assert msg["shortfall"]["coverage"] > tol and not msg["met"]
    assert msg["required"] == dict(zip(traits, required)) and msg["provided"]["speed"] == 0.75
    assert (msg["plan"], msg["task"], msg["strategy"], msg["members"], msg["counts"],
            msg["relaxed"]) == (4, "lift", 0, ["g1"], {"ground": 1}, True)
    encode(msg)
    within = planning.coalition_message(4, "lift", ["g1"], False, traits=traits, strategy=0,
                                        counts={"ground": 1}, required=required,
                                        provided=np.array([10.0 - tol / 2] * 2 + [0.5]),
                                        tol=tol)
    assert within["met"] and set(within["shortfall"].values()) == {0.0}
    nothing = planning.coalition_message(4, "lift", [], True)  # no allocation at all
    assert nothing["strategy"] is None and "shortfall" not in nothing and "met" not in nothing
    encode(nothing)
    with pytest.raises(ValueError, match="tol"):  # no silent default tolerance
        planning.coalition_message(4, "lift", [], True, traits=traits, strategy=0,
                                   counts={}, required=required, provided=edge)


def test_an_improvement_moves_robots_only_past_the_threshold():
    m = robotarium_members()
    team, _ = m.planned().team()
    final = allocate(team.Q, team.N, LIBRARY.requirements(), "auto", None, node_limit=10_000)
    from coalition_fleet.allocation.solver import Incumbent

    worse = Incumbent(final.X, final.strategy, final.objective * 1.005 + 1e-3, final.relaxed,
                      1, 0.0)
    kept, status, moved = planning.settle(worse, final, threshold=0.5)
    assert not moved and kept.objective == worse.objective and status in ("kept", "optimal")
    better, status, moved = planning.settle(worse, final, threshold=1e-6)
    assert moved and better is final and status == "optimal"


def test_configured_species_cannot_be_taken_over_by_a_first_member_with_false_traits():
    """Issue 15, finding 3: a species' reference came from its first member, so an attacker
    joining first with fake traits got the real robots refused, again after a restart."""
    species = {sp.name: dict(sp.traits) for sp in FLEET.species}
    for _restart in range(2):  # a restarted coordinator loads the same configuration
        m = Membership.of(tuple(LIBRARY.traits), species=species)
        fake = {t: 2 * v + 1 for t, v in species["ground"].items()}
        m.appeared("ground-x")
        try:
            m.admit(Agent("ground-x", "ground", fake))
            raise AssertionError("a member with false traits was admitted")
        except ValueError as exc:
            assert "disagree with the species' reference" in str(exc)
        try:
            m.admit(Agent("ghost-1", "ghost", species["ground"]))
            raise AssertionError("an unconfigured species was admitted")
        except ValueError as exc:
            assert "not configured" in str(exc)
        for aid, sp in FLEET.agents():  # every real member is admitted
            m.appeared(aid)
            assert m.admit(Agent(aid, sp.name, dict(sp.traits)))
        assert len(m.planned().agents) == 13
        # the species' reference stays the configured one when all its members leave
        for aid, sp in FLEET.agents():
            if sp.name == "ground":
                m.vanished(aid)
        m.appeared("ground-y")
        try:
            m.admit(Agent("ground-y", "ground", fake))
            raise AssertionError("an emptied species took a false reference")
        except ValueError:
            pass


def test_variant_species_are_capped_and_a_member_beyond_the_cap_leaves_the_team():
    """Issue 15, finding 1: 1,000 robots with distinct drifting traits, each its own variant,
    took the coordinator to 23 GB; variants are capped at MAX_VARIANTS now."""
    from coalition_fleet.coordinator.membership import MAX_VARIANTS

    traits = tuple(LIBRARY.traits)
    base = dict(FLEET.species[0].traits)
    m = Membership.of(traits)
    n = MAX_VARIANTS + 5
    for i in range(n + 1):
        m.appeared(f"r-{i}")
        assert m.admit(Agent(f"r-{i}", "ground", base))
    refused = 0
    for i in range(1, n + 1):  # each member drifts to traits of its own
        drifted = {t: v * (1 + 0.01 * i) for t, v in base.items()}
        try:
            m.admit(Agent(f"r-{i}", "ground", drifted))
        except ValueError as exc:
            refused += 1
            assert f"at most {MAX_VARIANTS} are allowed" in str(exc)
            assert f"r-{i}" not in m.registry.agents  # planned without it
    assert refused == n - MAX_VARIANTS
    team, members = m.planned().team()
    assert len(team.species) == MAX_VARIANTS + 1 and sum(team.N) == MAX_VARIANTS + 1
    # back to its species' traits, a refused robot is admitted again
    assert m.admit(Agent(f"r-{n}", "ground", base))


def test_advertisements_without_presence_expire_and_stay_bounded():
    """Issue 15, finding 9: advertisements without a liveliness token were never freed (1M
    of them held 97 MiB); they wait at most WAITING_S, and at most MAX_WAITING of them."""
    from coalition_fleet.coordinator.membership import MAX_WAITING, WAITING_S

    m = Membership.of(tuple(LIBRARY.traits))
    sp = FLEET.species[0]
    m.advertised(Agent("late", sp.name, dict(sp.traits)), None, now=0.0)
    assert m.appeared("late") is not None  # its presence came in time: admitted as usual
    for i in range(MAX_WAITING + 500):
        m.advertised(Agent(f"ghost-{i}", sp.name, dict(sp.traits)), None, now=1.0)
    assert len(m.waiting) == MAX_WAITING and m.expired == 500
    assert len(m.adverts) == MAX_WAITING + 1 and len(m.holds) == MAX_WAITING + 1
    m.advertised(Agent("fresh", sp.name, dict(sp.traits)), "t", now=2.0 + WAITING_S)
    assert list(m.waiting) == ["fresh"] and set(m.adverts) == {"late", "fresh"}
    assert m.appeared("ghost-3") is None  # too late: it must advertise again


def test_a_team_holds_at_most_ten_thousand_agents():
    from coalition_fleet.coordinator.membership import MAX_AGENTS

    m = Membership.of(tuple(LIBRARY.traits))
    sp = FLEET.species[0]
    for i in range(MAX_AGENTS):
        m.registry.upsert(Agent(f"r{i}", sp.name, dict(sp.traits)))
    try:
        m.admit(Agent("one-too-many", sp.name, dict(sp.traits)))
        raise AssertionError("agent 10,001 was admitted")
    except ValueError as exc:
        assert "at most 10000 are allowed" in str(exc)
    assert m.admit(Agent("r0", sp.name, {t: v + 1 for t, v in sp.traits.items()}))  # members


def test_agents_lost_during_the_search_are_left_out_where_the_allocation_still_fits():
    """A search can run for its whole time limit while agents leave.  Its allocation stays
    optimal for the smaller team whenever that team still holds it, so the plan goes out
    to the agents still present, naming that team; where it no longer fits, the context
    is unchanged (the loss has queued a re-plan)."""
    m = robotarium_members()
    ground = dict(next(sp.traits for aid, sp in FLEET.agents() if sp.name == "ground"))
    m.appeared("ground-spare")  # one ground robot more than the tasks use
    m.admit(Agent("ground-spare", "ground", ground))
    ctx = planning.context(m.planned(), TASKS, LIBRARY, {})
    a = allocate(ctx.team.Q, ctx.team.N, ctx.Y, "auto", None, node_limit=10_000)
    used = dict(zip(ctx.team.species, a.X.sum(axis=0)))
    species, ids = "ground", ctx.members["ground"]
    assert 0 < used[species] < len(ids)
    after, _ = planning.fill(1, "t", ctx, a, a.status)
    busy = next(aid for aid in ids if aid in after)  # an assigned robot its species can spare
    smaller = planning.without(ctx, {busy}, a.X)
    assert smaller is not None and busy not in smaller.agents
    assert int(smaller.team.N[list(ctx.team.species).index(species)]) == len(ids) - 1
    after2, msg = planning.fill(2, "t", smaller, a, a.status)
    assert busy not in after2 and busy not in msg["idle"]
    assert sorted(after2.values()) == sorted(after.values())  # the same coalitions' sizes
    assert msg["team"][species] == len(ids) - 1 and msg["optimal"] == (a.status == "optimal")
    # that allocation is what a search for the smaller team proves too
    again = allocate(smaller.team.Q, smaller.team.N, ctx.Y, "auto", None, node_limit=10_000)
    assert again.status == a.status == "optimal"
    assert np.isclose(again.objective, a.objective, rtol=1e-9, atol=1e-9)
    # every robot of a species the allocation needs all of: it no longer fits
    full = next(s for s, n in used.items() if n and n == len(ctx.members[s]))
    assert planning.without(ctx, {ctx.members[full][0]}, a.X) is None
    assert planning.without(ctx, set(), a.X) is ctx
