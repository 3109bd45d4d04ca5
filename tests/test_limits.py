"""Documented limits (docs/limits.md), checked before any work, with one-line refusals; and
the largest problem allowed solves within a memory cap (issue 15, finding 1)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import zenoh
from coalition_agent import client_config
from support.fleet import ARRIVAL_QUIET_S, ROOT, TASKS, free_port, subscribed

from coalition_fleet import allocate
from coalition_fleet.allocation import limits
from coalition_fleet.allocation.documents import schema
from coalition_fleet.coordinator import Coordinator, router_config
from coalition_fleet.demo import robotarium_library
from coalition_fleet.protocol import Keys


def test_the_schemas_carry_the_same_limits_as_the_code():
    problem = schema("problem")
    props, defs = problem["properties"], problem["$defs"]
    assert props["tasks"]["maxItems"] == limits.MAX_TASKS
    assert props["species"]["maxItems"] == limits.MAX_SPECIES
    assert props["traits"]["maxItems"] == limits.MAX_TRAITS
    assert defs["vector"]["maxItems"] == limits.MAX_TRAITS
    assert defs["vector"]["items"]["maximum"] == limits.MAX_VALUE
    assert defs["species"]["properties"]["count"]["maximum"] == limits.MAX_COUNT
    assert defs["task"]["properties"]["strategies"]["maxItems"] == limits.MAX_STRATEGIES
    strategies = schema("strategies")["properties"]
    assert strategies["tasks"]["maxItems"] == limits.MAX_TASKS
    assert strategies["traits"]["maxItems"] == limits.MAX_TRAITS
    demos = schema("demonstrations")["properties"]["demonstrations"]
    assert demos["maxItems"] == limits.MAX_DEMONSTRATIONS
    assert demos["items"]["properties"]["species"]["maxItems"] == limits.MAX_SPECIES


def _problem(M, S, U, P, value=1.0, count=5):
    return np.full((S, U), value), np.full(S, count), [np.full((P, U), value)] * M


@pytest.mark.parametrize(("shape", "named"), [
    (dict(M=33, S=2, U=2, P=1), "33 tasks: at most 32"),
    (dict(M=1, S=800, U=2, P=1), "800 species: at most 64"),
    (dict(M=1, S=2, U=33, P=1), "33 traits: at most 32"),
    (dict(M=1, S=2, U=2, P=257), "257 strategies of task 0: at most 256"),
    (dict(M=5, S=2, U=2, P=256), "1280 strategies in all: at most 1024"),
    (dict(M=1, S=2, U=2, P=1, count=10_001), "within [0, 10000]"),
    (dict(M=1, S=2, U=2, P=1, count=-1), "within [0, 10000]"),
    (dict(M=1, S=2, U=2, P=1, value=1e300), "within [0, 1e+09]"),
    (dict(M=1, S=2, U=2, P=1, value=np.nan), "finite"),
])
def test_allocate_refuses_what_is_beyond_its_limits_in_one_line(shape, named):
    with pytest.raises(ValueError) as err:
        allocate(*_problem(**shape), time_limit_s=1.0)
    assert named in str(err.value) and "\n" not in str(err.value)


def _document(S, M=1):
    return {"traits": ["payload"],
            "species": [{"name": f"s{k}", "count": 1, "traits": [1.0]} for k in range(S)],
            "tasks": [{"name": f"t{m}", "strategies": [[1.0]]} for m in range(M)]}


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "coalition_fleet.cli", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.slow
@pytest.mark.parametrize(("doc", "named"), [
    (_document(800), "species: 800 items, at most 64"),
    (_document(1, M=300_000), "tasks: 300000 items, at most 32"),  # before the schema walks them
    ({**_document(2), "species": [{"name": "a", "count": 1, "traits": [1e300]}]},
     "greater than the maximum of 1000000000"),
])
def test_the_cli_refuses_oversized_problems_with_exit_2_and_one_line(tmp_path, doc, named):
    f = tmp_path / "problem.json"
    f.write_text(json.dumps(doc))
    out = _cli("solve", str(f))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and named in lines[0], out.stderr


@pytest.mark.slow
def test_the_cli_refuses_a_file_over_16_mib_unread(tmp_path):
    f = tmp_path / "problem.json"
    with f.open("wb") as out:
        out.truncate(16 * 1024 * 1024 + 1)  # sparse: nothing to parse, nothing read
    out = _cli("solve", str(f))
    assert out.returncode == 2 and "at most 16777216" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_the_solve_query_refuses_800_species_and_the_coordinator_answers_on():
    """The 57 KB query that once took the coordinator to 3 GiB and a kill."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("robotarium")
    doc = _document(800)
    doc["species"] = [{"name": f"s{k}", "count": 3, "traits": [float(k % 7)]}
                      for k in range(800)]
    with Coordinator("robotarium", TASKS, robotarium_library(), router_config([ep]),
                     settle_quiet_s=ARRIVAL_QUIET_S), \
            zenoh.open(client_config([ep])) as s:
        assert subscribed(s, keys.agent("x", "advertisement"))
        reply = next(iter(s.get(keys.coordinator("solve"), payload=json.dumps(doc).encode(),
                                timeout=30)))
        assert reply.err is not None
        reason = reply.err.payload.to_bytes().decode()
        assert "800 items, at most 64" in reason and "\n" not in reason
        status = json.loads(next(iter(s.get(keys.coordinator("status"), timeout=10)))
                            .ok.payload.to_bytes())
        assert status["rejections"]["total"] >= 1


MAX_SIZE = """
import resource, sys
import numpy as np
resource.setrlimit(resource.RLIMIT_AS, (CAP, CAP))
from coalition_fleet import allocate
from coalition_fleet.paper.instances import numerical_design
M, S, U, P = SHAPE
inst = numerical_design(np.random.default_rng(0), 1, S=S, U=U, M=M, P=P)[0]
a = allocate(inst.Q, inst.N, inst.Y, time_limit_s=10.0)
print(a.status, a.objective is not None)
"""


@pytest.mark.slow
def test_the_largest_problem_allowed_solves_within_a_1_2_gib_address_space():
    """Address space, not resident memory, is what RLIMIT_AS caps: a 10 s solve of this
    problem peaked at 0.96 GB of it (0.5 GB resident); with the heuristics' batches
    unchunked it peaked at 1.39 GB (1.13 GB resident) and fails here.  (32 × 64 × 32 × 32,
    the other largest shape, peaked at 0.49 GB resident: docs/limits.md.)"""
    shape = (4, 64, 32, 256)  # the hungriest of the largest shapes (docs/limits.md)
    code = MAX_SIZE.replace("CAP", str(int(1.2 * 2**30))).replace("SHAPE", repr(shape))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    status, found = out.stdout.split()
    assert status in ("optimal", "time_limit") and found == "True"


@pytest.mark.slow
def test_a_plan_over_64_kib_reaches_the_recorder_the_console_and_a_robot(tmp_path):
    """Issue 15, finding 9: from about 6,500 robots the plan exceeded 64 KiB and the
    recorder and the console dropped every plan.  Fleet-wide messages may be 4 MiB now, and
    a coordinator admits at most 10,000 robots (ids of at most 64 characters), so a plan
    always fits.  1,200 robots with ids of the longest length, 64 characters, make a plan
    over 64 KiB here (one Zenoh session declaring 10,000 liveliness tokens took 75 s)."""
    import multiprocessing as mp

    from support.crowd import Watcher, crowd_process
    from support.fleet import FLEET, wait

    from coalition_fleet.console.server import Console
    from coalition_fleet.logs.recorder import Recorder
    from coalition_fleet.protocol import MAX_PAYLOAD, encode

    species = {sp.name: dict(sp.traits) for sp in FLEET.species}
    ep = f"tcp/127.0.0.1:{free_port()}"
    n = 1_200
    ids = [f"robot-{i:05d}-".ljust(64, "x") for i in range(n)]
    ctx = mp.get_context("spawn")
    commands, replies = ctx.Queue(), ctx.Queue()
    router = zenoh.open(router_config([ep]))
    crowd = ctx.Process(target=crowd_process,
                        args=(ep, "robotarium", species, ids, commands, replies))
    crowd.start()
    watcher = Watcher(ep, "robotarium")
    session = zenoh.open(client_config([ep]))
    rec = Recorder(session, "robotarium", tmp_path / "log.mcap").start()
    try:
        assert replies.get(timeout=120) == "joined"  # present before the coordinator starts
        with Console("robotarium", [ep]) as console, \
                Coordinator("robotarium", TASKS, robotarium_library(),
                            router_config([f"tcp/127.0.0.1:{free_port()}"], [ep]),
                            explain_alternatives=False, debounce_s=1.0,
                            settle_quiet_s=ARRIVAL_QUIET_S) as c:
            # (a second's debounce: the advertisements trickle in for seconds, and each
            # plan for the whole fleet would otherwise be followed by another)
            assert subscribed(session, c.keys.agent(ids[0], "advertisement"))
            commands.put("advertise")
            assert replies.get(timeout=120) == "advertise"

            def full() -> bool:
                m = c.plan.message
                return bool(m) and sum(m.get("team", {}).values()) == n

            assert wait(full, timeout=120), c.status()["adverts"]
            number = c.plan.number
            size = len(encode(c.plan.message))
            assert size > MAX_PAYLOAD  # what was dropped before
            assert wait(lambda: any(p["plan"] >= number for _, p in watcher.plans), 30)
            assert wait(lambda: (console.plan or {}).get("plan", -1) >= number, 30)
            assert wait(lambda: (rec.last(c.keys.plan) or {}).get("plan", -1) >= number, 30)
            print(f"plan for {n} robots: {size} bytes")
            commands.put("stop")
            crowd.join(timeout=60)
    finally:
        if crowd.is_alive():
            crowd.kill()
        watcher.close()
        rec.close()
        session.close()
        router.close()


def test_more_demonstrations_than_learning_takes_are_refused_before_any_clustering():
    from coalition_fleet.allocation.documents import parse_demonstrations
    from coalition_fleet.learning.learn import StrategyLearner

    demo = {"species": [{"name": "g", "count": 3, "traits": [1.0]}],
            "assignment": {"t": {"g": 1}}}
    doc = {"traits": ["payload"], "tasks": ["t"],
           "demonstrations": [demo] * (limits.MAX_DEMONSTRATIONS + 1)}
    with pytest.raises(ValueError, match="demonstrations: 5001 items, at most 5000"):
        parse_demonstrations(doc)
    ok = parse_demonstrations({**doc, "demonstrations": [demo] * 3})
    with pytest.raises(ValueError, match="5001 demonstrations: at most 5000"):
        StrategyLearner().fit(list(ok) * 1667, ["payload"], ["t"])
