"""Faults survived, on real Zenoh: coordinators SIGKILLed and restarted, a second coordinator
started by mistake, a router in between that restarts.  Figures: docs/reliability.md."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from coalition_agent import FleetAgent
from support.fleet import FLEET, LIBRARY, TASKS, free_port, listening, wait

from coalition_fleet.allocation.documents import library_document
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.fleets import FleetSpec
from coalition_fleet.simulation.fleet import SimulatedFleet


@pytest.fixture
def router():
    """A plain Zenoh router the fleet meets at, so no coordinator is the network."""
    port = free_port()
    s = zenoh.open(router_config([f"tcp/127.0.0.1:{port}"]))
    yield f"tcp/127.0.0.1:{port}"
    s.close()


@pytest.fixture
def files(tmp_path):
    (tmp_path / "tasks.toml").write_text("".join(f'[[task]]\nname = "{t.name}"\n'
                                                 for t in TASKS))
    (tmp_path / "strategies.json").write_text(json.dumps(library_document(LIBRARY)))
    return tmp_path


def coordinator_process(files, router: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "coalition_fleet.cli", "coordinator", "--fleet", "robotarium",
         "--tasks", str(files / "tasks.toml"), "--strategies", str(files / "strategies.json"),
         "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", router],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def held(agents) -> dict[str, tuple]:
    return {a.id: (a.assignment or {}).get("task") for a in agents}


def planned(agents) -> bool:
    """Settled on one coordinator's plan, with the Robotarium team's 12 assignments."""
    return settled(agents) and sum(t is not None for t in held(agents).values()) == 12


def epochs(agents) -> set[int]:
    return {(a.assignment or {}).get("epoch") for a in agents}


def settled(agents) -> bool:
    """Every agent holds an assignment of one and the same coordinator epoch."""
    return all(a.assignment is not None for a in agents) and len(epochs(agents)) == 1


@pytest.fixture
def fleet(router):
    agents = [FleetAgent("robotarium", aid, sp.name, sp.traits, connect=[router]).start()
              for aid, sp in FLEET.agents()]
    yield agents
    for a in agents:
        a.close()


@pytest.mark.slow
def test_a_second_coordinator_stands_by_then_takes_over_a_sigkilled_leader_keeping_the_plan(
        router, files, fleet):
    first = coordinator_process(files, router)
    try:
        assert wait(lambda: planned(fleet), 20)
        plan = held(fleet)
        # started by mistake: it stands by, publishes nothing, and the fleet keeps one plan
        standby = Coordinator("robotarium", TASKS, LIBRARY,
                              router_config([f"tcp/127.0.0.1:{free_port()}"], [router]),
                              debounce_s=0.02).start()
        try:
            assert wait(lambda: len(standby.candidates) == 2 and not standby.leading, 5)
            assert wait(lambda: len(standby.registry.agents) == 13, 5)  # it follows the bus
            time.sleep(1.0)
            assert standby.plans_made == 0 and held(fleet) == plan
            assert standby.epoch not in epochs(fleet)
            # the leader dies: the standby leads within the settle time, keeping everyone
            first.send_signal(signal.SIGKILL)
            first.wait(timeout=10)
            t0 = time.monotonic()
            assert wait(lambda: standby.leading and epochs(fleet) == {standby.epoch}, 15)
            takeover = time.monotonic() - t0
            assert held(fleet) == plan  # no needless reassignment
            print(f"\ntakeover after SIGKILL: {takeover:.3f} s")  # a figure, not a bound
            # a coordinator restarted beside it is younger: it stands by in turn
            again = coordinator_process(files, router)
            try:
                assert wait(lambda: len(standby.candidates) == 2, 15)
                time.sleep(1.0)
                assert standby.leading and epochs(fleet) == {standby.epoch}
                assert held(fleet) == plan
            finally:
                again.terminate()
                again.wait(timeout=10)
        finally:
            standby.close()
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()


@pytest.mark.slow
def test_a_sigkilled_coordinator_restarted_rebuilds_the_team_and_restores_the_plan(
        router, files, fleet):
    first = coordinator_process(files, router)
    try:
        assert wait(lambda: planned(fleet), 20)
        plan, old = held(fleet), epochs(fleet)
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        t0 = time.monotonic()
        second = coordinator_process(files, router)
        try:
            assert wait(lambda: settled(fleet) and epochs(fleet) != old, 20)
            restored = time.monotonic() - t0
            assert held(fleet) == plan, "a restart must not move agents"
            print(f"\nrestart to plan restored: {restored:.3f} s")
        finally:
            second.terminate()
            second.wait(timeout=10)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()


@pytest.mark.slow
def test_a_restarted_coordinator_with_its_own_router_plans_first_for_the_whole_fleet(files):
    """Issue 15, finding 8: with the embedded router, robots reconnect one by one after a
    restart, the "everyone present has advertised" check passed early, first plans covered
    1-4 of 10-12 robots, and robots were sent one task and then another 0.1-0.3 s later."""
    ep = f"tcp/127.0.0.1:{free_port()}"

    def coordinator() -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-m", "coalition_fleet.cli", "coordinator", "--fleet",
             "robotarium", "--tasks", str(files / "tasks.toml"), "--strategies",
             str(files / "strategies.json"), "--listen", ep],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    told: dict[str, list[tuple[float, int, str | None]]] = {}  # agent → (when, epoch, task)
    lock = threading.Lock()

    def on_assignment(aid):
        def record(msg):
            with lock:
                told.setdefault(aid, []).append((time.monotonic(), msg["epoch"], msg["task"]))
        return record

    first = coordinator()
    assert listening(ep)
    agents = [FleetAgent("robotarium", aid, sp.name, sp.traits, connect=[ep],
                         on_assignment=on_assignment(aid)).start()
              for aid, sp in FLEET.agents()]
    second = None
    try:
        assert wait(lambda: planned(agents), 30)
        old = epochs(agents)
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        second = coordinator()
        assert wait(lambda: planned(agents) and epochs(agents) != old, 30)
        new = next(iter(epochs(agents)))
        for aid, seen in told.items():
            mine = [(t, task) for t, epoch, task in seen if epoch == new]
            for (t0, a), (t1, b) in zip(mine, mine[1:]):
                assert a == b or t1 - t0 >= 1.0, f"{aid} was sent {a} then {b} " \
                    f"{t1 - t0:.2f} s later"
    finally:
        for a in agents:
            a.close()
        for p in (first, second):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()


def router_process(endpoint: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "coalition_fleet.cli", "router", "--listen",
                          endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert "zenoh router" in p.stdout.readline()
    return p


@pytest.mark.slow
def test_the_fleet_reconnects_and_converges_after_its_router_restarts(files):
    ep = f"tcp/127.0.0.1:{free_port()}"
    r = router_process(ep)
    c = Coordinator("robotarium", TASKS, LIBRARY,
                    router_config([f"tcp/127.0.0.1:{free_port()}"], [ep]),
                    debounce_s=0.02).start()
    agents = [FleetAgent("robotarium", aid, sp.name, sp.traits, connect=[ep]).start()
              for aid, sp in FLEET.agents()]
    try:
        assert wait(lambda: settled(agents) and len(c.registry.agents) == 13
                    and not c.plan.message.get("improving")
                    and sum(c.plan.message.get("team", {}).values()) == 13, 20)
        objective = c.plan.message["objective"]
        r.send_signal(signal.SIGKILL)
        r.wait(timeout=10)
        assert wait(lambda: not c.alive, 10)  # the coordinator sees the fleet go
        t0 = time.monotonic()
        r = router_process(ep)
        assert wait(lambda: len(c.alive) == 13 and settled(agents)
                    and c.plan.number > 0 and set(c.plan.assignments) <= c.alive
                    and sum(c.plan.message.get("team", {}).values()) == 13
                    and not c.plan.message.get("improving")
                    and held(agents) == {a.id: c.plan.assignments.get(a.id)
                                         for a in agents}, 30)
        converged = time.monotonic() - t0
        print(f"\nrouter restart to a converged fleet: {converged:.2f} s")
        # converged: every agent holds what the coordinator's plan says, and the plan is as
        # good as the one before the router went away. Not necessarily the same coalitions:
        # a plan within the improve threshold (1 %) of the optimum may be kept, and this
        # team has allocations 0.2 % from it (a loaded machine found one first)
        assert held(agents) == {a.id: c.plan.assignments.get(a.id) for a in agents}
        after = c.plan.message["objective"]
        assert abs(after - objective) <= 0.01 * max(objective, after)
    finally:
        for a in agents:
            a.close()
        c.close()
        r.kill()
        r.wait()


@pytest.fixture
def robots_netns():
    """A network namespace for the robots, joined to ours by a veth pair: 10.77.<n>.1 here,
    .2 there.  Yields (namespace, our address, the veth on our side)."""
    if os.geteuid() != 0 or not shutil.which("ip"):
        pytest.skip("network namespaces need root and iproute2")
    n = os.getpid() % 200 + 20
    ns, here, there = f"cf-robots-{n}", f"cfh{n}", f"cfr{n}"

    def ip(*args, ns_=None):
        cmd = ["ip", *(["netns", "exec", ns_, "ip"] if ns_ else []), *args]
        subprocess.run(cmd, check=True, capture_output=True)

    try:
        ip("netns", "add", ns)
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"this machine does not allow network namespaces: {exc.stderr!r}")
    try:
        ip("link", "add", here, "type", "veth", "peer", "name", there)
        ip("link", "set", there, "netns", ns)
        ip("addr", "add", f"10.77.{n}.1/24", "dev", here)
        ip("link", "set", here, "up")
        ip("addr", "add", f"10.77.{n}.2/24", "dev", there, ns_=ns)
        ip("link", "set", there, "up", ns_=ns)
        ip("link", "set", "lo", "up", ns_=ns)
        yield ns, f"10.77.{n}.1", here
    finally:
        subprocess.run(["ip", "link", "del", here], capture_output=True)
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


@pytest.mark.slow
def test_a_network_split_between_hosts_heals_and_the_fleet_converges(robots_netns):
    ns, addr, veth = robots_netns
    ep = f"tcp/{addr}:{free_port()}"
    # ground robots only: the simulated autopilots listen on their own host's loopback
    spec = FleetSpec(FLEET.fleet, tuple(dataclasses.replace(s, mavlink=False)
                                        for s in FLEET.species))
    with Coordinator("robotarium", TASKS, LIBRARY, router_config([ep]), debounce_s=0.02) as c, \
            SimulatedFleet(spec, connect=[ep], wrap=("ip", "netns", "exec", ns)):
        assert wait(lambda: len(c.alive) == 13 and len(c.plan.assignments) == 12, 30)
        subprocess.run(["ip", "link", "set", veth, "down"], check=True)  # the split
        t0 = time.monotonic()
        assert wait(lambda: len(c.alive) < 13, 30)  # Zenoh's 10 s lease runs out
        detected = time.monotonic() - t0
        planned_around = wait(lambda: set(c.plan.assignments) <= c.alive, 5)
        time.sleep(max(0.0, 12 - (time.monotonic() - t0)))
        lost = 13 - len(c.alive)
        subprocess.run(["ip", "link", "set", veth, "up"], check=True)  # healed
        t1 = time.monotonic()
        assert wait(lambda: len(c.alive) == 13 and len(c.plan.assignments) == 12
                    and sum(c.plan.message.get("team", {}).values()) == 13, 60)
        healed = time.monotonic() - t1
        print(f"\nsplit: first loss seen after {detected:.1f} s, {lost} of 13 lost after 12 s; "
              f"healed fleet converged in {healed:.1f} s")
        assert planned_around, "agents the coordinator saw go must leave the plan"
