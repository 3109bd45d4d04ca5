"""Markers by what a test needs, beside `slow` (issue 37, item 6):

- `bus`: Zenoh sessions on loopback (a test module that imports zenoh or runs a coordinator,
  a robot, a console or a recorder);
- `browser`: Debian's Chromium (`support.browser`);
- `netns`: network namespaces, so root (`support.sites`);
- `scip`: SCIP through pyscipopt (a test that calls it).

So `pytest -m "not browser and not netns"` runs where there is no Chromium and no root,
and `-m scip` the cross-checks against SCIP.  They are given here, from what each test
module or function spells, so that a new test is marked without anyone remembering to.
"""

from __future__ import annotations

import inspect
import re
from functools import cache

import pytest

MODULE_NEEDS = {
    "bus": re.compile(r"^\s*import zenoh|\b(Coordinator|FleetAgent|Console|Recorder|"
                      r"SimulatedFleet)\(", re.M),
    "browser": re.compile(r"support\.browser|\bchromium\b"),
    "netns": re.compile(r"support\.sites|\bnetns\b"),
}
FUNCTION_NEEDS = {"scip": re.compile(r"scip", re.I)}


@cache
def _source(obj) -> str:
    try:
        return inspect.getsource(obj)
    except (OSError, TypeError):
        return ""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        module = getattr(item, "module", None)
        function = getattr(item, "function", None)
        text = _source(module) if module is not None else ""
        for name, pattern in MODULE_NEEDS.items():
            if pattern.search(text):
                item.add_marker(name)
        body = _source(function) if function is not None else ""
        for name, pattern in FUNCTION_NEEDS.items():
            if pattern.search(body):
                item.add_marker(name)


# ---------------------------------------------------------------- shared fixtures
@pytest.fixture
def port() -> int:
    """A free TCP port on 127.0.0.1, this worker's own (support.fleet.free_port)."""
    from support.fleet import free_port

    return free_port()


@pytest.fixture
def coordinator(port):
    """A coordinator of the Robotarium library and tasks, in this process, its embedded
    router listening on `port`; quick to settle (support.fleet.ARRIVAL_QUIET_S)."""
    from support.fleet import ARRIVAL_QUIET_S, LIBRARY, TASKS

    from coalition_fleet.coordinator import Coordinator, router_config

    with Coordinator("robotarium", TASKS, LIBRARY, router_config([f"tcp/127.0.0.1:{port}"]),
                     debounce_s=0.02, settle_quiet_s=ARRIVAL_QUIET_S) as c:
        yield c


@pytest.fixture(scope="module")
def browser():
    """Debian's headless Chromium (support.browser), one per test module."""
    from support.browser import chromium

    with chromium() as b:
        yield b
