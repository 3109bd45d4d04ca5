"""The command line end to end: solve tables and JSON lines, team files with a library."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
from support.fleet_scale import teams as fleet_teams

from coalition_fleet import solve
from coalition_fleet.allocation.documents import schema, validate

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "robotarium.json"


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "coalition_fleet.cli", *args],
                          capture_output=True, text=True, timeout=300)


def test_robotarium_example_meets_every_strategy():
    """The paper's test team can meet one strategy of each task exactly in count terms."""
    res = solve(json.loads(EXAMPLE.read_text()))
    validate(res, "result")
    assert res["status"] == "optimal" and not res["relaxed"]
    assert all(t["met"] for t in res["tasks"])
    by_task = {t["name"]: t["assignment"] for t in res["tasks"]}
    assert by_task["move_debris"]["ground"] == 5
    assert by_task["search_urban"]["aerial"] == 4
    assert by_task["retrieve_narrow"]["mini_ground"] == 3
    assert res["unassigned"] == {"ground": 0, "aerial": 0, "mini_ground": 0, "mini_aerial": 1}


def test_solve_json_lines_one_per_file(tmp_path):
    second = tmp_path / "small.json"
    doc = json.loads(EXAMPLE.read_text())
    doc["species"][0]["count"] = 1  # now under-resourced for both debris strategies
    second.write_text(json.dumps(doc))
    out = _cli("solve", str(EXAMPLE), str(second), "--json")
    assert out.returncode == 0, out.stderr
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    assert [r["file"] for r in rows] == [str(EXAMPLE), str(second)]
    for r in rows:
        jsonschema.validate({k: v for k, v in r.items() if k != "file"}, schema("result"))
    assert rows[1]["relaxed"] and rows[1]["notes"]


@pytest.mark.slow  # five fleet-scale searches of up to a second each
def test_solve_json_on_the_fleet_scale_teams():
    """The fleet-scale teams (8 tasks, 10 species) through `solve --json`: every row is valid
    JSON of the result schema (it once crashed on a numpy int), adds up, and its bound does
    not exceed Gurobi's best allocation.  What each search reaches in its second depends on
    the machine's load, so nothing here depends on how far it got."""
    fleet = fleet_teams()
    out = _cli("solve", *(str(t["file"]) for t in fleet), "--json", "--time-limit", "1")
    assert out.returncode == 0, out.stderr
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    assert [r["file"] for r in rows] == [str(t["file"]) for t in fleet]
    for t, r in zip(fleet, rows):
        res = {k: v for k, v in r.items() if k != "file"}
        jsonschema.validate(res, schema("result"))
        assert isinstance(res["stats"]["nodes"], int)
        assert isinstance(res["stats"]["qp_solves"], int)
        counts = {s["name"]: s["count"] for s in t["doc"]["species"]}
        for name, n in counts.items():
            assert sum(task["assignment"][name] for task in res["tasks"]) + \
                res["unassigned"][name] == n
        assert res["objective"] == pytest.approx(sum(task["mismatch"] for task in res["tasks"]),
                                                 rel=1e-9)
        bound = res["stats"]["bound"]
        assert bound <= res["objective"] * (1 + 1e-9)
        assert bound <= t["objective"] * (1 + 1e-6)  # a lower bound, below any allocation
        if t["mode"] == "relaxed":  # no allocation meets every requirement
            assert res["relaxed"]
            assert res["objective"] >= t["objective"] * (1 - 1e-6)  # Gurobi proved it
        if not res["relaxed"]:
            assert all(task["met"] for task in res["tasks"])


def test_solve_table(tmp_path):
    out = _cli("solve", str(EXAMPLE))
    assert out.returncode == 0, out.stderr
    assert "optimal" in out.stdout and "move_debris" in out.stdout
    assert "idle robots: 1 mini_aerial" in out.stdout


def test_solve_table_fits_80_columns(tmp_path):
    """Issue 18: at 80 columns every header and name was cut ("move…", "stra…").  A table
    wider than the terminal turns round: tasks as columns, one row per field."""
    out = subprocess.run([sys.executable, "-m", "coalition_fleet.cli", "solve", str(EXAMPLE)],
                         capture_output=True, text=True, timeout=300,
                         env={**os.environ, "COLUMNS": "80"})
    assert out.returncode == 0, out.stderr
    assert "…" not in out.stdout and max(map(len, out.stdout.splitlines())) <= 80
    for name in ("move_debris", "search_urban", "retrieve_narrow", "payload_lb", "strategy"):
        assert name in out.stdout


@pytest.mark.slow
def test_team_file_with_strategy_library(tmp_path):
    doc = json.loads(EXAMPLE.read_text())
    lib = tmp_path / "strategies.json"
    lib.write_text(json.dumps({"traits": doc["traits"], "tasks": doc["tasks"]}))
    team = tmp_path / "team.json"
    team.write_text(json.dumps({"species": doc["species"]}))
    out = _cli("solve", "--strategies", str(lib), str(team), "--json", "--mode", "strict")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["objective"] == solve(doc)["objective"]
    team.write_text(json.dumps({"traits": ["x"], "species": doc["species"]}))
    out = _cli("solve", "--strategies", str(lib), str(team))
    assert out.returncode == 2 and "differ" in out.stderr


@pytest.mark.slow
def test_learn_then_solve_end_to_end(tmp_path):
    """Bundled Robotarium demonstrations → learned library (the paper's two strategies per
    task) → the paper's test team meets a learned strategy for every task."""
    lib = tmp_path / "strategies.json"
    plots = tmp_path / "plots"
    out = _cli("learn", str(ROOT / "examples" / "robotarium-demos.json"), "--out", str(lib),
               "--plots", str(plots))
    assert out.returncode == 0, out.stderr
    doc = json.loads(lib.read_text())
    validate(doc, "strategies")
    assert [len(t["strategies"]) for t in doc["tasks"]] == [2, 2, 2]
    assert sorted(p.name for p in plots.iterdir()) == [
        "move-debris.png", "retrieve-narrow.png", "search-urban.png"]
    demos = json.loads((ROOT / "examples" / "robotarium-demos.json").read_text())
    for t in doc["tasks"]:
        covered = sum(t["name"] in d["assignment"] for d in demos["demonstrations"])
        assert sum(t["support"]) == covered
    team = tmp_path / "team.json"
    team.write_text(json.dumps({"species": json.loads(EXAMPLE.read_text())["species"]}))
    out = _cli("solve", "--strategies", str(lib), str(team), "--json", "--mode", "relaxed")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    by_task = {t["name"]: t["assignment"] for t in res["tasks"]}
    assert by_task["move_debris"]["ground"] == 5 and by_task["search_urban"]["aerial"] == 4
    assert by_task["retrieve_narrow"]["mini_ground"] == 3


@pytest.mark.slow
def test_example_demonstrations_are_reproducible(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "make_robotarium_demos.py"),
                          "--out", str(tmp_path / "d.json")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert json.loads((tmp_path / "d.json").read_text()) == json.loads(
        (ROOT / "examples" / "robotarium-demos.json").read_text())


@pytest.mark.slow
def test_operator_console_serves_then_exits_and_reports_a_taken_port_as_a_user_error():
    import socket
    import urllib.request

    from support.fleet import ARRIVAL_QUIET_S, LIBRARY, free_port

    from coalition_fleet.coordinator import Coordinator, router_config
    from coalition_fleet.fleets import TaskSpec

    zport, web = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{zport}"
    with Coordinator("robotarium", [TaskSpec(t) for t in LIBRARY.task_names], LIBRARY,
                     router_config([ep]), settle_quiet_s=ARRIVAL_QUIET_S):
        proc = subprocess.Popen([sys.executable, "-m", "coalition_fleet.cli", "operator",
                                 "console", "--fleet", "robotarium", "--connect", ep,
                                 "--port", str(web), "--seconds", "6"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = proc.stdout.readline()
        assert f"http://127.0.0.1:{web}/" in line
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/api/state", timeout=5) as r:
            assert json.loads(r.read())["fleet"] == "robotarium"
        assert proc.wait(timeout=30) == 0
        with socket.socket() as taken:
            taken.bind(("127.0.0.1", 0))
            taken.listen()
            busy = taken.getsockname()[1]
            r = _cli("operator", "console", "--connect", ep, "--port", str(busy),
                     "--seconds", "1")
        assert r.returncode == 2 and "cannot serve on 127.0.0.1" in r.stderr
        assert "Traceback" not in r.stderr


@pytest.mark.slow
@pytest.mark.parametrize(("args", "named"), [
    (["record", "--fleet", "x", "--out", "{tmp}/r.mcap", "--connect", "tcp/127.0.0.1:1",
      "--seconds", "1"], "cannot reach the fleet's router"),
    (["replay", str(ROOT / "coalition_fleet/paper/scenarios/robotarium-demos.mcap"), "--connect",
      "tcp/127.0.0.1:1"], "cannot reach the fleet's router"),
    (["demo", "--seconds", "-5"], "argument --seconds: must be at least 0"),
    (["solve", str(EXAMPLE), "--time-limit", "-1"], "argument --time-limit: must be more than 0"),
    (["learn", str(ROOT / "examples/robotarium-demos.json"), "--out", "{tmp}/s.json",
      "--strategies", "-2"], "argument --strategies: must be at least 1"),
    (["learn", str(ROOT / "examples/robotarium-demos.json"), "--out", "{tmp}/s.json",
      "--plots", "{tmp}/taken"], "taken: File exists"),
    (["agents", str(ROOT / "agents/fleets/robotarium.toml"), "--seed", "-1"],
     "argument --seed: must be at least 0"),
    (["agents", str(ROOT / "agents/fleets/robotarium.toml"), "--species", "ground,drone"],
     "--species: drone not in"),
    # issue 35: these blamed the router, with Zenoh's Rust debug text
    (["router", "--listen", "foo", "--seconds", "1"], "argument --listen: not a Zenoh "
     "endpoint: 'foo'"),
    (["coordinator", "--tasks", str(ROOT / "agents/fleets/robotarium-tasks.toml"),
      "--strategies", str(ROOT / "examples/robotarium.json"), "--listen", "tcp/",
      "--seconds", "1"], "argument --listen: not a Zenoh endpoint: 'tcp/'"),
    (["demo", "--listen", "foo"], "argument --listen: not a Zenoh endpoint: 'foo'"),
    (["record", "--out", "{tmp}/r.mcap", "--connect", "garbage"],
     "argument --connect: not a Zenoh endpoint: 'garbage'"),
    (["replay", "{tmp}/missing.mcap"], "missing.mcap: No such file or directory"),
])
def test_cli_failures_are_one_line_naming_what_they_concern(tmp_path, args, named):
    """Issue 16: these printed tracebacks (zenoh.ZError, FileExistsError), did not name
    their flag, or exited 0 at once on a negative duration."""
    (tmp_path / "taken").write_text("a file where the plots' folder should go")
    out = _cli(*(a.replace("{tmp}", str(tmp_path)) for a in args))
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    last = out.stderr.strip().splitlines()[-1]
    assert named in last and ".rs:" not in last, out.stderr
    assert "router" not in last or args[0] == "router" or "router" in named, last
    assert "Json5Err" not in out.stderr and "Message {" not in out.stderr, out.stderr


@pytest.mark.slow  # a fleet or a demo process: seconds each
def test_agents_take_a_zenoh_configuration_for_every_robot(tmp_path):
    """Issue 19: a site's robots connect with the site's client configuration
    (examples/deployment/client.json5), which can say what --connect cannot, here a Zenoh
    namespace.  Every robot of `coalition-fleet agents` must then be present under it; a
    configuration that cannot be read is refused once, before any robot starts."""
    import zenoh
    from support.fleet import FLEET, free_port, wait

    port = free_port()
    router = zenoh.Config()
    router.insert_json5("mode", '"router"')
    router.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    router.insert_json5("scouting/multicast/enabled", "false")
    client = tmp_path / "client.json5"
    client.write_text(json.dumps({"mode": "client", "namespace": "site-x",
                                  "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                                  "scouting": {"multicast": {"enabled": False}}}))
    fleet = tmp_path / "fleet.toml"  # the Robotarium team without autopilots (no UDP ports)
    fleet.write_text((ROOT / "agents/fleets/robotarium.toml").read_text()
                     .replace("mavlink = true\n", ""))
    seen: set[str] = set()
    with zenoh.open(router) as session:
        sub = session.liveliness().declare_subscriber(
            "site-x/coalition/robotarium/agent/*/*/alive", history=True,
            handler=lambda s: seen.add(str(s.key_expr).split("/")[-2])
            if s.kind == zenoh.SampleKind.PUT else None)
        proc = subprocess.Popen([sys.executable, "-m", "coalition_fleet.cli", "agents",
                                 str(fleet), "--zenoh-config", str(client)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            every = {aid for aid, _ in FLEET.agents()}
            assert wait(lambda: seen >= every, 120), (sorted(seen), proc.poll())
        finally:
            proc.terminate()
            out, err = proc.communicate(timeout=60)
            sub.undeclare()
    assert "13 agents of fleet 'robotarium' started" in out, (out, err[-2000:])
    assert proc.returncode == 0, err[-2000:]  # SIGTERM stops the robots, then the command
    robots = subprocess.run(["pgrep", "-f", f"simulation.robot .*--zenoh-config {client}"],
                            capture_output=True, text=True).stdout.split()
    assert not robots, f"robots left running after SIGTERM: {robots}"
    bad = _cli("agents", str(fleet), "--zenoh-config", str(tmp_path / "missing.json5"))
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert bad.stderr.strip() == f"coalition-fleet: zenoh configuration " \
                                 f"{tmp_path / 'missing.json5'}: No such file or directory"


@pytest.mark.slow  # a fleet or a demo process: seconds each
def test_a_taken_port_is_one_line_saying_it_cannot_listen():
    """The demo's embedded router on a port something else holds printed "cannot reach the
    fleet's router" and zenoh's Rust source path (its message did not end with it, so it
    was not cut).  Now: one line, "cannot listen", no source path."""
    import socket

    from support.fleet import free_port

    port = free_port()
    with socket.socket() as held:
        held.bind(("127.0.0.1", port))
        held.listen()
        out = _cli("demo", "--listen", f"tcp/127.0.0.1:{port}", "--seconds", "1")
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    line = out.stderr.strip()
    assert line.startswith("coalition-fleet: cannot listen: ") and "\n" not in line, line
    assert ".rs:" not in line and f"127.0.0.1:{port}" in line and "in use" in line, line


@pytest.mark.slow
def test_experiment_tables_come_through_rich_and_fit_80_columns(tmp_path):
    """Issue 35: `experiment` printed its summary's Markdown tables raw, and at 80 columns
    each row wrapped into lines no one could read.  Rendered, every table is drawn (no
    `|---|` rule), every method has its row, and no line is wider than the terminal."""
    out = subprocess.run([sys.executable, "-m", "coalition_fleet.cli", "experiment",
                          "numerical", "--quick", "--scheduler", "serial", "--out",
                          str(tmp_path / "n")], capture_output=True, text=True, timeout=600,
                         env={**os.environ, "COLUMNS": "80"})
    assert out.returncode == 0, out.stderr[-2000:]
    text = out.stdout
    assert "|---" not in text and "─" in text, text[:3000]
    assert max(map(len, text.splitlines())) <= 80
    table = (tmp_path / "n" / "summary.md").read_text()
    methods = [row.split("|")[1].strip() for row in table.split("| method |", 1)[1]
               .split("\n\n", 1)[0].splitlines()[2:]]
    assert methods and all(re.search(rf"^\s*{re.escape(m)}\s", text, re.MULTILINE)
                           for m in methods), (methods, text[:3000])


@pytest.mark.parametrize("argv", [["experiment", "robotarium", "--quick", "--out", "{tmp}"],
                                  ["learn", "examples/robotarium-demos.json", "--out",
                                   "{tmp}/s.json", "--plots", "{tmp}"]])
def test_the_paper_s_commands_without_the_paper_extra_say_what_to_install(
        argv, tmp_path, monkeypatch, capsys):
    """matplotlib, scikit-posthocs and dask are the `[paper]` extra, not the core install
    (issue 37, item 4): without them `experiment` and `learn --plots` say in one line what
    to install, exit 2, before any work."""
    from coalition_fleet.cli import main

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if not installed
    monkeypatch.chdir(Path(__file__).resolve().parents[1])
    assert main([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "coalition-fleet[paper]" in err and "matplotlib" in err, err
    assert not (tmp_path / "seed-0").exists()
