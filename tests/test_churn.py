"""Churn and load on real Zenoh: many agents joining and leaving fast, and a thousand agents
advertising at 1 Hz.  One Zenoh session stands in for many robots (a liveliness token and an
advertisement per agent id), so a thousand agents cost one process.  Figures:
docs/reliability.md."""

from __future__ import annotations

import random
import time
from collections import Counter

import pytest
import zenoh
from support.crowd import Crowd, Watcher, crowd_process, paced_crowd_process, session_ids
from support.fleet import ARRIVAL_QUIET_S, FLEET, LIBRARY, TASKS, free_port, wait

from coalition_fleet.coordinator import Coordinator, router_config

SPECIES = {sp.name: sp.traits for sp in FLEET.species}


def check_plans(plans, crowd: Crowd, slack_s: float) -> int:
    """Each plan: one task per agent, coalitions that respect its team, and no agent lost
    more than `slack_s` before it arrived; returns how many plans were checked."""
    for at, plan in plans:
        if plan["status"] == "empty":
            continue
        members = [m for c in plan["coalitions"] for m in c["members"]]
        assert len(members) == len(set(members)), f"plan {plan['plan']}: an agent twice"
        assert set(members) == set(plan["assignments"])
        used = Counter(crowd.species[m] for m in members)
        assert all(used[s] <= plan["team"].get(s, 0) for s in used), plan["plan"]
        for m in members:  # alive when the plan left, give or take the slack
            joins = [t for t in crowd.joined[m] if t <= at]
            losses = [t for t in crowd.lost.get(m, []) if joins and t >= joins[-1]]
            assert joins, f"plan {plan['plan']} has {m}, who had not joined"
            assert not losses or losses[0] > at - slack_s, \
                f"plan {plan['plan']} still has {m}, lost {at - losses[0]:.2f} s before"
    return len(plans)


@pytest.fixture
def bus():
    ep = f"tcp/127.0.0.1:{free_port()}"
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([ep]), debounce_s=0.05,
                     settle_quiet_s=ARRIVAL_QUIET_S) as c:
        crowd, watcher = Crowd(ep, "robotarium", SPECIES), Watcher(ep, "robotarium")
        yield c, crowd, watcher
        crowd.close()
        watcher.close()


@pytest.mark.slow
def test_a_thousand_joins_and_a_thousand_losses_within_a_minute(bus):
    c, crowd, watcher = bus
    rng = random.Random(7)
    names = list(SPECIES)
    t0 = time.monotonic()
    n = 0
    while n < 1000:  # keep 20-120 agents present, joining and leaving at random
        present = sorted(crowd.tokens)
        if len(present) < 20 or (len(present) < 120 and rng.random() < 0.5):
            crowd.join(f"r{n}", rng.choice(names))
            n += 1
        else:
            crowd.leave(rng.choice(present))
        time.sleep(0.01)
    while crowd.tokens:
        crowd.leave(sorted(crowd.tokens)[0])
        time.sleep(0.01)
    for i in range(30):  # a settled team at the end
        crowd.join(f"last{i}", names[i % len(names)])
    churn_s = time.monotonic() - t0
    assert wait(lambda: len(c.registry.agents) == 30 and watcher.plans
                and set(watcher.plans[-1][1]["assignments"]) <= set(crowd.tokens)
                and sum(watcher.plans[-1][1].get("team", {}).values()) == 30, 20)
    time.sleep(0.5)
    joins = sum(map(len, crowd.joined.values()))
    losses = sum(map(len, crowd.lost.values()))
    assert joins >= 1000 and losses >= 1000
    # a plan being solved when a loss arrives may leave up to its 2 s time limit later
    checked = check_plans(list(watcher.plans), crowd, slack_s=2.5)
    # no agent holds two assignments: what each was last told is what the last plan says
    final = watcher.plans[-1][1]["assignments"]
    for aid in crowd.tokens:
        assert watcher.holding.get(aid, {}).get("task") == final.get(aid), aid
    # plans were checked, and a burst of events is planned for once, not once each
    assert checked >= 1
    assert c.plans_made < joins + losses, (c.plans_made, joins, losses, churn_s)


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


@pytest.mark.slow
def test_a_thousand_agents_advertising_at_one_hertz():
    import multiprocessing as mp

    ep = f"tcp/127.0.0.1:{free_port()}"
    ctx = mp.get_context("spawn")
    commands, replies = ctx.Queue(), ctx.Queue()
    rss0 = rss_mib()
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([ep]), debounce_s=0.05,
                     settle_quiet_s=ARRIVAL_QUIET_S) as c:
        proc = ctx.Process(target=crowd_process, args=(
            ep, "robotarium", SPECIES, [f"a{i}" for i in range(1000)], commands, replies))
        proc.start()
        try:
            assert replies.get(timeout=60) == "joined"
            assert wait(lambda: len(c.registry.agents) == 1000 and c.plan.message
                        and sum(c.plan.message.get("team", {}).values()) == 1000, 30)
            cpu0, seen0, t0 = time.process_time(), c.adverts_seen, time.monotonic()
            for _ in range(10):  # ten seconds of 1 Hz advertising
                start = time.monotonic()
                commands.put("advertise")
                assert replies.get(timeout=10) == "advertise"
                time.sleep(max(0.0, 1.0 - (time.monotonic() - start)))
            assert wait(lambda: c.adverts_seen - seen0 >= 10_000, 10)
            span = time.monotonic() - t0
            cpu_s = time.process_time() - cpu0  # the coordinator's process alone
            adverts = c.adverts_seen - seen0
            rss = rss_mib() - rss0
            latencies = []
            for i in range(5):  # losses under that load: how soon the plan leaves them out
                before = c.plan.number
                t1 = time.monotonic()
                commands.put(f"leave a{i}")
                assert wait(lambda i=i, before=before: c.plan.number > before
                            and f"a{i}" not in c.plan.assignments, 5)
                latencies.append(time.monotonic() - t1)
                assert replies.get(timeout=10).startswith("leave")
            commands.put("stop")
            proc.join(timeout=30)
        finally:
            if proc.is_alive():
                proc.kill()
    assert len(c.registry.agents) <= 995 and len(latencies) == 5
    # bounds by work, not by the clock: the CPU an advertisement costs the coordinator's
    # process (about 0.1 ms on this machine: a repeat stops at a byte comparison; 2 ms
    # would be a regression of twenty times) and the memory 1,000 agents hold (tens of MiB)
    assert cpu_s / adverts <= 2e-3, (cpu_s, adverts, span)
    assert rss <= 256, rss


@pytest.mark.slow
def test_a_thousand_paced_robots_over_two_routers_converge_and_a_loss_leaves_the_plan():
    """benchmarks/fleet.py in small: 1,000 robots re-advertising every 1-5 s from four
    sessions behind a plain router, the coordinator's embedded router connected to it.  All
    are assigned (idle ones hear a null task), and a robot lost leaves the next plan.  No
    time is asserted: the figures are in docs/reliability.md, "Ten thousand robots"."""
    import multiprocessing as mp

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(router_config([ep]))
    ctx = mp.get_context("spawn")
    commands, replies = ctx.Queue(), ctx.Queue()
    ids = session_ids("c0", 1000)
    try:
        with Coordinator("robotarium", TASKS, LIBRARY,
                         router_config([f"tcp/127.0.0.1:{free_port()}"], [ep]),
                         settle_quiet_s=ARRIVAL_QUIET_S) as c:
            proc = ctx.Process(target=paced_crowd_process, args=(
                ep, "robotarium", SPECIES, "c0", ids, commands, replies))
            proc.start()
            try:
                assert replies.get(timeout=120)[0] == "joined"

                def assigned() -> dict:
                    commands.put(("assigned", None))
                    return replies.get(timeout=60)[1]
                assert wait(lambda: c.plan.message is not None
                            and sum(c.plan.message.get("team", {}).values()) == 1000
                            and len(assigned()) == 1000, 120, step=0.5)
                lost = ids[7]
                commands.put(("leave", lost))
                replies.get(timeout=60)
                assert wait(lambda: lost not in c.plan.message["idle"]
                            and lost not in c.plan.assignments
                            and sum(c.plan.message.get("team", {}).values()) == 999, 60)
                commands.put(("stop", None))
                replies.get(timeout=60)
                proc.join(timeout=30)
            finally:
                if proc.is_alive():
                    proc.kill()
    finally:
        router.close()
