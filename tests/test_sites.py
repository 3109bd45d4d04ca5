"""A fleet across four sites (docs/deployment.md): network namespaces joined in a ring by
veth pairs, a Zenoh router per site, the shipped fleet's ground robots at the depot and its
aerial units at the field (simulated autopilots, MAVLink carried over the Zenoh mesh), the
leading coordinator in the control room, a standby at the field, the recorder at the depot,
and a raw subscriber at every site, all started as the doc says.  Real routers, real
processes, real links cut and healed.

The tests share one deployment and run in order; each leaves it converged.  Each prints its
figures (docs/deployment.md quotes them)."""

from __future__ import annotations

import os
import shutil
import signal
import time

import pytest
from support.fleet import ROOT
from support.sites import CLIENT, Mesh, settled, wait

from coalition_fleet.fleets import read_fleet
from coalition_fleet.logs import reading as logs

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("sites")]
PATHS = (("depot", "relay"), ("relay", "control"), ("depot", "field"), ("field", "control"))
LEASE_S = 3.0  # the routers' lease (examples/deployment/router-*.json5)
FLEET_FILE = ROOT / "agents" / "fleets" / "robotarium.toml"
SITE_SPECIES = {"depot": "ground,mini_ground", "field": "aerial,mini_aerial"}  # the doc's
AERIAL = ("aerial", "mini_aerial")  # mavlink = true: simulated autopilots, links over Zenoh


def ids_of(species: str) -> set[str]:
    return {aid for aid, sp in read_fleet(FLEET_FILE).agents() if sp.name in species.split(",")}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """docs/deployment.md's "Bringing it up", command for command (the processes' own
    stdout read for readiness instead of the doc's `sleep 2`)."""
    if os.geteuid() != 0 or not shutil.which("ip"):
        pytest.skip("network namespaces need root and iproute2")
    tmp = tmp_path_factory.mktemp("sites")
    mesh = Mesh(f"cft{os.getpid() % 1000}", tmp)
    try:
        mesh.up()
    except Exception as exc:
        mesh.down()
        pytest.skip(f"this machine does not allow network namespaces: {exc}")
    try:
        watch = {s: mesh.watch(s, "robotarium") for s in ("depot", "field", "control")}
        tasks = str(ROOT / "agents" / "fleets" / "robotarium-tasks.toml")
        coordinator = ["coordinator", "--fleet", "robotarium", "--tasks", tasks,
                       "--strategies", str(ROOT / "examples" / "robotarium.json"),
                       "--zenoh-config", CLIENT]
        recorder = mesh.start("depot", "record", "--fleet", "robotarium", "--out",
                              str(tmp / "log.mcap"), "--zenoh-config", CLIENT,
                              log="recorder.log", ready=True)
        t0 = time.time()
        leader = mesh.start("control", *coordinator, log="leader.log")
        # the leader first: it is the older candidate, so it leads
        assert wait(lambda: watch["control"].of("plan"), 60)
        standby = mesh.start("field", *coordinator, log="standby.log")
        for site, species in SITE_SPECIES.items():  # each site's own robots
            mesh.start(site, "agents", str(FLEET_FILE), "--species", species,
                       "--zenoh-config", CLIENT, log=f"agents-{site}.log", ready=True)
        depot, field = ids_of(SITE_SPECIES["depot"]), ids_of(SITE_SPECIES["field"])
        yield {"mesh": mesh, "watch": watch, "leader": leader, "standby": standby,
               "recorder": recorder, "depot": depot, "field": field,
               "aerial": ids_of(",".join(AERIAL)), "robots": depot | field, "t0": t0,
               "tmp": tmp, "cuts": []}
    finally:
        mesh.down()  # SIGTERM: `agents` stops its robots


def flying(world, since: float = 0.0) -> bool:
    """In the control room: every aerial unit's autopilot acknowledged the mission of the
    task its robot holds (mission/1 accepted; cleared when it holds none), since `since`."""
    control = world["watch"]["control"]
    held = control.holding()
    done: dict[str, dict] = {}
    for e in control.of("mission", since):
        if e["msg"]["state"] in ("accepted", "cleared"):
            done[e["agent"]] = e["msg"]
    return all(a in held and a in done and done[a].get("task") == held[a]["task"]
               for a in world["aerial"])


def state(world) -> str:
    """What each site sees, for a failure's message."""
    out = []
    for site, w in world["watch"].items():
        plan = w.last_plan() or {}
        epochs = sorted({m["epoch"] for m in w.holding().values()})
        out.append(f"{site}: plan {plan.get('plan')} team {plan.get('team')} "
                   f"improving {plan.get('improving')} epochs {epochs}")
    return "; ".join(out)


def converged(world, epoch: int | None = None) -> bool:
    """Every site's watcher sees every robot hold an assignment of one epoch, and the last
    plan is for the whole team of 13."""
    robots = world["robots"]
    epochs = set()
    for w in world["watch"].values():
        plan = w.last_plan()
        if not plan or sum(plan.get("team", {}).values()) != len(robots) or \
                plan.get("improving") or not settled(w, robots, epoch):
            return False
        epochs.add(leader_epoch_at(w))
    return len(epochs) == 1  # every site sees the same leader's assignments


def longest_gap(w, robots: set[str], start: float, end: float) -> float:
    """The longest time between two advertisements of one of `robots` heard at a site."""
    heard: dict[str, list[float]] = {a: [start] for a in robots}
    for e in w.of("advert", start):
        if e["agent"] in heard and e["t"] <= end:
            heard[e["agent"]].append(e["t"])
    return max(max(b - a for a, b in zip(ts, ts[1:] + [end])) for ts in heard.values())


def leader_epoch(world) -> int:
    return next(iter(world["watch"]["depot"].holding().values()))["epoch"]


def test_the_fleet_converges_across_the_mesh(world):
    assert wait(lambda: converged(world), 90)
    took = time.time() - world["t0"]
    plan = world["watch"]["control"].last_plan()
    assert all(c["met"] for c in plan["coalitions"])  # 13 robots meet the paper's table
    epochs = {leader_epoch(world)}
    # the aerial units are planned from the control room, and their missions reach the
    # autopilots at the field over the Zenoh mesh (no IP route between the sites)
    assert wait(lambda: flying(world), 60, 0.05), world["watch"]["control"].of("mission")[-5:]
    flown = time.time() - world["t0"]
    control = world["watch"]["control"]
    aerial = {a: m["task"] for a, m in control.holding().items() if a in world["aerial"]}
    joined = max(e["t"] for e in control.of("alive") if e["agent"] in world["robots"])
    print(f"\nconverged across 4 sites in {took:.1f} s from the leader's start (robot "
          f"processes starting included; {world['t0'] + took - joined:.1f} s after the last "
          f"robot joined): plan {plan['plan']}, {len(world['robots'])} robots, one epoch "
          f"{epochs}; every autopilot holds its unit's mission {flown:.1f} s after the start "
          f"({world['t0'] + flown - joined:.1f} s after the last robot joined): {aerial}")


def test_a_router_on_one_path_dies_and_traffic_takes_the_other(world):
    mesh, control = world["mesh"], world["watch"]["control"]
    assert wait(lambda: converged(world), 60)
    for down, how in (("relay", "the relay's router SIGKILLed"),
                      ("field-link", "the depot-field link cut")):
        # both paths up first: the depot's router dials the relay and the field again with
        # a back-off after a failure
        assert wait(lambda: all(mesh.joined(*p) for p in PATHS), 60), "a path is down"
        t0 = time.time()
        if down == "relay":
            mesh.kill_router("relay")
        else:
            mesh.cut_link("depot", "field")
        # a lease and more: what would be lost is lost by then
        def fresh(since: float = t0 + LEASE_S + 1) -> set[str]:
            return {e["agent"] for e in control.of("advert", since)}

        assert wait(lambda f=fresh: world["depot"] <= f(), 30), \
            f"{how}: the depot's advertisements stopped reaching the control room"
        gone = {e["agent"] for e in control.of("gone", t0)}
        lost_plans = [p for p in control.of("plan", t0)
                      if sum(p["msg"].get("team", {}).values()) < len(world["robots"])]
        print(f"\n{how}: the longest silence of a depot robot in the control room "
              f"{longest_gap(control, world['depot'], t0 - 3, time.time()):.1f} s (they "
              f"advertise every 2 s); robots lost: {sorted(gone)}; plans without a robot: "
              f"{len(lost_plans)}")
        try:
            assert gone == set() and lost_plans == []
        finally:  # the deployment is restored for the tests that follow
            if down == "relay":
                mesh.start_router("relay")
            else:
                mesh.cut_link("depot", "field", up=True)
        assert wait(lambda: converged(world), 60)


def test_a_site_cut_off_is_seen_within_the_lease_and_heals(world):
    mesh, control = world["mesh"], world["watch"]["control"]
    assert wait(lambda: converged(world), 60)
    assert wait(lambda: all(mesh.joined(*p) for p in PATHS), 60), "a path is down"
    t0 = time.time()
    mesh.cut("depot")
    try:
        assert wait(lambda: world["depot"] <= {e["agent"] for e in control.of("gone", t0)},
                    60)
    except AssertionError:
        mesh.heal("depot")
        raise
    gone = [e["t"] - t0 for e in control.of("gone", t0) if e["agent"] in world["depot"]]
    assert wait(lambda: (control.last_plan() or {}).get("team") and
                sum(control.last_plan()["team"].values()) == len(world["field"]), 30)
    planned = control.of("plan", t0)[-1]["t"] - t0
    t1 = time.time()
    mesh.heal("depot")
    world["cuts"].append((t0, t1))
    assert wait(lambda: converged(world), 90)
    healed = time.time() - t1
    print(f"\ndepot cut off: its {len(world['depot'])} robots seen gone after "
          f"{min(gone):.1f}-{max(gone):.1f} s (lease {LEASE_S:g} s; Zenoh's default is 10 s), "
          f"planned around after {planned:.1f} s; healed, converged in {healed:.1f} s")
    assert max(gone) < 4 * LEASE_S  # the lease, not the 10 s default, bounds detection


def test_the_aerial_site_cut_off_loses_its_autopilots_and_they_fly_again_when_healed(world):
    """The field (the aerial units and their autopilots) cut off: the control room plans the
    depot's robots alone; healed, the leader talks to every autopilot again, over the mesh,
    and each holds its unit's mission."""
    mesh, control = world["mesh"], world["watch"]["control"]
    assert wait(lambda: converged(world), 60) and wait(lambda: flying(world), 60, 0.05)
    assert wait(lambda: all(mesh.joined(*p) for p in PATHS), 60), "a path is down"
    t0 = time.time()
    mesh.cut("field")
    try:
        assert wait(lambda: world["field"] <= {e["agent"] for e in control.of("gone", t0)},
                    60)
        assert wait(lambda: (control.last_plan() or {}).get("team") and
                    sum(control.last_plan()["team"].values()) == len(world["depot"]), 30)
    except AssertionError:
        mesh.heal("field")
        raise
    gone = [e["t"] - t0 for e in control.of("gone", t0) if e["agent"] in world["field"]]
    planned = control.of("plan", t0)[-1]["t"] - t0
    t1 = time.time()
    mesh.heal("field")
    assert wait(lambda: converged(world), 90), state(world)
    assert wait(lambda: flying(world, t1), 60, 0.05), control.of("mission", t1)[-5:]
    flown = time.time() - t1
    online = [e["t"] - t1 for e in control.of("mission", t1)
              if e["msg"]["state"] == "online" and e["agent"] in world["aerial"]]
    print(f"\nfield cut off: its {len(world['field'])} aerial units seen gone after "
          f"{min(gone):.1f}-{max(gone):.1f} s, the depot's robots planned alone after "
          f"{planned:.1f} s; healed, the autopilots online again after "
          f"{min(online):.1f}-{max(online):.1f} s, every one holding its unit's mission "
          f"after {flown:.1f} s")
    assert {e["agent"] for e in control.of("mission", t1) if e["msg"]["state"] == "online"} \
        >= world["aerial"]


def test_the_leaders_site_cut_off_the_standby_takes_over_without_conflicts(world):
    mesh, watch = world["mesh"], world["watch"]
    assert wait(lambda: converged(world), 60)
    assert wait(lambda: all(mesh.joined(*p) for p in PATHS), 60), "a path is down"
    before = leader_epoch(world)
    t0 = time.time()
    mesh.cut("control")
    # the standby at the field takes over: every robot, at the depot and the field, follows
    # one new epoch
    try:
        assert wait(lambda: all(settled(watch[s], world["robots"]) and
                                leader_epoch_at(watch[s]) != before
                                for s in ("depot", "field")), 60)
    except AssertionError:
        mesh.heal("control")
        raise
    took = time.time() - t0
    standby_epoch = leader_epoch_at(watch["field"])
    t1 = time.time()
    mesh.heal("control")
    world["cuts"].append((t0, t1))  # the recorder at the depot could not hear the control room
    assert wait(lambda: converged(world), 90), state(world)
    healed = time.time() - t1
    after = leader_epoch(world)
    # the leader again talks to every autopilot (the standby let them go)
    assert wait(lambda: flying(world, t1), 60, 0.05), watch["control"].of("mission", t1)[-5:]
    flown = time.time() - t1
    # no robot acts on conflicting assignments: at every site, one assignment per robot and
    # (epoch, plan), and everything a robot would obey after the heal is one epoch's
    conflicts = []
    for site, w in watch.items():
        seen: dict[tuple, dict] = {}
        for e in w.of("assignment"):
            m = e["msg"]
            k = (e["agent"], m["epoch"], m["plan"])
            if k in seen and seen[k] != m:
                conflicts.append((site, k))
            seen[k] = m
    # (a window of the last second once caught the standby's own takeover, when the heal
    # converged within it: CI, 2026-12-22)
    late = [e for site in ("depot", "field") for e in watch[site].obeyed(t1)
            if e["msg"]["epoch"] != after]
    print(f"\ncontrol room cut off: the standby led every robot after {took:.1f} s (epoch "
          f"{before} → {standby_epoch}); healed, one leader again after {healed:.1f} s (epoch "
          f"{after}), every autopilot holding the leader's mission after {flown:.1f} s; "
          f"conflicting assignments: {len(conflicts)}")
    assert conflicts == [] and standby_epoch != before and after not in (before, standby_epoch)
    assert late == [], late[:3]
    # a coordinator letting go of a vehicle mid-upload (standing by) is no error of the
    # vehicle's: once one was, and the next takeover planned without the unit for 30 s
    let_go = [(site, e["agent"]) for site, w in watch.items() for e in w.of("mission")
              if e["msg"].get("detail") == "link closed"]
    assert let_go == [], let_go


def leader_epoch_at(w) -> int | None:
    held = w.holding()
    epochs = {m["epoch"] for m in held.values()}
    return epochs.pop() if len(epochs) == 1 else None


def test_the_recorders_log_is_complete_while_its_site_was_connected(world):
    control, depot = world["watch"]["control"], world["watch"]["depot"]
    assert wait(lambda: converged(world), 60)
    # the control room's last plan has reached the depot, where the recorder is
    assert wait(lambda: control.last_plan() in [e["msg"] for e in depot.of("plan")], 30)
    world["recorder"].send_signal(signal.SIGINT)
    world["recorder"].wait(timeout=30)
    logged = [m.data for m in logs.read(world["tmp"] / "log.mcap")
              if m.message_type == "plan/1"]
    cut = world["cuts"]

    def connected(t: float) -> bool:  # the depot and the control room were joined
        return all(not (a - 1.0 <= t <= b + LEASE_S + 5.0) for a, b in cut)

    wanted = [e["msg"] for e in control.of("plan") if connected(e["t"])]
    missing = [p["plan"] for p in wanted if p not in logged]
    print(f"\nrecorder at the depot: {len(logged)} plans logged; {len(wanted)} seen in the "
          f"control room while the depot was connected, {len(missing)} of them missing")
    assert wanted and missing == []


def test_sites_sh_down_lets_the_recorder_finish_its_log(tmp_path):
    """Issue 35: `sites.sh down` SIGKILLed every process in the sites, and the recorder's log
    was left unfinished.  Now it asks them to stop (SIGTERM) and waits: the recorder exits 0
    and its log is complete."""
    if os.geteuid() != 0 or not shutil.which("ip"):
        pytest.skip("network namespaces need root and iproute2")
    mesh = Mesh(f"cfd{os.getpid() % 1000}", tmp_path)
    try:
        mesh.script("down", mesh.prefix)
        mesh.script("up", mesh.prefix)
        mesh.start_router("depot")
        rec = mesh.start("depot", "record", "--fleet", "robotarium", "--out",
                         str(tmp_path / "log.mcap"), "--zenoh-config", CLIENT,
                         log="recorder.log", ready=True)
        mesh.script("down", mesh.prefix)
        assert rec.wait(timeout=30) == 0, (tmp_path / "recorder.log").read_text()[-2000:]
        assert logs.info(tmp_path / "log.mcap").complete
    finally:
        mesh.down()
