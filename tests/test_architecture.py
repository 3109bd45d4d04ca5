"""The folders are the architecture (docs/architecture.md): what each part may import."""

from __future__ import annotations

import ast
import subprocess
import sys

from support.fleet import ROOT

PKG = ROOT / "coalition_fleet"
# part → the parts of coalition_fleet it may import ("" is the package face: __version__)
ALLOWED = {
    "allocation": {"allocation"},
    "learning": {"allocation", "learning"},
    "protocol": {"allocation"},
    "fleets": {"allocation", "protocol"},
    "mavlink": {"mavlink"},
    "coordinator": {"allocation", "protocol", "fleets", "mavlink", "coordinator"},
    "location_fix": set(),  # pure: poses and task sites → LocationFix, for logs and console
    "logs": {"", "allocation", "protocol", "location_fix", "logs"},
    "console": {"allocation", "protocol", "location_fix", "console"},
    "simulation": {"fleets", "mavlink", "simulation"},
    "paper": {"allocation", "learning", "paper"},
}
NO_IO = {"zenoh", "mcap", "pymavlink", "msgpack", "socket", "http", "rich", "coalition_agent"}
SDK_MAY = {"zenoh", "msgpack"}


def imports(path):
    """Top-level names and coalition_fleet parts a file imports (at any depth)."""
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module == "coalition_fleet":  # from coalition_fleet import x
                yield from (f"coalition_fleet.{a.name}" for a in node.names)
            else:
                yield node.module


def part_of(path) -> str:
    rel = path.relative_to(PKG)
    return rel.parts[0].removesuffix(".py") if len(rel.parts) > 1 else rel.stem


def test_each_part_imports_only_what_the_architecture_allows():
    wrong = []
    for path in sorted(PKG.rglob("*.py")):
        part = part_of(path)
        if part not in ALLOWED:  # cli, demo and the package face may use everything
            continue
        for name in imports(path):
            top = name.split(".")[0]
            if top == "coalition_fleet":
                used = name.split(".")[1] if name.count(".") else ""
                if used == "__version__":
                    used = ""
                if used not in ALLOWED[part] and used != part:
                    wrong.append(f"{path.relative_to(ROOT)} imports {name}")
            elif part in ("allocation", "location_fix") and top in NO_IO:
                wrong.append(f"{path.relative_to(ROOT)} (pure) imports {name}")
    assert not wrong, "\n".join(wrong)


def test_the_robot_sdk_imports_zenoh_msgpack_and_the_standard_library_only():
    stdlib = set(sys.stdlib_module_names)
    wrong = [f"{p.name}: {n}" for p in (ROOT / "agents" / "coalition_agent").glob("*.py")
             for n in imports(p)
             if n.split(".")[0] not in stdlib | SDK_MAY | {"coalition_agent", "__future__"}]
    assert not wrong, wrong


def test_a_simulated_robot_loads_neither_the_solver_nor_numpy():
    code = ("import sys, coalition_fleet.simulation.robot; "
            "print(sorted(m for m in ('numpy', 'scipy', 'proxsuite', 'sklearn', "
            "'coalition_fleet.allocation') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"


CORE = ("events", "commands", "config", "state", "planner", "core", "planning", "membership",
        "leadership", "refusals", "queries", "assign", "task_book")


def test_the_coordinator_s_core_has_no_bus_no_threads_and_no_clock_of_its_own():
    """The functional core (docs/architecture.md) takes events and gives commands: what it
    decides is a function of what it was told, so tests drive it with a fake clock."""
    shell_only = NO_IO | {"threading", "queue", "asyncio", "coalition_fleet.coordinator.daemon",
                          "coalition_fleet.allocation.anytime"}
    wrong = [f"{name}.py imports {n}" for name in CORE
             for n in imports(PKG / "coordinator" / f"{name}.py")
             if n.split(".")[0] in shell_only or n in shell_only]
    assert not wrong, wrong
    timed = [name for name in ("events", "commands", "config", "state", "planner", "core",
                               "task_book")
             if "time" in set(imports(PKG / "coordinator" / f"{name}.py"))]
    assert not timed, timed
