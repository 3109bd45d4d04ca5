"""Protocol versions (docs/protocol.md, "Versions"): a robot of an older layout or version,
or on a wrong shard, is told which version the fleet speaks, counted, logged once and
listed in the status.  The robots here are plain Zenoh sessions spelling the keys by hand,
as an integrator reading an older docs/protocol.md would: no SDK."""

from __future__ import annotations

import json
import logging
import threading

import msgpack
import pytest
import zenoh
from coalition_agent import PROTOCOL, FleetAgent
from coalition_agent.keys import shard
from coalition_agent.version import DOCS, UNDERSTOOD
from support.fleet import FLEET, subscribed, wait

from coalition_fleet.allocation.documents import validate
from coalition_fleet.coordinator.refusals import MAX_TRACKED
from coalition_fleet.coordinator.versions import Versions, spoken
from coalition_fleet.protocol import Inbound, Keys, Rejected

SP = FLEET.species[0]


def _raw(port) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


class RawRobot:
    """A robot as a docs/protocol.md of `base` spelt it: presence, its advertisement put
    again and again (every 2 s, as the docs said; here as soon as the last was read), and a
    subscriber on its assignment and refusal keys, which is all it listens to."""

    def __init__(self, session: zenoh.Session, base: str, advert: dict) -> None:
        self.session, self.base, self.advert = session, base, advert
        self.heard: list[tuple[str, dict]] = []
        self._news = threading.Event()
        self.token = session.liveliness().declare_token(f"{base}/alive")
        self.subs = [session.declare_subscriber(f"{base}/{leaf}", self._on)
                     for leaf in ("assignment", "refusal")]

    def _on(self, sample) -> None:
        self.heard.append((str(sample.key_expr).rsplit("/", 1)[-1],
                           msgpack.unpackb(sample.payload.to_bytes())))
        self._news.set()

    def advertise_until_heard(self, tries: int = 20) -> list[tuple[str, dict]]:
        for _ in range(tries):
            self.session.put(f"{self.base}/advertisement", msgpack.packb(self.advert))
            if self._news.wait(2.0):  # the re-advertising period of the older docs
                return self.heard
        return self.heard


def test_last_weeks_robot_on_the_older_layout_hears_which_version_the_fleet_speaks(
        coordinator, port, caplog):
    """Issue 37: a robot written from docs/protocol.md of 2026-12-18 (keys agent/<id>/…,
    protocol 1) re-advertised nine times in 15 s into silence.  Now it is answered on its
    own refusal key (a key it listens to) with the version the fleet speaks and where the
    docs are, counted, logged once however often it advertises, and listed as outdated."""
    caplog.set_level(logging.WARNING, logger="coalition_fleet.coordinator")
    base = "coalition/robotarium/agent/old-1"
    advert = {"schema": "advertisement/1", "id": "old-1", "species": SP.name,
              "traits": dict(SP.traits)}
    with _raw(port) as raw:
        robot = RawRobot(raw, base, advert)
        assert subscribed(raw, f"{base}/advertisement")  # the coordinator listens there
        heard = robot.advertise_until_heard()
        assert heard, coordinator.status()["rejections"]
        leaf, told = heard[0]
        assert leaf == "refusal" and told["agent"] == "old-1"
        validate(told, "refusal")  # today's refusal/1, as the robot of last week read one
        assert told["protocol"] == PROTOCOL and told["docs"] == DOCS
        assert f"speaks version {PROTOCOL}" in told["reason"]
        assert "version 1" in told["reason"] and "docs/protocol.md" in told["reason"]
        assert told["epoch"] == coordinator.election.epoch
        # it goes on advertising: counted each time, logged once
        heard_before = coordinator.status()["protocol"]["heard"].get("1", 0)
        for _ in range(3):
            raw.put(f"{base}/advertisement", msgpack.packb(advert))
        assert wait(lambda: coordinator.status()["protocol"]["heard"].get("1", 0)
                    >= heard_before + 3)
        status = coordinator.status()
        validate(status, "status")
        assert status["protocol"]["outdated"] == {"old-1": 1}
        assert status["protocol"]["version"] == PROTOCOL
        assert status["rejections"]["by_reason"].get("older key layout", 0) >= 4, status
        assert "old-1" not in status["agents"]  # never planned with
        logged = [r for r in caplog.records if "old-1" in r.getMessage()]
        assert len(logged) == 1, [r.getMessage() for r in logged]
        assert not any(leaf == "assignment" for leaf, _ in robot.heard)


def test_a_robot_on_a_wrong_shard_is_told_on_the_key_it_listens_to(coordinator, port):
    aid = "shardless-1"
    wrong = "3f" if shard(aid) != "3f" else "00"
    base = f"coalition/robotarium/agent/{wrong}/{aid}"
    with _raw(port) as raw:
        robot = RawRobot(raw, base, {"schema": "advertisement/1", "id": aid,
                                     "species": SP.name, "traits": dict(SP.traits),
                                     "protocol": PROTOCOL})
        assert subscribed(raw, f"{base}/advertisement")
        heard = robot.advertise_until_heard()
        assert heard and heard[0][0] == "refusal", coordinator.status()["rejections"]
        reason = heard[0][1]["reason"]
        assert f"shard {wrong} is not its id's ({shard(aid)}" in reason, reason
        status = coordinator.status()
        assert status["protocol"]["wrong_shard"] == {aid: wrong}
        assert status["rejections"]["by_reason"].get("wrong shard", 0) >= 1


def test_a_robot_of_the_version_before_is_admitted_told_once_and_listed(coordinator, port):
    """Version 2 (today's keys, no `protocol` in its advertisement) is still understood:
    it is planned with, told once per process that it should upgrade, and listed as
    outdated until it leaves; the SDK's robots (version 3) are not told anything."""
    assert 2 in UNDERSTOOD
    aid = "v2-robot"
    keys = Keys("robotarium")
    base = keys.agent(aid, "alive").rsplit("/", 1)[0]
    with _raw(port) as raw:
        robot = RawRobot(raw, base, {"schema": "advertisement/1", "id": aid,
                                     "species": SP.name, "traits": dict(SP.traits),
                                     "session": "p1"})
        sdk = FleetAgent("robotarium", "sdk-robot", SP.name, dict(SP.traits),
                         advertise_every_s=0, connect=[f"tcp/127.0.0.1:{port}"]).start()
        try:
            assert subscribed(raw, f"{base}/advertisement")
            heard = robot.advertise_until_heard()
            assert heard and heard[0][0] == "refusal", coordinator.status()
            assert "version 2, still understood" in heard[0][1]["reason"]
            assert wait(lambda: any(leaf == "assignment" for leaf, _ in robot.heard))
            assert wait(lambda: sdk.assignment is not None)
            status = coordinator.status()
            assert status["protocol"]["outdated"] == {aid: 2}
            assert aid in status["agents"] and sdk.refusal is None
            assert sum(leaf == "refusal" for leaf, _ in robot.heard) == 1
        finally:
            sdk.close()
        robot.token.undeclare()
        assert wait(lambda: coordinator.status()["protocol"]["outdated"] == {})


def test_versions_ration_what_they_say_and_remember_a_bounded_number_of_robots():
    v = Versions(("a",))
    key = "coalition/f/agent/x/advertisement"
    assert spoken("f", key).version == 1 and spoken("g", key) is None
    assert spoken("f", f"coalition/f/agent/{shard('x')}/x/advertisement") is None
    said = [v.older_key("f", key, True, 7, now=t / 10) for t in range(100)]  # 10 s
    assert 2 <= sum(s is not None for s in said) <= 3  # at 0 s, 5 s (and 10 s)
    assert v.older_key("f", key, False, 7, now=100.0) is None  # a standby says nothing
    for i in range(MAX_TRACKED + 50):
        v.older_key("f", f"coalition/f/agent/r{i}/advertisement", True, 7, now=200.0)
    assert len(v.outdated) == MAX_TRACKED and len(v.status()["outdated"]) == 100
    assert len(v.refusals._last) <= MAX_TRACKED


def test_every_receiver_counts_the_older_layout_as_its_own_class():
    inbound = Inbound(Keys("robotarium"))
    got = inbound.accept("coalition/robotarium/agent/old-1/advertisement", b"\x80")
    assert isinstance(got, Rejected) and got.reason.startswith("older key layout")
    assert inbound.rejections.counts == {"older key layout": 1}


@pytest.mark.slow
def test_the_console_shows_a_robot_of_an_older_protocol_as_outdated(coordinator, port):
    """The page lists the robots the coordinator told about its protocol (the status's
    `protocol.outdated`, the console's snapshot `outdated`)."""
    from support.browser import chromium

    from coalition_fleet.console.server import Console

    base = "coalition/robotarium/agent/old-2"
    with Console("robotarium", [f"tcp/127.0.0.1:{port}"]) as console, _raw(port) as raw, \
            chromium() as browser:
        robot = RawRobot(raw, base, {"schema": "advertisement/1", "id": "old-2",
                                     "species": SP.name, "traits": dict(SP.traits)})
        assert subscribed(raw, f"{base}/advertisement")
        assert robot.advertise_until_heard()
        assert wait(lambda: console.snapshot()["outdated"] == {"old-2": 1}, 20)
        page = browser.new_page()
        page.goto(console.url)
        page.wait_for_function("() => document.querySelector('#outdated').textContent"
                               ".includes('old-2 (protocol 1)')", timeout=20_000)
        assert page.locator("#outdated").is_visible()
