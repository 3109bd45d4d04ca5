"""Every subcommand, driven with random arguments and files: never a traceback (issue 16).

Each example is one command line: a subcommand, a random subset of its options, each given a
value drawn from a pool of hostile and ordinary ones (numbers out of range, not numbers,
missing, directory, garbage and valid files, unreachable routers), sometimes a stray token.
The property: argparse refuses (exit 2, its usage message), or the command ends with 0, or
with 2 and one line on stderr (`solve`: one per file it could not solve); nothing else
escapes, and no output holds a traceback.

Commands are bounded so that every example ends quickly: long-running commands always get a
`--seconds` from the pool (0 or invalid), network clients only unreachable routers, and
`demo` and `experiment`, whose valid runs take minutes, always one invalid value.
"""

from __future__ import annotations

import contextlib
import io
import signal

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support.fleet import ROOT, free_port
from support.fuzz import time_limit

from coalition_fleet.cli import main

HOSTILE_NUMBERS = ["0", "-1", "-0", "nan", "inf", "-inf", "1e999", "abc", "", "10**3",
                   "99999999999999999999999", "0x10", "1e-320", "3601"]
# mostly ordinary values, so that most command lines get past argparse to the command
NUMBERS = HOSTILE_NUMBERS + ["1", "2.5", "0.5", "3", "10", "2"] * 4
BAD_NUMBERS = ["-1", "nan", "inf", "abc", "", "-inf"]
NAMES = ["robotarium", "demo", "a b", "x" * 65, "é", "", "-", "fleet/evil", "ground-1"]
ENDPOINTS = ["garbage", "tcp/", "tcp/127.0.0.1:0", "udp/127.0.0.1:1", "tcp/[::1", ""]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """name → path of every kind of file the pools offer (made once)."""
    d = tmp_path_factory.mktemp("cli-fuzz")
    (d / "empty").write_text("")
    (d / "garbage").write_bytes(b"\x00\xffnot anything\x89PNG")
    (d / "deep.json").write_text("[" * 100_000)
    (d / "list.json").write_text("[1, 2, 3]")
    (d / "bad.toml").write_text("[[species]]\nname = 1\n")
    (d / "one.toml").write_text('fleet = "fz"\n[[species]]\nname = "g"\ncount = 1\n'
                                'traits = { payload_lb = 1.0 }\n')
    (d / "dir").mkdir()
    (d / "taken").write_text("an existing file")
    assert main(["learn", str(ROOT / "examples" / "robotarium-demos.json"),
                 "--out", str(d / "strategies.json")]) == 0
    return {
        "missing": str(d / "missing.json"), "empty": str(d / "empty"),
        "garbage": str(d / "garbage"), "deep": str(d / "deep.json"),
        "list": str(d / "list.json"), "bad_toml": str(d / "bad.toml"),
        "dir": str(d / "dir"), "taken": str(d / "taken"),
        "problem": str(ROOT / "examples" / "robotarium.json"),
        "demos": str(ROOT / "examples" / "robotarium-demos.json"),
        "fleet": str(d / "one.toml"),
        "tasks": str(ROOT / "agents" / "fleets" / "robotarium-tasks.toml"),
        "strategies": str(d / "strategies.json"),
        "log": str(ROOT / "coalition_fleet" / "paper" / "scenarios" / "robotarium-demos.mcap"),
        "security": str(ROOT / "examples" / "security" / "router.json5"),
        "_dir": str(d),
    }


def any_file(files, *valid: str):
    """A path: one of the hostile ones, or one of the `valid` kinds."""
    hostile = ["missing", "empty", "garbage", "deep", "list", "dir", "taken", "bad_toml"]
    return st.sampled_from(hostile + list(valid) * 4).map(lambda k: files[k])


def out_path(files):
    """Where a command may write: new paths (some in a missing folder), taken ones."""
    d = files["_dir"]
    return st.one_of(st.integers(0, 10**6).map(lambda i: f"{d}/new-{i}.out"),
                     st.sampled_from([f"{d}/missing/x.out", files["dir"], files["taken"], ""]))


def options(table: dict[str, st.SearchStrategy]):
    """A random subset of `table`'s options with values ("" flags: present or not)."""
    def build(chosen):
        return [tok for flag, value in chosen for tok in ([flag] if value is None
                                                             else [flag, value])]
    items = [st.tuples(st.just(f), v) for f, v in table.items()]
    return st.lists(st.one_of(*items), max_size=len(table)).map(build) if items else st.just([])


FLAG = st.none()  # an option without a value


def commands(files, closed: str):
    num = st.sampled_from(NUMBERS)
    bad = st.sampled_from(BAD_NUMBERS)
    name = st.sampled_from(NAMES)
    unreachable = st.sampled_from([closed] * 4 + ENDPOINTS)
    seconds = st.sampled_from(["0"] * 6 + ["-1", "nan", "abc"])
    listen = st.sampled_from([f"tcp/127.0.0.1:{free_port()}"] * 4 + ENDPOINTS)
    config = any_file(files, "security")

    def cmd(name_, positional, table, always=()):
        return st.tuples(st.just([name_]), positional, options(table),
                         *[st.tuples(st.just(f), v).map(list) for f, v in always]).map(
            lambda parts: [tok for p in parts for tok in p])

    files_of = lambda *valid: st.lists(any_file(files, *valid), min_size=0, max_size=2)  # noqa: E731
    return st.one_of(
        cmd("solve", files_of("problem"), {
            "--strategies": any_file(files, "demos"), "--json": FLAG,
            "--mode": st.sampled_from(["auto", "strict", "relaxed", "best"]),
            "--time-limit": num}),
        cmd("learn", files_of("demos"), {
            "--plots": out_path(files), "--executed-plans": FLAG,
            "--strategies": num, "--distance-threshold": num,
            "--linkage": st.sampled_from(["ward", "single", "nearest"]), "--standardize": FLAG},
            always=[("--out", out_path(files))]),
        cmd("experiment", st.sampled_from([[], ["numerical"], ["grid"], ["nope"]]), {
            "--out": out_path(files), "--quick": FLAG}, always=[("--seed", bad)]),
        cmd("demo", st.just([]), {"--listen": listen, "--console-port": num},
            always=[("--seconds", bad)]),
        cmd("coordinator", st.just([]), {
            "--fleet": name, "--connect": unreachable, "--zenoh-config": config,
            "--grouping": st.sampled_from(["species", "traits", "colour"]),
            "--species": any_file(files, "fleet"), "--mavlink-lost-after": num,
            "--planning-budget": num, "--improve-threshold": num, "--settle": num,
            "--settle-quiet": num, "--record": out_path(files), "--rotate-mb": num,
            "--rotate-s": num, "--flush-s": num},
            always=[("--tasks", any_file(files, "tasks")),
                    ("--strategies", any_file(files, "strategies", "demos")),
                    ("--listen", listen), ("--seconds", seconds)]),
        cmd("router", st.just([]), {"--connect": unreachable, "--zenoh-config": config},
            always=[("--listen", listen), ("--seconds", seconds)]),
        cmd("record", st.just([]), {
            "--fleet": name, "--zenoh-config": config,
            "--rotate-mb": num, "--rotate-s": num, "--flush-s": num},
            always=[("--out", out_path(files)), ("--connect", unreachable),
                    ("--seconds", seconds)]),
        cmd("log", st.tuples(st.sampled_from(["info", "recover", "delete"]),
                             any_file(files, "log")).map(list), {"--out": out_path(files)}),
        cmd("replay", any_file(files, "log").map(lambda f: [f]), {
            "--speed": num, "--types": st.sampled_from(["plan/1", "x"]),
            "--topics": name, "--hold": FLAG},
            always=[("--connect", unreachable)]),
        cmd("operator", st.sampled_from([["demonstrate"], ["console"], ["dance"], []]), {
            "--fleet": name, "--port": num, "--assignment": st.sampled_from(
                ['{"move_debris": {"ground": 1}}', "{", "[]", '{"x": {"y": -1}}', ""]),
            "--operator": name, "--zenoh-config": config},
            always=[("--connect", unreachable), ("--seconds", seconds)]),
        cmd("agents", any_file(files, "fleet").map(lambda f: [f]), {
            "--kill-every": num, "--add-every": num, "--seed": num, "--zenoh-config": config},
            always=[("--connect", unreachable), ("--seconds", seconds)]),
    )


def run(argv: list[str]) -> tuple[int, str]:
    """main(argv) in this process: (exit status, stdout + stderr).  Signal handlers a
    command installs (SIGINT, SIGTERM) are put back, so the next example starts clean."""
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), time_limit(60):
            try:
                code = main(argv)
            except SystemExit as exc:  # argparse: usage and a reason, exit 2 (or 0: --help)
                code = exc.code if isinstance(exc.code, int) else 2
                assert code in (0, 2), argv
                return -code - 1, out.getvalue() + err.getvalue()  # marked as argparse's
    finally:
        for s, h in saved.items():
            signal.signal(s, h)
    return code, out.getvalue() + "\n" + err.getvalue()


@pytest.mark.slow
def test_every_subcommand_with_random_arguments_and_files_never_shows_a_traceback(files):
    closed = f"tcp/127.0.0.1:{free_port()}"  # nobody listens here
    seen: dict[str, set[int]] = {}

    @settings(max_examples=500, deadline=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(argv=commands(files, closed),
           stray=st.one_of(st.none(), st.sampled_from(["--nope", "-x", "--", "--seconds"])))
    def check(argv, stray):
        if stray is not None:
            argv = argv + [stray]
        code, text = run(argv)
        assert "Traceback" not in text, (argv, text[-3000:])
        seen.setdefault(argv[0], set()).add(code)
        if code < 0:  # argparse refused: its own usage message
            assert "usage:" in text or code == -1, (argv, text[-1000:])
            return
        assert code in (0, 2), (argv, code, text[-2000:])
        if code == 2:
            lines = [ln for ln in text.splitlines() if ln.strip().startswith("coalition-fleet:")]
            # one line; `solve` says one for each file it could not solve, and goes on
            assert 1 <= len(lines) <= (len(argv) if argv[0] == "solve" else 1), \
                (argv, text[-2000:])

    check()
    print({cmd: sorted(codes) for cmd, codes in seen.items()})  # -3: argparse refused
    # the examples reached every subcommand, and past argparse in most of them
    assert set(seen) == {"solve", "learn", "experiment", "demo", "coordinator", "router",
                         "record", "log", "replay", "operator", "agents"}, seen
    assert sum(2 in codes for codes in seen.values()) >= 8, seen  # our own refusals
    assert sum(0 in codes for codes in seen.values()) >= 4, seen  # and runs that worked
