"""Bad input gets one clear line: ValueError from the API, exit status 2 from the CLI."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import pytest

from coalition_fleet import solve
from coalition_fleet.allocation.documents import parse_demonstrations

ROOT = Path(__file__).resolve().parents[1]

GOOD = {
    "traits": ["payload", "coverage"],
    "species": [{"name": "ground", "count": 5, "traits": [10.0, 2.0]},
                {"name": "aerial", "count": 4, "traits": [0.0, 3.0]}],
    "tasks": [{"name": "debris", "strategies": [[50.0, 0.0], [0.0, 8.0]]},
              {"name": "search", "strategies": [[0.0, 6.0]]}],
}

DEMOS = {
    "traits": ["payload", "coverage"],
    "tasks": ["debris", "search"],
    "demonstrations": [{"species": [{"name": "ground", "count": 7, "traits": [10.0, 2.0]}],
                        "assignment": {"debris": {"ground": 3}, "search": {"ground": 2}}}],
}


def _edit(doc, path, value):
    doc = copy.deepcopy(doc)
    target = doc
    for key in path[:-1]:
        target = target[key]
    if value is KeyError:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return doc


PROBLEM_CASES = {
    "short trait vector": (("species", 0, "traits"), [1.0], "expected 2"),
    "long strategy": (("tasks", 0, "strategies", 1), [1.0, 2.0, 3.0], "expected 2"),
    "duplicate species": (("species", 1, "name"), "ground", "duplicate species"),
    "duplicate task": (("tasks", 1, "name"), "debris", "duplicate task"),
    "duplicate trait": (("traits",), ["payload", "payload"], "non-unique"),
    "negative count": (("species", 0, "count"), -1, "minimum of 0"),
    "fractional count": (("species", 0, "count"), 2.5, "integer"),
    "string count": (("species", 0, "count"), "5", "integer"),
    "boolean count": (("species", 0, "count"), True, "integer"),
    "NaN trait": (("species", 0, "traits", 0), float("nan"), "finite"),
    "infinite requirement": (("tasks", 0, "strategies", 0, 0), float("inf"), "finite"),
    "negative trait": (("species", 1, "traits", 1), -3.0, "minimum"),
    "no tasks": (("tasks",), [], "should be non-empty"),
    "task without strategies": (("tasks", 0, "strategies"), [], "should be non-empty"),
    "no species": (("species",), [], "should be non-empty"),
    "missing traits": (("traits",), KeyError, "required"),
    "unknown mode": (("mode",), "fast", "mode"),
    "non-positive time limit": (("time_limit_s",), 0, "time_limit_s"),
    "unnamed task": (("tasks", 0, "name"), "", "name"),
}


@pytest.mark.parametrize("case", sorted(PROBLEM_CASES))
def test_problem_errors_are_one_line_value_errors(case):
    path, value, words = PROBLEM_CASES[case]
    with pytest.raises(ValueError) as err:
        solve(_edit(GOOD, path, value))
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("problem:")
    assert words in msg, msg


def test_not_an_object():
    with pytest.raises(ValueError, match="expected a JSON object"):
        solve([1, 2])


DEMO_CASES = {
    "over-assigned": (("demonstrations", 0, "assignment", "debris", "ground"), 6,
                      "assigns 8 'ground' robots but the team has 7"),
    "unknown task": (("demonstrations", 0, "assignment", "dig"), {"ground": 1}, "unknown task"),
    "unknown species": (("demonstrations", 0, "assignment", "search"), {"boat": 1},
                        "unknown species"),
    "negative assignment": (("demonstrations", 0, "assignment", "search", "ground"), -2,
                            "minimum of 0"),
    "fractional assignment": (("demonstrations", 0, "assignment", "search", "ground"), 1.5,
                              "integer"),
    "wrong trait count": (("demonstrations", 0, "species", 0, "traits"), [1.0, 2.0, 3.0],
                          "expected 2"),
    "no demonstrations": (("demonstrations",), [], "should be non-empty"),
}


@pytest.mark.parametrize("case", sorted(DEMO_CASES))
def test_demonstration_errors(case):
    path, value, words = DEMO_CASES[case]
    with pytest.raises(ValueError) as err:
        parse_demonstrations(_edit(DEMOS, path, value))
    assert "\n" not in str(err.value) and words in str(err.value), str(err.value)


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "coalition_fleet.cli", *args],
                          capture_output=True, text=True, cwd=cwd, timeout=120)


@pytest.mark.parametrize("content", [
    "{not json",
    json.dumps(_edit(GOOD, ("species", 0, "count"), -4)),
    json.dumps(_edit(GOOD, ("tasks",), [])),
    "\x00\xff\xfe binary",
    '{"traits": ["a"], "species": [{"name": "g", "count": 1, "traits": [NaN]}], '
    '"tasks": [{"name": "t", "strategies": [[1]]}]}',
])
def test_cli_user_errors_exit_2_without_traceback(tmp_path, content):
    f = tmp_path / "problem.json"
    f.write_bytes(content.encode("utf-8", "surrogateescape") if isinstance(content, str)
                  else content)
    out = _cli("solve", str(f))
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("coalition-fleet: ") and str(f) in lines[0]


@pytest.mark.slow
def test_cli_missing_file_and_learn_errors(tmp_path):
    out = _cli("solve", str(tmp_path / "nope.json"))
    assert out.returncode == 2 and "cannot read" in out.stderr and "Traceback" not in out.stderr
    bad = tmp_path / "demos.json"
    bad.write_text(json.dumps(_edit(DEMOS, ("demonstrations", 0, "assignment", "debris",
                                            "ground"), 6)))
    out = _cli("learn", str(bad), "--out", str(tmp_path / "s.json"))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "has 7" in out.stderr and not (tmp_path / "s.json").exists()


def test_cli_keeps_going_after_a_bad_file(tmp_path):
    good = tmp_path / "good.json"
    good.write_text(json.dumps(GOOD))
    bad = tmp_path / "bad.json"
    bad.write_text("[]")
    out = _cli("solve", str(bad), str(good), "--json")
    assert out.returncode == 2
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    assert [r["file"] for r in rows] == [str(good)] and rows[0]["status"] == "optimal"


@pytest.mark.parametrize("traits, reason", [
    ({"": None, b"": None}, "not a string"),  # found by hypothesis: crashed the validator
    ({"a": b"\x00"}, "bytes"),
    ({"a": [[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[1.0]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]}, "nested"),
])
def test_bus_messages_carry_what_json_carries_and_nothing_else(traits, reason):
    import msgpack

    from coalition_fleet.protocol import decode

    payload = msgpack.packb({"schema": "advertisement/1", "id": "a", "species": "s",
                             "traits": traits}, use_bin_type=True)
    with pytest.raises(ValueError, match=reason) as err:
        decode(payload, "advertisement/1")
    assert "\n" not in str(err.value)


def test_rejection_classes_are_bounded_whatever_the_names_in_them():
    """A task name holding both quote marks once made every bad status its own class
    (267,553 classes in 30 s from one robot); classes are now our wording, at most 64."""
    from coalition_fleet.protocol import MAX_CLASSES, Rejections

    r = Rejections()
    for i in range(5000):
        r.add("k", f"status for unknown task {'a' + chr(39) * (i % 3) + chr(34) + str(i)!r}")
        r.add("k", f"free text {chr(97 + i % 26) * (1 + i % 40)} without quotes")
    assert r.total == 10_000 and len(r.counts) <= MAX_CLASSES
    assert r.counts["status for unknown task"] == 5000
    assert len(r.recent) == r.keep


@pytest.mark.slow
def test_a_zenoh_configuration_nested_deeply_is_refused_not_a_crash(tmp_path):
    """Found by tests/test_cli_fuzz.py: zenoh's parser overflows its stack (SIGSEGV) on a
    configuration nested 100,000 deep, so `--zenoh-config` crashed whatever read it.  Now
    the file is checked first (coalition_agent.load_config)."""
    deep = tmp_path / "deep.json5"
    deep.write_text("{a: " * 100_000 + "1" + "}" * 100_000)
    for args in (["router", "--zenoh-config", str(deep), "--seconds", "0"],
                 ["record", "--out", str(tmp_path / "r.mcap"), "--zenoh-config", str(deep),
                  "--seconds", "0"],
                 ["agents", str(ROOT / "agents/fleets/robotarium.toml"), "--zenoh-config",
                  str(deep), "--seconds", "0"]):
        out = _cli(*args)
        assert out.returncode == 2, (args, out.returncode, out.stderr[-500:])
        assert out.stderr.strip() == f"coalition-fleet: zenoh configuration {deep}: nested " \
                                     "100000 deep, at most 64", out.stderr
