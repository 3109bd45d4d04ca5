"""Several fleets on one Zenoh network stay apart (docs/deployment.md, "Several fleets"):
by their key prefix `coalition/<fleet>/` when their names differ, and by a Zenoh namespace
when two deployments use the same fleet name, even when multicast scouting joins their
routers.  Real routers; the scouting test runs two sites on one LAN (network namespaces
joined by a veth pair)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import threading

import pytest
import zenoh
from coalition_agent import FleetAgent, client_config
from support.fleet import ARRIVAL_QUIET_S, FLEET, LIBRARY, ROOT, TASKS, free_port, wait
from support.sites import Watch

from coalition_fleet.allocation.documents import library_document
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.fleets import FleetSpec
from coalition_fleet.simulation.fleet import SimulatedFleet


def team(c: Coordinator) -> int:
    return sum((c.plan.message or {}).get("team", {}).values())


@pytest.mark.slow
def test_fleets_with_other_names_on_one_router_never_meet():
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(router_config([ep]))
    raw = zenoh.open(client_config([ep]))
    foreign: list[str] = []
    raw.declare_subscriber("coalition/alpha/**", lambda s: foreign.append(str(s.key_expr))
                           if not str(s.key_expr).startswith("coalition/alpha/") else None)
    coordinators, agents = [], []
    try:
        for fleet in ("alpha", "beta"):
            coordinators.append(Coordinator(fleet, TASKS, LIBRARY, client_config([ep]),
                                            settle_quiet_s=ARRIVAL_QUIET_S).start())
            agents += [FleetAgent(fleet, aid, sp.name, sp.traits, connect=[ep],
                                  advertise_every_s=0).start() for aid, sp in FLEET.agents()]
        # the same robot ids in both fleets: each coordinator plans its own 13
        assert wait(lambda: all(team(c) == 13 for c in coordinators), 30)
        ids = {i for i, _ in FLEET.agents()}
        for c in coordinators:  # each robot holds its own fleet's coordinator's assignment
            assert wait(lambda c=c: {a.id for a in agents if a.keys.fleet == c.keys.fleet and
                                     (a.assignment or {}).get("epoch") == c.election.epoch}
                        == ids, 30)
        assert all(c.election.leading for c in coordinators)  # no cross-fleet election
        assert foreign == []
    finally:
        for a in agents:
            a.close()
        for c in coordinators:
            c.close()
        raw.close()
        router.close()


ROUTER = {"mode": "router", "listen": {"endpoints": ["tcp/0.0.0.0:7447"]}}
SCOUTING = {"multicast": {"enabled": True,
                          "autoconnect": {"router": ["router", "peer"],
                                          "peer": ["router", "peer"]}}}


@pytest.fixture
def lan(tmp_path):
    """Two sites on one LAN: network namespaces cfl<n>-a and -b joined by a veth pair,
    10.79.<n>.1 and .2, with a multicast route, so Zenoh's scouting can find across."""
    if os.geteuid() != 0 or not shutil.which("ip"):
        pytest.skip("network namespaces need root and iproute2")
    n = os.getpid() % 200 + 20
    ns = {s: f"cfl{n}-{s}" for s in "ab"}

    def ip(*args):
        subprocess.run(["ip", *args], check=True, capture_output=True)

    try:
        for s in "ab":
            ip("netns", "add", ns[s])
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"this machine does not allow network namespaces: {exc.stderr!r}")
    try:
        ip("link", "add", f"cfl{n}a", "netns", ns["a"], "type", "veth", "peer", "name",
           f"cfl{n}b", "netns", ns["b"])
        for i, s in enumerate("ab"):
            ip("-n", ns[s], "addr", "add", f"10.79.{n}.{i + 1}/24", "dev", f"cfl{n}{s}")
            ip("-n", ns[s], "link", "set", f"cfl{n}{s}", "up")
            ip("-n", ns[s], "link", "set", "lo", "up")
            ip("-n", ns[s], "route", "add", "224.0.0.0/4", "dev", f"cfl{n}{s}")
        yield ns, tmp_path
    finally:
        for s in "ab":
            subprocess.run(["ip", "netns", "pids", ns[s]], capture_output=True)
            subprocess.run(f"ip netns pids {ns[s]} | xargs -r kill -9", shell=True)
            subprocess.run(["ip", "netns", "del", ns[s]], capture_output=True)


class Prefixes:
    """A session at one site with no namespace, printing each key's first segment as it is
    first seen: proof of what reaches that site at all."""

    def __init__(self, ns: str, config: str) -> None:
        code = ("import sys, zenoh\n"
                "s = zenoh.open(zenoh.Config.from_file(sys.argv[1]))\n"
                "seen = set()\n"
                "def on(x):\n"
                "    p = str(x.key_expr).split('/')[0]\n"
                "    if p not in seen:\n"
                "        seen.add(p); print(p, flush=True)\n"
                "s.declare_subscriber('**', on)\n"
                "print('ready', flush=True)\n"
                "sys.stdin.read()\n")  # until the test closes it (or terminates it)
        self.proc = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-c", code,
                                      config], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True)
        assert self.proc.stdout.readline().strip() == "ready"
        self.seen: set[str] = set()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.seen.add(line.strip())

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=10)


@pytest.mark.slow
def test_same_named_fleets_in_zenoh_namespaces_stay_apart_when_scouting_joins_their_routers(
        lan):
    ns, tmp = lan
    files = {}
    for s in "ab":
        files[f"router-{s}"] = {**ROUTER, "scouting": SCOUTING}
        files[f"client-{s}"] = {"mode": "client", "namespace": f"site-{s}",
                                "connect": {"endpoints": ["tcp/127.0.0.1:7447"]},
                                "scouting": {"multicast": {"enabled": False}}}
        files[f"raw-{s}"] = {"mode": "client", "connect": {"endpoints": ["tcp/127.0.0.1:7447"]},
                             "scouting": {"multicast": {"enabled": False}}}
    for name, doc in files.items():
        (tmp / f"{name}.json5").write_text(json.dumps(doc))
    (tmp / "strategies.json").write_text(json.dumps(library_document(LIBRARY)))
    tasks = str(ROOT / "agents" / "fleets" / "robotarium-tasks.toml")
    spec = FleetSpec(FLEET.fleet, tuple(dataclasses.replace(s, mavlink=False)
                                        for s in FLEET.species))
    procs, fleets, watchers = [], [], []
    try:
        for s in "ab":
            r = subprocess.Popen(["ip", "netns", "exec", ns[s], sys.executable, "-m",
                                  "coalition_fleet.cli", "router", "--zenoh-config",
                                  str(tmp / f"router-{s}.json5")], cwd=ROOT,
                                 stdout=subprocess.PIPE, text=True)
            assert "zenoh router" in r.stdout.readline()
            procs.append(r)
        raw = Prefixes(ns["a"], str(tmp / "raw-a.json5"))
        watchers.append(raw)
        # a raw subscriber at each site, in its namespace, before anything is planned
        for s in "ab":
            path = tmp / f"watch-{s}.jsonl"
            p = subprocess.Popen(["ip", "netns", "exec", ns[s], sys.executable,
                                  str(ROOT / "tests" / "support" / "site_watch.py"), "--fleet",
                                  "robotarium", "--out", str(path), "--zenoh-config",
                                  str(tmp / f"client-{s}.json5")],
                                 cwd=ROOT, stdout=subprocess.PIPE, text=True)
            assert p.stdout.readline().strip() == "ready"
            procs.append(p)
            watchers.append((s, Watch(p, path)))
        for s in "ab":
            procs.append(subprocess.Popen(
                ["ip", "netns", "exec", ns[s], sys.executable, "-m", "coalition_fleet.cli",
                 "coordinator", "--fleet", "robotarium", "--tasks", tasks, "--strategies",
                 str(tmp / "strategies.json"), "--zenoh-config", str(tmp / f"client-{s}.json5")],
                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=open(tmp / f"coord-{s}.log", "w")))
            (tmp / s).mkdir()
            fleets.append(SimulatedFleet(spec, wrap=("ip", "netns", "exec", ns[s]),
                                         zenoh_config=str(tmp / f"client-{s}.json5"),
                                         logs=tmp / s).start())
        # scouting joined the two sites' routers: site b's traffic reaches site a
        assert wait(lambda: {"site-a", "site-b"} <= raw.seen, 60), raw.seen
        # ... yet each site's coordinator leads and plans its own 13 robots only
        for s, w in watchers[1:]:
            assert wait(lambda w=w: (w.last_plan() or {}).get("team") and
                        sum(w.last_plan()["team"].values()) == 13 and
                        len({m["epoch"] for m in w.holding().values()}) == 1 and
                        len(w.holding()) == 13, 60), (s, w.last_plan())
        epochs = {s: {m["epoch"] for m in w.holding().values()} for s, w in watchers[1:]}
        # two leaders, one per namespace: neither stood by for the other
        assert epochs["a"] != epochs["b"], epochs
        assert raw.seen == {"site-a", "site-b"}, raw.seen  # nothing outside a namespace
    finally:
        for f in fleets:
            f.stop()
        for w in watchers:
            if isinstance(w, Prefixes):
                w.close()
        for p in procs:
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
