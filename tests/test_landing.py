"""The coordinator holds robots' keys at its router (coordinator/workers.py, `Landing`): a
publisher per key a present robot sends on, so its router keeps the key's route instead of
computing one for every sample (docs/reliability.md, "Ten thousand robots").  What is held
must follow the robots: released when a robot goes, and never more than the limit."""

from __future__ import annotations

import json

import zenoh
from coalition_agent.keys import Keys
from support.fleet import free_port, wait

from coalition_fleet.coordinator.workers import Landing


def _router(port: int) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


def test_landing_holds_what_present_robots_send_on_and_lets_go_when_they_leave():
    keys = Keys("f")
    with _router(free_port()) as session:
        landing = Landing(session, keys, limit=2)
        try:
            def held() -> dict[str, set[str]]:
                return {a: set(leaves) for a, leaves in dict(landing.held).items()}

            landing.present("a", True)
            landing.sent("a", "ack")
            landing.sent("a", "assignment")  # the coordinator's own key: never held
            landing.sent("b", "advertisement")  # before its token: held from the first
            assert wait(lambda: held() == {"a": {"advertisement", "ack"},
                                           "b": {"advertisement"}}), held()
            landing.present("c", True)  # over the limit of 2: not held
            landing.sent("a", "status")
            assert wait(lambda: held().get("a") == {"advertisement", "ack", "status"}), held()
            assert "c" not in held()
            landing.present("a", False)  # gone: all its keys let go, and room for c
            assert wait(lambda: "a" not in held()), held()
            landing.present("c", True)
            assert wait(lambda: held() == {"b": {"advertisement"}, "c": {"advertisement"}}), \
                held()
            landing.keep({"c"})  # b's advertisement expired without a token
            assert wait(lambda: held() == {"c": {"advertisement"}}), held()
        finally:
            landing.close()
