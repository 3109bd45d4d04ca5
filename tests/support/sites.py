"""The four-site deployment of docs/deployment.md, for tests: network namespaces joined by
veth pairs (examples/deployment/sites.sh), a Zenoh router per site, processes started in a
site, links and whole sites cut and healed, and raw subscribers at each site
(site_watch.py) whose JSON lines say what that site saw."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from support.fleet import wait

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "examples" / "deployment"
SITES = ("depot", "field", "control", "relay")
CLIENT = str(DEPLOY / "client.json5")
LINK_NET = {frozenset(("depot", "relay")): 1, frozenset(("relay", "control")): 2,
            frozenset(("depot", "field")): 3, frozenset(("field", "control")): 4}  # sites.sh


class Watch:
    """What a site_watch.py process at one site has written."""

    def __init__(self, proc: subprocess.Popen, path: Path) -> None:
        self.proc, self.path = proc, path

    def lines(self, since: float = 0.0) -> list[dict]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            try:
                e = json.loads(line)
            except ValueError:  # a line being written
                continue
            if e["t"] >= since:
                out.append(e)
        return out

    def of(self, kind: str, since: float = 0.0) -> list[dict]:
        return [e for e in self.lines(since) if e["kind"] == kind]

    def obeyed(self, since: float = 0.0) -> list[dict]:
        """The assignments heard here from `since` on that a robot would obey: not older by
        (epoch, plan) than what it held (the SDK drops the rest as delivered late)."""
        held: dict[str, tuple[int, int]] = {}
        out = []
        for e in self.of("assignment"):
            order = (e["msg"]["epoch"], e["msg"]["plan"])
            if order >= held.get(e["agent"], (-1, -1)):
                held[e["agent"]] = order
                if e["t"] >= since:
                    out.append(e)
        return out

    def holding(self) -> dict[str, dict]:
        """Each robot's assignment as the SDK would hold it: the latest by (epoch, plan)."""
        return {e["agent"]: e["msg"] for e in self.obeyed()}

    def last_plan(self) -> dict | None:
        plans = self.of("plan")
        return plans[-1]["msg"] if plans else None


class Mesh:
    """Sites PREFIX-<site>, their routers, and the processes started in them."""

    def __init__(self, prefix: str, tmp: Path) -> None:
        self.prefix, self.tmp = prefix, tmp
        self.routers: dict[str, subprocess.Popen] = {}
        self.procs: list[subprocess.Popen] = []

    def ns(self, site: str) -> str:
        return f"{self.prefix}-{site}"

    def wrap(self, site: str) -> tuple[str, ...]:
        return ("ip", "netns", "exec", self.ns(site))

    def script(self, *args: str) -> None:
        subprocess.run([str(DEPLOY / "sites.sh"), *args], check=True, capture_output=True)

    def up(self) -> Mesh:
        self.script("down", self.prefix)  # left over from an interrupted run
        self.script("up", self.prefix)
        for site in SITES:
            self.start_router(site)
        return self

    def start_router(self, site: str) -> None:
        p = subprocess.Popen([*self.wrap(site), sys.executable, "-m", "coalition_fleet.cli",
                              "router", "--zenoh-config", str(DEPLOY / f"router-{site}.json5")],
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = p.stdout.readline()  # it prints once it is up
        assert "zenoh router" in line, p.stderr.read()
        self.routers[site] = p

    def kill_router(self, site: str) -> None:
        p = self.routers.pop(site)
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)

    def cut(self, site: str) -> None:
        self.script("cut", site, self.prefix)

    def heal(self, site: str) -> None:
        self.script("heal", site, self.prefix)

    def cut_link(self, a: str, b: str, up: bool = False) -> None:
        """One link down (or up again): both its ends."""
        for x, y in ((a, b), (b, a)):
            subprocess.run(["ip", "-n", self.ns(x), "link", "set", f"{self.prefix}{x[0]}{y[0]}",
                            "up" if up else "down"], check=True, capture_output=True)

    def joined(self, a: str, b: str) -> bool:
        """Whether the routers of neighbours a and b hold a TCP connection (one of them
        dials the other's 7447): the readiness of that link for Zenoh."""
        out = subprocess.run(["ip", "netns", "exec", self.ns(a), "ss", "-Htn",
                              "state", "established"], capture_output=True, text=True).stdout
        n = LINK_NET[frozenset((a, b))]
        return any(f"10.78.{n}." in line and ":7447" in line for line in out.splitlines())

    def start(self, site: str, *argv: str, log: str, ready: bool = False) -> subprocess.Popen:
        """`python -m coalition_fleet.cli ARGV` in a site, stderr to tmp/<log>; with `ready`,
        once it has printed its first line (the commands print once they are up)."""
        with open(self.tmp / log, "ab") as err:
            p = subprocess.Popen([*self.wrap(site), sys.executable, "-m", "coalition_fleet.cli",
                                  *argv], cwd=ROOT, stderr=err, text=True,
                                 stdout=subprocess.PIPE if ready else subprocess.DEVNULL)
        if ready:
            assert p.stdout.readline(), f"{argv[0]} at the {site} did not start"
        self.procs.append(p)
        return p

    def watch(self, site: str, fleet: str) -> Watch:
        path = self.tmp / f"watch-{site}.jsonl"
        p = subprocess.Popen([*self.wrap(site), sys.executable,
                              str(ROOT / "tests" / "support" / "site_watch.py"), "--fleet", fleet,
                              "--out", str(path), "--zenoh-config", CLIENT],
                             cwd=ROOT, stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONPATH": str(ROOT / "agents")})
        assert p.stdout.readline().strip() == "ready"
        self.procs.append(p)
        return Watch(p, path)

    def down(self) -> None:
        for p in self.procs + list(self.routers.values()):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs + list(self.routers.values()):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.script("down", self.prefix)


def settled(watch: Watch, robots: set[str], epoch: int | None = None) -> bool:
    """At this site, every robot holds an assignment of one and the same epoch (`epoch` if
    given)."""
    held = watch.holding()
    if not robots <= set(held):
        return False
    epochs = {held[a]["epoch"] for a in robots}
    return len(epochs) == 1 and (epoch is None or epochs == {epoch})


__all__ = ["Mesh", "Watch", "settled", "wait", "SITES", "CLIENT"]
