"""Before and after on the same machine, in one run: a benchmark run against two source trees.

    .venv/bin/python benchmarks/trees.py --before /work/before --after . [--rounds 3]
        [--order alternate|abba] [--floor 0.05] [--out OUT.json] [--logs DIR]
        -- bus.py --agents 13 --losses 10

A change is judged by figures measured before and after it, and on a shared, loaded machine
a figure moves more from one hour to the next than most changes move it.  So both trees run
in one invocation, alternately (before, after, before, after, …; `--order abba` runs
before, after, after, before, … so that a steady drift in the machine's load favours
neither), each run a fresh process of the same benchmark script: the one beside this file,
so that the harness is the same and only the code under test differs.

The tree under test is chosen by the environment variable COALITION_TREE (a source tree:
its `coalition_fleet/` and `agents/coalition_agent/` are imported).  `bus.py` and `fleet.py`
call `use_tree()` first thing, which puts that tree and its `agents/` first on sys.path
(ahead of the editable installs, whose finder comes after the path) and on PYTHONPATH, so
that multiprocessing's spawned children (they re-run the script) and subprocesses such as
`python -m coalition_fleet.cli coordinator` import the same tree; `imported()` tells each
process where its packages came from, and the benchmarks refuse to run on a mismatch.

Each run writes its figures with `--json` (added here: the command must not give it):
`figures` (name → value), `better` (name → "lower", "higher", or "info"/"control" for
figures not judged: offered load, and raw Zenoh beside us, a check of the machine's noise)
and `samples`.  Per figure the driver prints the median of the runs of each tree, the ratio
after/before, and a verdict.  After is **worse** when its median lies beyond every before
run in the bad direction *and* by more than `--floor` (5 %) of the before median:

- the before runs' range is the run-to-run noise of this machine within this invocation (the
  alternation spreads the load's drift over both trees); an after median within it cannot be
  told from another before run;
- the floor keeps a near-constant figure (two before runs that happen to agree) from being
  called worse for a difference no one would act on; with fewer than 3 rounds the range is a
  poor estimate of the noise, which the output says.

"better" is the same test the other way.  `--out` keeps everything: the runs' own JSON, the
trees (path, `git describe --dirty`), the load, and the per-figure summary; the exit status
is 1 if a figure is worse or a run failed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ENV = "COALITION_TREE"
HERE = Path(__file__).resolve().parent
PACKAGES = ("coalition_fleet", "coalition_agent")


def tree_paths(root: Path) -> list[str]:
    """What goes first on the path for a tree: the tree (coalition_fleet) and its agents/
    (coalition_agent)."""
    return [str(root), str(root / "agents")]


def use_tree(default: Path) -> Path:
    """The tree COALITION_TREE names (else `default`), put first on sys.path and on
    PYTHONPATH (so that spawned children and subprocesses import it too); call before
    importing coalition_fleet or coalition_agent."""
    tree = Path(os.environ.get(ENV) or default).resolve()
    if not all((tree / d).is_dir() for d in ("coalition_fleet", "agents/coalition_agent")):
        raise SystemExit(f"{ENV}={tree}: not a coalition-fleet tree (no coalition_fleet/ or "
                         "agents/coalition_agent/)")
    paths = tree_paths(tree)
    if sys.path[:2] != paths:  # a spawned child inherits the parent's path, then re-runs this
        sys.path[:0] = paths
    rest = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p and p not in paths]
    os.environ["PYTHONPATH"] = os.pathsep.join(paths + rest)
    os.environ[ENV] = str(tree)  # children resolve the same tree, whatever their cwd
    return tree


def imported() -> dict[str, str]:
    """Where this process's coalition_fleet and coalition_agent come from."""
    import coalition_agent

    import coalition_fleet

    return {"coalition_fleet": coalition_fleet.__file__,
            "coalition_agent": coalition_agent.__file__}


def wrong(files: dict[str, str], tree: Path) -> list[str]:
    """The packages in `files` (as `imported()` gives) that are not from `tree`."""
    return [f"{name} from {path}" for name, path in files.items()
            if not Path(path).resolve().is_relative_to(tree)]


def check(files: dict[str, str], tree: Path, who: str) -> None:
    """Print where `who` imported from; exit if any of it is not `tree`."""
    print(f"{who}: " + ", ".join(f"{k} {v}" for k, v in files.items()), flush=True)
    bad = wrong(files, tree)
    if bad:
        raise SystemExit(f"{who} imported {'; '.join(bad)}, not {tree}")


def describe(tree: Path) -> dict:
    """A tree as results name it: its path and `git describe --always --dirty`."""
    got = subprocess.run(["git", "-C", str(tree), "describe", "--always", "--dirty"],
                         capture_output=True, text=True)
    return {"path": str(tree), "git": got.stdout.strip() or None}


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


# ---------------------------------------------------------------------- the driver
def schedule(rounds: int, order: str) -> list[str]:
    """The trees in the order they run: before, after, … or, for abba, pairs that swap."""
    out = []
    for r in range(rounds):
        pair = ["before", "after"]
        out += pair[::-1] if order == "abba" and r % 2 else pair
    return out


def run_one(label: str, k: int, tree: Path, command: list[str], logs: Path,
            timeout: float | None) -> dict:
    """One run of the benchmark against `tree`; its output is shown and kept in `logs`."""
    out_json = logs / f"{k:02d}-{label}.json"
    log = logs / f"{k:02d}-{label}.log"
    cmd = [sys.executable, *command, "--json", str(out_json)]
    env = dict(os.environ, **{ENV: str(tree)})
    t0 = time.monotonic()
    print(f"\n=== run {k + 1} ({label}: {tree}) {' '.join(cmd[1:])}", flush=True)
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, env=env)
        timer = threading.Timer(timeout, proc.kill) if timeout else None
        if timer:
            timer.start()
        assert proc.stdout is not None
        for line in proc.stdout:  # the benchmark's own lines, as they come
            f.write(line)
            print(f"  [{label}] {line}", end="", flush=True)
        rc = proc.wait()
        if timer:
            timer.cancel()
    seconds = time.monotonic() - t0
    result = {"tree": label, "run": k + 1, "rc": rc, "seconds": round(seconds, 1),
              "log": str(log)}
    try:
        result["json"] = json.loads(out_json.read_text())
    except (OSError, ValueError) as exc:
        result["json"] = None
        result["error"] = f"no JSON from the run: {exc}"
    else:  # the benchmark says which tree it imported: the one asked for, or no result
        ran = (result["json"].get("tree") or {}).get("path")
        if ran != str(tree):
            result["error"] = f"the run imported {ran}, not {tree}"
            result["json"] = None
    print(f"=== run {k + 1} ({label}) exited {rc} after {seconds:.0f} s", flush=True)
    return result


def verdict(before: list[float], after: list[float], better: str, floor: float) -> str:
    """worse / better / same (module docstring), or a reason there is none."""
    if better not in ("lower", "higher"):
        return better
    if not before or not after:
        return "missing"
    mb, ma = statistics.median(before), statistics.median(after)
    margin = floor * abs(mb)
    sign = 1 if better == "lower" else -1  # > 0: after is bad-ward of before
    if sign * (ma - mb) > margin and sign * ma > max(sign * b for b in before):
        return "WORSE"
    if sign * (mb - ma) > margin and sign * ma < min(sign * b for b in before):
        return "better"
    return "same"


def summarise(runs: list[dict], floor: float) -> dict:
    """Per figure: each tree's values and median, after/before, the before range, a verdict."""
    names: dict[str, str] = {}
    for r in runs:
        if r["json"]:
            for name in r["json"].get("figures", {}):
                names.setdefault(name, r["json"].get("better", {}).get(name, "info"))
    out = {}
    for name, better in names.items():
        vals = {t: [r["json"]["figures"][name] for r in runs
                    if r["tree"] == t and r["json"] and isinstance(
                        r["json"]["figures"].get(name), int | float)
                    and math.isfinite(r["json"]["figures"][name])]
                for t in ("before", "after")}
        med = {t: statistics.median(v) if v else None for t, v in vals.items()}
        ratio = (med["after"] / med["before"]
                 if med["before"] and med["after"] is not None else None)
        out[name] = {"better": better, "before": vals["before"], "after": vals["after"],
                     "before_median": med["before"], "after_median": med["after"],
                     "ratio": ratio,
                     "before_range": [min(vals["before"]), max(vals["before"])]
                     if vals["before"] else None,
                     "verdict": verdict(vals["before"], vals["after"], better, floor)}
    return out


def fmt(x) -> str:
    if x is None:
        return "—"
    return f"{x:.3g}" if abs(x) < 100 else f"{x:,.0f}"


def report(summary: dict, rounds: int) -> None:
    print(f"\n{'figure':34} {'before':>10} {'after':>10} {'after/before':>12}  "
          f"{'before runs':>19}  verdict")
    for name, s in summary.items():
        rng = s["before_range"]
        print(f"{name:34} {fmt(s['before_median']):>10} {fmt(s['after_median']):>10} "
              f"{fmt(s['ratio']):>12}  "
              f"{(fmt(rng[0]) + '–' + fmt(rng[1])) if rng else '—':>19}  {s['verdict']}")
    if rounds < 3:
        print(f"\n({rounds} round{'s' if rounds > 1 else ''}: the before runs' range is a "
              "weak estimate of the noise; take 3 or more for a verdict)")


def markdown(summary: dict, command: list[str], trees: dict, load: dict, rounds: int) -> str:
    """The comparison as a Markdown table, for benchmarks/history/ (and docs that quote
    today's figures): written by the run that measured it, never by hand."""
    lines = [f"`{' '.join([Path(command[0]).name, *command[1:]])}`, {rounds} rounds, "
             f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
             "", *(f"- {k}: {t['path']} at {t['git']}" for k, t in trees.items()),
             f"- load: {load['start']} → {load['end']}", "",
             "| figure | before (median) | after (median) | after/before | before runs | "
             "verdict |", "|---|---|---|---|---|---|"]
    for name, s in summary.items():
        rng = s["before_range"]
        lines.append(f"| {name} | {fmt(s['before_median'])} | {fmt(s['after_median'])} | "
                     f"{fmt(s['ratio'])} | "
                     f"{(fmt(rng[0]) + '–' + fmt(rng[1])) if rng else '—'} | {s['verdict']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, required=True, help="the tree before the change")
    ap.add_argument("--after", type=Path, required=True, help="the tree after it")
    ap.add_argument("--rounds", type=int, default=3, help="runs of each tree")
    ap.add_argument("--order", choices=("alternate", "abba"), default="alternate")
    ap.add_argument("--floor", type=float, default=0.05,
                    help="a worse median must also differ by this fraction (default 0.05)")
    ap.add_argument("--timeout", type=float, help="seconds for one run (default none)")
    ap.add_argument("--out", type=Path, help="the combined JSON")
    ap.add_argument("--markdown", type=Path, help="the comparison as a Markdown table")
    ap.add_argument("--logs", type=Path, help="each run's output and JSON (default a temp dir)")
    ap.add_argument("command", nargs=argparse.REMAINDER,
                    help="-- SCRIPT [ARGS]: a script beside this file, or a path")
    ap.add_argument("--report", type=Path, metavar="COMBINED.json",
                    help="write --markdown from an earlier run's --out, and run nothing")
    args = ap.parse_args(argv)
    if args.report:
        done = json.loads(args.report.read_text())
        text = markdown(done["summary"], done["command"], done["trees"], done["load"],
                        done["rounds"])
        if args.markdown:
            args.markdown.write_text(text)
        print(text, end="")
        return 0
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        ap.error("no benchmark: give -- SCRIPT [ARGS]")
    if "--json" in command:
        ap.error("the driver gives --json itself")
    script = Path(command[0])
    script = (script if script.is_file() else HERE / script).resolve()
    if not script.is_file():
        ap.error(f"no benchmark {command[0]} (here or in {HERE})")
    command = [str(script), *command[1:]]
    trees = {"before": args.before.resolve(), "after": args.after.resolve()}
    for label, tree in trees.items():
        if not (tree / "coalition_fleet").is_dir():
            ap.error(f"--{label} {tree}: not a coalition-fleet tree")
    logs = args.logs or Path(tempfile.mkdtemp(prefix="trees-"))
    logs.mkdir(parents=True, exist_ok=True)
    load = {"start": uptime()}
    print(f"before {describe(trees['before'])}\nafter {describe(trees['after'])}\n"
          f"load at start: {load['start']}; logs in {logs}", flush=True)
    runs = [run_one(label, k, trees[label], command, logs, args.timeout)
            for k, label in enumerate(schedule(args.rounds, args.order))]
    load["end"] = uptime()
    summary = summarise(runs, args.floor)
    report(summary, args.rounds)
    failed = [f"run {r['run']} ({r['tree']}): " + (r.get("error") or f"exit {r['rc']}")
              for r in runs if r["rc"] != 0 or not r["json"]]
    worse = [n for n, s in summary.items() if s["verdict"] == "WORSE"]
    print(f"\nload at end: {load['end']}")
    print("runs: " + ", ".join(f"{r['tree']} {r['seconds']:.0f} s" for r in runs))
    for f in failed:
        print(f"FAILED {f}")
    print(f"worse: {', '.join(worse) if worse else 'none'}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({
            "command": [Path(command[0]).name, *command[1:]], "rounds": args.rounds,
            "order": args.order, "floor": args.floor,
            "trees": {label: describe(t) for label, t in trees.items()}, "load": load,
            "summary": summary, "worse": worse, "failed": failed, "runs": runs}, indent=1))
        print(f"combined JSON: {args.out}")
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(markdown(summary, command,
                                          {k: describe(t) for k, t in trees.items()}, load,
                                          args.rounds))
        print(f"Markdown: {args.markdown}")
    return 1 if worse or failed else 0


if __name__ == "__main__":
    sys.exit(main())
