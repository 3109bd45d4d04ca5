"""`coalition-fleet` command line: run a robot fleet (demo, coordinator, router, agents,
record, replay, log, operator, foxglove), solve problem files, learn strategy libraries, and
run the paper's experiments.

User errors (bad files, bad values) print one line on stderr and exit with status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

from coalition_agent import DEFAULT_FLEET
from rich.console import Console
from rich.table import Table

from coalition_fleet import __version__
from coalition_fleet.allocation.documents import library_document, load_json
from coalition_fleet.allocation.priorities import PRIORITIES
from coalition_fleet.allocation.solver import MODES, OBJECTIVES, solve
from coalition_fleet.coordinator.config import GROUPINGS, CoordinatorConfig
from coalition_fleet.paper.experiments import EXPERIMENTS

DEFAULTS = CoordinatorConfig()  # the coordinator's defaults, written once (config.py)

EXIT_USAGE = 2


class UserError(Exception):
    """An error in what the user gave us: reported in one line, exit status 2."""


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def _idle_why(res: dict, problem: dict) -> list[str]:
    """Why the idle robots stay idle, in the operator's terms (explain.idle_reasons)."""
    import numpy as np

    from coalition_fleet.allocation.explain import idle_reasons

    species = [s["name"] for s in problem.get("species", [])]
    if not res["tasks"] or not species or not any(res["unassigned"].values()):
        return []
    Q = np.array([s["traits"] for s in problem["species"]], float)
    X = np.array([[t["assignment"].get(sp, 0) for sp in species] for t in res["tasks"]])
    why = idle_reasons(Q, [np.array(t["requirement"], float) for t in res["tasks"]], X,
                       res["unassigned"], [t["name"] for t in res["tasks"]],
                       list(problem["traits"]), species, [t["strategy"] for t in res["tasks"]])
    return [r["words"] for r in why.values()]


def _print_result(console: Console, name: str, res: dict, traits: list[str],
                  problem: dict | None = None) -> None:
    st = res["stats"]
    head = f"[bold]{name}[/bold]: {res['status']}"
    if res["objective"] is not None:
        head += f", mismatch {_fmt(res['objective'])}"
    if res["relaxed"]:
        head += " [yellow](requirements relaxed: team under-resourced)[/yellow]"
    head += f"  ({st['nodes']} nodes, {st['solve_time_s'] * 1e3:.1f} ms"
    if st["gap"] and st["gap"] > 1e-9:
        head += f", gap {st['gap']:.2%}"
    console.print(head + ")")
    for note in res.get("notes", []):
        console.print(f"  note: {note}")
    for level in res.get("levels", []):
        console.print(f"  level {level['name']}: {_fmt(level['value'])} "
                      f"(bound {_fmt(level['bound'])})")
    if not res["tasks"]:
        return
    rows = []
    for t in res["tasks"]:
        robots = ", ".join(f"{c} {s}" for s, c in t["assignment"].items() if c) or "-"
        cells = [f"{_fmt(p)} / {_fmt(r)}" for p, r in zip(t["traits"], t["requirement"])]
        rows.append([t["name"], str(t["strategy"]), robots, *cells, _fmt(t["mismatch"]),
                     "yes" if t["met"] else "[red]no[/red]"])
    names = ["task", "strategy", "robots", *traits, "mismatch", "met"]
    table = Table(show_header=True, header_style="bold")
    for col in names:
        table.add_column(col, justify="left" if col in ("task", "robots") else "right")
    for row in rows:
        table.add_row(*row)
    wide = console.options.update_width(10**4)  # its natural width, not squeezed to fit
    if console.measure(table, options=wide).maximum > console.width:  # tasks as columns
        table = Table(show_header=True, header_style="bold")
        table.add_column("")
        for row in rows:
            table.add_column(row[0], justify="right", overflow="fold")
        for i, name in enumerate(names[1:], start=1):
            table.add_row(name, *(row[i] for row in rows))
    console.print(table)
    idle = ", ".join(f"{c} {s}" for s, c in res["unassigned"].items() if c) or "none"
    console.print(f"  traits shown as provided / required; idle robots: {idle}")
    for words in _idle_why(res, problem or {}):
        console.print(f"  idle, why: {words}", highlight=False)


def _problem_from(path: str, library: dict | None, args) -> dict:
    doc = load_json(path)
    if library is not None:  # FILE is a team: its species plus the library's tasks
        if not isinstance(doc, dict) or "species" not in doc:
            raise UserError(f"{path}: a team file needs a 'species' member")
        if "traits" in doc and doc["traits"] != library["traits"]:
            raise UserError(f"{path}: traits {doc['traits']} differ from the strategy "
                            f"library's {library['traits']}")
        doc = {**doc, "traits": library["traits"], "tasks": library["tasks"]}
    if isinstance(doc, dict):
        if args.mode:
            doc = {**doc, "mode": args.mode}
        if args.time_limit is not None:
            doc = {**doc, "time_limit_s": args.time_limit}
        if args.objective:
            doc = {**doc, "objective": args.objective}
    return doc


def _console() -> Console:
    """The terminal's width, or COLUMNS; 140 when piped without COLUMNS (logs keep rows)."""
    if sys.stdout.isatty() or os.environ.get("COLUMNS"):
        return Console()
    return Console(width=140)


def cmd_solve(args) -> int:
    console = _console()
    library = None
    if args.strategies:
        from coalition_fleet.allocation.documents import parse_strategies

        library = load_json(args.strategies)
        parse_strategies(library)
    failed = 0
    for path in args.files:
        try:
            problem = _problem_from(path, library, args)
            res = solve(problem)
        except (ValueError, UserError) as exc:
            msg = str(exc)
            print(f"coalition-fleet: {msg if msg.startswith(path) else f'{path}: {msg}'}",
                  file=sys.stderr)
            failed += 1
            continue
        if args.json:
            print(json.dumps({"file": path, **res}), flush=True)
        else:
            _print_result(console, path, res, problem["traits"], problem)
    return EXIT_USAGE if failed else 0


def cmd_learn(args) -> int:
    if args.plots:
        need_paper("learn --plots", ("matplotlib",))
    from coalition_fleet.allocation.documents import parse_demonstrations
    from coalition_fleet.learning.learn import StrategyLearner

    if any(str(p).endswith(".mcap") for p in args.demos):  # recorded logs
        from coalition_fleet.logs.reading import demonstrations_document

        doc = demonstrations_document(args.demos, executed_plans=args.executed_plans)
    elif len(args.demos) == 1:
        doc = load_json(args.demos[0])
    else:
        raise UserError("learn takes one DEMOS.json, or one or more LOG.mcap")
    traits, tasks, demos = parse_demonstrations(doc)
    learner = StrategyLearner(n_strategies=args.n_strategies, linkage=args.linkage,
                              standardize=args.standardize,
                              distance_threshold=args.distance_threshold)
    learner.fit(demos, traits, tasks)
    doc = library_document(learner.strategies_)
    out = Path(args.out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=2) + "\n")
    except OSError as exc:
        raise UserError(f"{out}: cannot write: {exc.strerror or exc}") from None
    console = _console()
    for t in learner.strategies_.tasks:
        console.print(f"{t.name}: {t.n_strategies} strategies "
                      f"(support {list(t.support)}; {learner.criterion_[t.name]})")
    if args.plots:
        from coalition_fleet.learning.dendrogram import plot_dendrograms

        for p in plot_dendrograms(learner, args.plots):
            console.print(f"  dendrogram: {p}")
    console.print(f"wrote {out}")
    return 0


PAPER_MODULES = {"matplotlib": "matplotlib", "scikit_posthocs": "scikit-posthocs"}


def need_paper(what: str, modules=tuple(PAPER_MODULES)) -> None:
    """The paper's code and its plots need the `[paper]` extra (matplotlib, scikit-posthocs,
    dask), which the core install leaves out: say so in one line, before any work."""
    import importlib.util

    missing = [PAPER_MODULES[m] for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise UserError(f"{what} needs {', '.join(missing)}: pip install "
                        "'coalition-fleet[paper]' (README)")


def cmd_experiment(args) -> int:
    need_paper("coalition-fleet experiment")
    from coalition_fleet.paper.experiments import engine, run_many

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a directory")
    seeds = args.seeds if args.seeds is not None else (1 if args.quick else FULL_SEEDS)
    if seeds > MAX_SEEDS:
        raise UserError(f"--seeds {seeds}: at most {MAX_SEEDS}")
    with engine.use(args.scheduler):
        summary = run_many(args.name, out, seeds, first_seed=args.seed, quick=args.quick,
                           regime=args.regime, resume=args.resume)
    from rich.markdown import Markdown

    console = _console()
    # the summaries are Markdown (for the files): rendered, their tables fit the terminal
    # (printed raw, a table's rows wrapped at 80 columns into unreadable lines)
    if seeds == 1:
        console.print(Markdown((out / "summary.md").read_text()))
        console.print(f"wrote {out}/rows.csv, summary.json, summary.md and plots "
                      f"({len(summary.get('methods', {}))} methods)")
    else:
        console.print(Markdown((out / "seeds.md").read_text()))
        console.print(f"wrote {out}/seed-<k>/ for seeds {args.seed}–{args.seed + seeds - 1}, "
                      "and seeds.json, seeds.md across them")
    return 0


def _run_until(seconds: float | None, close) -> int:
    """Serve until `seconds` pass, Ctrl-C or SIGTERM; then `close`."""
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        t0 = time.monotonic()
        while seconds is None or time.monotonic() - t0 < seconds:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        close()
    return 0


def cmd_router(args) -> int:
    import zenoh

    from coalition_fleet.coordinator import router_config

    listen = args.listen or ["tcp/127.0.0.1:7447"]
    config = router_config(listen, args.connect or [], args.zenoh_config)
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        raise UserError(f"cannot start the router: {exc}") from None
    where = f"the endpoints of {args.zenoh_config}" if args.zenoh_config else ", ".join(listen)
    _console().print(f"zenoh router {session.zid()} on {where}", highlight=False)
    return _run_until(args.seconds, session.close)


def cmd_coordinator(args) -> int:

    from coalition_fleet.allocation.documents import parse_strategies
    from coalition_fleet.coordinator import Coordinator, router_config
    from coalition_fleet.fleets import read_fleet, read_tasks

    tasks = read_tasks(args.tasks)
    library = parse_strategies(load_json(args.strategies))
    species = None
    if args.species:  # the fleet's species and their reference traits; counts unused
        species = {s.name: s.traits for s in read_fleet(args.species).species}
    config = router_config(args.listen or ["tcp/127.0.0.1:7447"], args.connect or [],
                           args.zenoh_config)
    console = _console()
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # finish the log as on Ctrl-C
    try:  # every setting checked once, by the configuration itself
        settings = CoordinatorConfig(
            grouping=args.grouping, objective=args.objective,
            mavlink_lost_after_s=args.mavlink_lost_after,
            planning_budget_s=args.planning_budget, improve_threshold=args.improve_threshold,
            settle_s=args.settle, settle_quiet_s=args.settle_quiet)
    except ValueError as exc:  # in the flags' words: "--planning-budget 0", not the field
        flags = {"grouping": "--grouping", "objective": "--objective",
                 "mavlink_lost_after_s": "--mavlink-lost-after",
                 "planning_budget_s": "--planning-budget",
                 "improve_threshold": "--improve-threshold", "settle_s": "--settle",
                 "settle_quiet_s": "--settle-quiet"}
        text = str(exc)
        for name, flag in sorted(flags.items(), key=lambda kv: -len(kv[0])):
            text = text.replace(f"{name} = ", f"{flag} ").replace(name, flag)
        raise UserError(text) from None
    with Coordinator(args.fleet, tasks, library, config, settings=settings,
                     species=species) as c:
        rec = None
        if args.record:
            from coalition_fleet.logs.recorder import Recorder

            rec = Recorder(c.session, args.fleet, args.record,
                           rotate_bytes=int(args.rotate_mb * 2**20) if args.rotate_mb else None,
                           rotate_s=args.rotate_s, flush_s=args.flush_s, metadata={
                               "strategies": {"library": json.dumps(library_document(library))},
                               "tasks": {t.name: json.dumps(t.location) for t in tasks}},
                           on_error=lambda why: (c.note(why), console.print(
                               f"[red]{why}[/red]"))).start()  # in the status; plans go on
        console.print(f"coordinator for fleet {args.fleet!r}: {len(tasks)} tasks; Ctrl-C stops")
        seen, t0 = 0, time.monotonic()
        stamp = Path(args.tasks).stat().st_mtime_ns
        try:
            while args.seconds is None or time.monotonic() - t0 < args.seconds:
                time.sleep(0.2)
                try:  # an edited TASKS.toml is the new task set
                    now = Path(args.tasks).stat().st_mtime_ns
                    if now != stamp:
                        stamp = now
                        c.set_tasks(read_tasks(args.tasks))
                except (OSError, ValueError) as exc:
                    console.print(f"[red]{args.tasks} not reloaded: {exc}[/red]")
                msg = c.plan.message
                if msg and msg["plan"] != seen:
                    seen = msg["plan"]
                    console.print(f"plan {seen} ({msg['status']}): "
                                  + (msg.get("explanation") or {}).get("summary", ""))
        except KeyboardInterrupt:
            pass
        finally:
            if rec is not None:
                rec.close()
                console.print(f"wrote {', '.join(map(str, rec.files))}", highlight=False)
    return 0


def cmd_agents(args) -> int:
    import random

    from coalition_fleet.fleets import read_fleet
    from coalition_fleet.simulation.fleet import SimulatedFleet

    spec = read_fleet(args.fleet_file)
    if args.species:  # one site's share of the fleet (docs/deployment.md)
        wanted = args.species.split(",")
        unknown = sorted(set(wanted) - {s.name for s in spec.species})
        if unknown:
            raise ValueError(f"--species: {', '.join(unknown)} not in {args.fleet_file} "
                             f"(it has {', '.join(s.name for s in spec.species)})")
        spec = dataclasses.replace(spec, species=tuple(s for s in spec.species
                                                       if s.name in wanted))
    if args.zenoh_config:  # every robot reads it: refuse a bad one once, before any starts
        from coalition_agent import load_config

        load_config(args.zenoh_config)
    rng = random.Random(args.seed)
    console = _console()
    # SIGTERM as Ctrl-C: the robots are this process's children, stopped on the way out
    # (killed by the default action instead, it left every robot running)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    with SimulatedFleet(spec, args.connect or ["tcp/127.0.0.1:7447"],
                        zenoh_config=args.zenoh_config) as sim:
        console.print(f"{len(sim.procs)} agents of fleet {spec.fleet!r} started; Ctrl-C stops")
        t0 = last_kill = last_add = time.monotonic()
        try:
            while args.seconds is None or time.monotonic() - t0 < args.seconds:
                time.sleep(0.05)
                now = time.monotonic()
                if args.kill_every and now - last_kill >= args.kill_every:
                    console.print(f"killed {sim.kill_random(rng)}")
                    last_kill = now
                if args.add_every and now - last_add >= args.add_every:
                    console.print(f"added {sim.add(rng)}")
                    last_add = now
        except KeyboardInterrupt:
            pass
    return 0


def cmd_record(args) -> int:
    import signal

    import zenoh
    from coalition_agent import client_config

    from coalition_fleet.logs.recorder import Recorder

    stop = {"now": False}

    def on_signal(*_):
        stop["now"] = True

    for sig in (signal.SIGINT, signal.SIGTERM):  # finish the file, then exit
        signal.signal(sig, on_signal)
    session = zenoh.open(client_config(args.connect or ["tcp/127.0.0.1:7447"],
                                       args.zenoh_config))
    rec = Recorder(session, args.fleet, args.out,
                   rotate_bytes=int(args.rotate_mb * 2**20) if args.rotate_mb else None,
                   rotate_s=args.rotate_s, flush_s=args.flush_s,
                   on_error=lambda _: None).start()  # said on exit
    console = _console()
    console.print(f"recording fleet {args.fleet!r} to {args.out}; Ctrl-C stops", highlight=False)
    t0 = time.monotonic()
    try:
        while not stop["now"] and rec.error is None and \
                (args.seconds is None or time.monotonic() - t0 < args.seconds):
            time.sleep(0.1)
    finally:
        rec.close()
        session.close()
    if rec.error is not None:  # e.g. a full disk: what was written stays readable
        raise UserError(f"{rec.error}; {rec.dropped} dropped")
    console.print(f"wrote {', '.join(map(str, rec.files))}; {rec.rejections.total} bad "
                  "messages left out", highlight=False)
    return 0


def cmd_log(args) -> int:
    from coalition_fleet.logs import reading as logs

    console = _console()
    if args.action == "info":
        i = logs.info(args.log)
        t = Table(title=f"{args.log}: {i.messages} messages over {i.seconds:.1f} s"
                        f"{'' if i.complete else ' (unfinished file)'}")
        t.add_column("channel")
        t.add_column("messages", justify="right")
        for topic, n in sorted(i.channels.items()):
            t.add_row(topic, str(n))
        console.print(t)
        for name, data in i.metadata.items():
            console.print(f"metadata {name}: " + ", ".join(f"{k}={v}" for k, v in data.items()),
                          highlight=False)
        demos = i.types.get("demonstration/1", 0)
        console.print(f"demonstrations found: {demos}", highlight=False)
        return 0
    if args.action == "tasks":
        return _log_tasks(args.log, console)
    if not args.out:
        raise UserError("log recover needs --out FIXED.mcap")
    i = logs.recover(args.log, args.out)
    console.print(f"recovered {i.messages} messages into {args.out}", highlight=False)
    return 0


def _log_tasks(path: str, console) -> int:
    """`log tasks`: each task's life from a recorded log (logs/tasks.py)."""
    from coalition_fleet.logs.tasks import task_lives

    lives = task_lives(path)

    def when(x) -> str:
        return time.strftime("%H:%M:%S", time.localtime(x)) + f".{int(x * 10) % 10}" \
            if x is not None else "-"

    def took(x) -> str:
        return f"{x:.1f} s" if x is not None else "-"

    t = Table(title=f"{path}: {len(lives)} task lives")
    for col in ("task", "source", "priority", "submitted", "started", "ended", "waited",
                "ran", "state", "life", "why"):
        t.add_column(col, overflow="fold",
                     justify="right" if col in ("waited", "ran") else "left")
    for life in lives:
        source = life.source + (f" ({life.requester})" if life.requester else "")
        t.add_row(life.task, source, life.priority, when(life.submitted), when(life.started),
                  when(life.ended), took(life.waited_s), took(life.ran_s), life.state,
                  " → ".join(life.states), life.why)
    console.print(t)
    return 0


def cmd_replay(args) -> int:
    import signal

    import zenoh
    from coalition_agent import client_config

    from coalition_fleet.logs.replay import FLEET_SIDE, Replayer

    open(args.log, "rb").close()  # a missing log is said as such, before any router is asked
    stop = {"now": False}
    signal.signal(signal.SIGINT, lambda *_: stop.__setitem__("now", True))
    types = tuple(args.types) if args.types else FLEET_SIDE
    with zenoh.open(client_config(args.connect or ["tcp/127.0.0.1:7447"])) as s:
        time.sleep(0.3)  # let subscriptions reach us
        replayer = Replayer(s)
        n = replayer.play(args.log, args.speed, types, stop=lambda: stop["now"],
                          topics=args.topics)
        while args.hold and not stop["now"]:  # the recorded fleet stays until Ctrl-C
            time.sleep(0.1)
        time.sleep(0.3)
        replayer.close()
    _console().print(f"replayed {n} messages from {args.log}", highlight=False)
    return 0


def cmd_console(args) -> int:
    import zenoh
    from coalition_agent import client_config

    from coalition_fleet.console.http_api import raise_descriptor_limit
    from coalition_fleet.console.server import Console

    if not 0 <= args.port < 65536:
        raise UserError(f"--port {args.port} is not a port")
    raise_descriptor_limit()  # the console holds up to half of them as connections
    try:
        config = client_config(args.connect or ["tcp/127.0.0.1:7447"], args.zenoh_config)
        console = Console(args.fleet, port=args.port, config=config).start()
    except OSError as exc:
        raise UserError(f"cannot serve on 127.0.0.1:{args.port}: {exc.strerror}") from None
    except zenoh.ZError as exc:
        raise UserError(f"cannot reach the fleet's router: {exc}") from None
    _console().print(f"operator console for fleet {args.fleet!r}: {console.url}",
                     highlight=False)
    return _run_until(args.seconds, console.close)


def cmd_foxglove(args) -> int:
    from coalition_agent import client_config

    from coalition_fleet.console.foxglove_bridge import FoxgloveBridge

    if not 0 <= args.port < 65536:
        raise UserError(f"--port {args.port} is not a port")
    config = client_config(args.connect or ["tcp/127.0.0.1:7447"], args.zenoh_config)
    try:  # a zenoh error (no router) is main's to word
        bridge = FoxgloveBridge(args.fleet, host=args.host, port=args.port,
                                config=config).start()
    except OSError as exc:
        raise UserError(str(exc)) from None
    console = _console()
    console.print(f"Foxglove live for fleet {args.fleet!r}: {bridge.url} (in Foxglove: Open "
                  "connection, Foxglove WebSocket)", highlight=False)

    def close() -> None:
        bridge.close()
        c = bridge.counts
        console.print(f"served {c.messages} messages ({c.located} locations); "
                      f"{bridge.rejections.total} bad messages left out, {c.dropped} dropped",
                      highlight=False)
    return _run_until(args.seconds, close)


def _fleet_session(args):
    """A client session to the fleet's router (`--connect`, `--zenoh-config`); a one-line
    error if there is none."""
    import zenoh
    from coalition_agent import client_config

    try:
        return zenoh.open(client_config(args.connect or ["tcp/127.0.0.1:7447"],
                                        args.zenoh_config))
    except zenoh.ZError as exc:
        raise UserError(f"cannot reach the fleet's router: {exc}") from None


def cmd_operator(args) -> int:
    if args.action == "console":
        return cmd_console(args)

    from coalition_fleet.console.demonstration import demonstration_message
    from coalition_fleet.protocol import Keys, encode

    keys = Keys(args.fleet)
    session = _fleet_session(args)
    with session as s:
        replies = list(s.get(keys.coordinator("status"), timeout=5))
        ok = [r.ok for r in replies if r.ok is not None]
        if not ok:
            raise UserError(f"no coordinator answers for fleet {args.fleet!r}")
        status = json.loads(ok[0].payload.to_bytes())
        assignment = (load_json(args.assignment) if args.assignment
                      else _ask_assignment(status))
        msg = demonstration_message(status, assignment, args.operator)
        s.put(keys.operator("demonstration"), encode(msg))
        time.sleep(0.2)  # let it leave before the session closes
    _console().print(f"demonstration for {len(assignment)} tasks published on "
                     f"{keys.operator('demonstration')}", highlight=False)
    return 0


TASK_ATTEMPTS = 5  # `task`: queries sent before "no coordinator answers"
TASK_RETRY_S = 1.0  # ... this far apart


def cmd_task(args) -> int:
    """`task submit|cancel|list`: the coordinator's task service (docs/protocol.md, "Tasks")."""
    import uuid

    from coalition_fleet.protocol import Keys, check_name

    keys = Keys(args.fleet)
    if args.action != "list" and not args.name:
        raise UserError(f"task {args.action} needs the task's name")
    if args.action == "submit":
        doc = {"request_id": args.request_id or uuid.uuid4().hex, "name": args.name}
        if args.strategies:
            try:
                doc["strategies"] = json.loads(args.strategies)
            except ValueError:
                raise UserError("--strategies must be JSON: [[v, ...], ...]") from None
        loc = {k: getattr(args, k) for k in ("lat", "lon", "alt") if getattr(args, k) is not None}
        if loc:
            doc["location"] = loc
        if args.priority:
            doc["priority"] = args.priority
        if args.weight is not None:
            doc["weight"] = args.weight
        leaf, payload = "tasks/submit", doc
    elif args.action == "cancel":
        leaf, payload = "tasks/cancel", {"name": args.name}
    else:
        leaf, payload = "status", None
    if args.requester:
        check_name(args.requester, "--requester")
        if leaf != "status":
            leaf += f"/{args.requester}"  # the key names the requester (docs/protocol.md)
    session = _fleet_session(args)
    with session as s:
        body = json.dumps(payload).encode() if payload is not None else None
        for attempt in range(TASK_ATTEMPTS):  # a leader that died before its answer: again,
            replies = list(s.get(keys.coordinator(leaf), payload=body, timeout=10))
            if replies:  # with the same request id (the same task, never a second)
                break
            if attempt + 1 < TASK_ATTEMPTS:
                time.sleep(TASK_RETRY_S)  # a standby takes the lead within about a second
    if not replies:
        raise UserError(f"no coordinator answers for fleet {args.fleet!r}")
    r = replies[0]
    if r.err is not None:
        raise UserError(f"refused: {r.err.payload.to_bytes().decode(errors='replace')[:300]}")
    doc = json.loads(r.ok.payload.to_bytes())
    rows = doc.get("task_book", []) if args.action == "list" else [doc]
    t = Table(title=f"tasks of fleet {args.fleet!r}")
    for col in ("task", "state", "coalition", "started", "ended", "why"):
        t.add_column(col, overflow="fold")

    def when(x) -> str:
        return time.strftime("%H:%M:%S", time.localtime(x)) if x else "-"

    for row in rows:
        t.add_row(row["task"], row["state"], ", ".join(row["coalition"]) or "-",
                  when(row["started"]), when(row["ended"]), row["why"])
    _console().print(t)
    return 0


def _ask_assignment(status: dict) -> dict:
    """Ask the operator, task by task, which robots of the live team join (stdin)."""
    console = _console()
    t = Table(title=f"live team of fleet {status['fleet']!r}")
    for col in ("species", "count", *status["traits"]):
        t.add_column(col)
    for name, count in status["team"].items():
        t.add_row(name, str(count), *(f"{v:g}" for v in status["team_traits"][name]))
    console.print(t)
    console.print("for each task, the robots that join it as species=count, ... (empty: none)")
    out: dict = {}
    for task in status["tasks"]:
        line = input(f"{task}: ").strip()
        if not line:
            continue
        counts = {}
        for part in line.split(","):
            name, _, n = part.partition("=")
            try:
                counts[name.strip()] = int(n)
            except ValueError:
                raise UserError(f"{task}: {part.strip()!r} is not species=count") from None
        out[task] = counts
    if not out:
        raise UserError("no robots assigned: nothing to demonstrate")
    return out


def cmd_demo(args) -> int:
    from coalition_fleet.demo import run

    return run(args.seconds, args.listen, console_port=args.console_port)


def _at_least(low: float, kind=float, strict: bool = False):
    """An argparse type: a number ≥ low (> low if strict), so a bad value is refused in one
    line that names its flag (argparse's own "argument --x: …", exit 2)."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not math.isfinite(value) or value < low or (strict and value == low):
            raise argparse.ArgumentTypeError(
                f"must be {'more than' if strict else 'at least'} {low:g}, got {text}")
        return value
    return parse


DURATION = _at_least(0.0)  # seconds to run: 0 is at once
POSITIVE = _at_least(0.0, strict=True)  # a period, a size, a limit
COUNT = _at_least(0, int)
SEEDS = _at_least(1, int)
FULL_SEEDS = 5  # a full experiment's seeds: a verdict from one draw is one draw's
MAX_SEEDS = 1000


def ENDPOINT(text: str) -> str:  # noqa: N802 (an argparse type, named like the others)
    """A Zenoh endpoint, as Zenoh itself parses one (`<protocol>/<address>`): `--listen foo`
    was refused only when the session opened, as "cannot reach the fleet's router" with
    Zenoh's Rust debug text."""
    import zenoh

    try:
        zenoh.Config().insert_json5("listen/endpoints", json.dumps([text]))
    except zenoh.ZError:
        raise argparse.ArgumentTypeError(
            f"not a Zenoh endpoint: {text!r} (<protocol>/<address>, e.g. "
            "tcp/127.0.0.1:7447)") from None
    return text


def FLUSH(text: str) -> float:  # noqa: N802 (an argparse type, named like the others)
    """A flush period: more than 0, at most an hour."""
    value = POSITIVE(text)
    if value > 3600:
        raise argparse.ArgumentTypeError(f"must be at most 3600, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="coalition-fleet",
                                description=" ".join(__doc__.split("\n\n")[0].split()))
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("solve", help="allocate a team to tasks, one result per problem file")
    s.add_argument("files", nargs="+", metavar="FILE",
                   help="problem JSON (or team JSON with --strategies)")
    s.add_argument("--strategies", metavar="STRATEGIES.json",
                   help="a learned library; each FILE then only needs 'species'")
    s.add_argument("--json", action="store_true", help="print one JSON result per line")
    s.add_argument("--mode", choices=MODES, help="override the problem's mode")
    s.add_argument("--time-limit", type=POSITIVE, metavar="S", help="override time_limit_s")
    s.add_argument("--objective", choices=OBJECTIVES,
                   help="override the problem's objective: mismatch (the paper's) or "
                        "shortfall-first (docs/solver.md)")
    s.set_defaults(func=cmd_solve)

    c = sub.add_parser("learn", help="learn strategies from demonstrations")
    c.add_argument("demos", nargs="+", metavar="DEMOS.json|LOG.mcap")
    c.add_argument("--out", required=True, metavar="STRATEGIES.json")
    c.add_argument("--plots", metavar="DIR", help="write one dendrogram PNG per task here")
    c.add_argument("--executed-plans", action="store_true",
                   help="from logs: coalitions whose task reported completed count too")
    c.add_argument("--strategies", dest="n_strategies", type=_at_least(1, int), metavar="K",
                   help="fix the number of strategies per task (default: automatic)")
    c.add_argument("--distance-threshold", type=POSITIVE, metavar="D",
                   help="cut every dendrogram at this height instead")
    c.add_argument("--linkage", default="ward", choices=("ward", "average", "complete", "single"))
    c.add_argument("--standardize", action="store_true",
                   help="cluster on per-trait standardised values (strategies stay in units)")
    c.set_defaults(func=cmd_learn)

    e = sub.add_parser("experiment", help="run one of the paper's experiments")
    e.add_argument("name", choices=EXPERIMENTS)
    e.add_argument("--out", required=True, metavar="DIR", help="where its files go")
    e.add_argument("--seed", type=COUNT, default=0, help="the first seed (default 0)")
    e.add_argument("--seeds", type=SEEDS, default=None, metavar="N",
                   help=f"run under N seeds from --seed, and summarise across them (default "
                        f"{FULL_SEEDS}; 1 with --quick)")
    e.add_argument("--quick", action="store_true", help="a small version, in seconds")
    e.add_argument("--resume", action="store_true",
                   help="with --seeds: keep the seeds this command already finished in DIR "
                        "(the same seed gives the same rows), run the rest")
    e.add_argument("--regime", choices=("paper", "audit", "double", "large"), default=None,
                   help="numerical and grid: how the world is drawn (default paper: strategies "
                        "apart, a third of the teams under-resourced; audit: as before "
                        "2026-12-18); starcraft: the target teams' units per species (default "
                        "paper: 10-50; double: 20-100; large: 40-100)")
    e.add_argument("--scheduler", default="local", metavar="ADDRESS",
                   help="where the (method, team) runs go: local (a process per CPU, the "
                        "default), serial, or a Dask scheduler, e.g. tcp://10.0.0.5:8786")
    e.set_defaults(func=cmd_experiment)

    d = sub.add_parser("demo", help="router, coordinator and the simulated Robotarium team, live")
    d.add_argument("--seconds", type=DURATION, default=None,
                   help="stop this long after the start, the story told or not (default: "
                        "at Ctrl-C; the story takes about 40 s, then the fleet stays up, "
                        "live here and in the console)")
    d.add_argument("--listen", default="tcp/127.0.0.1:7447", type=ENDPOINT, metavar="ENDPOINT")
    d.add_argument("--console-port", type=int, default=8765, metavar="PORT",
                   help="the operator console's port on 127.0.0.1 (taken: any free one)")
    d.set_defaults(func=cmd_demo)

    co = sub.add_parser("coordinator", help="run the coordinator daemon for one fleet")
    co.add_argument("--tasks", required=True, metavar="TASKS.toml")
    co.add_argument("--strategies", required=True, metavar="STRATEGIES.json")
    co.add_argument("--fleet", default=DEFAULT_FLEET,
                    help="fleet name (a key segment; default %(default)s)")
    co.add_argument("--listen", action="append", type=ENDPOINT, metavar="ENDPOINT",
                    help="embedded router endpoint (default tcp/127.0.0.1:7447); repeatable")
    co.add_argument("--connect", action="append", type=ENDPOINT, metavar="ENDPOINT",
                    help="other routers to join; repeatable")
    co.add_argument("--zenoh-config", metavar="FILE", help="a zenoh JSON5 configuration")
    co.add_argument("--grouping", choices=GROUPINGS, default=DEFAULTS.grouping)
    co.add_argument("--objective", choices=OBJECTIVES, default=DEFAULTS.objective,
                    help="the fleet's objective: mismatch (the paper's, the default) or "
                         "shortfall-first: first close every shortfall the team can, then "
                         "waste the least (docs/solver.md)")
    co.add_argument("--species", metavar="FLEET.toml",
                    help="the fleet's species and their reference traits (counts unused): "
                         "robots naming another species, or joining with other traits, are "
                         "refused (default: each species' first member sets its traits)")
    co.add_argument("--mavlink-lost-after", type=float, metavar="S",
                    default=DEFAULTS.mavlink_lost_after_s,
                    help="an aerial unit whose autopilot sends no HEARTBEAT for this long is "
                         "planned around (default %(default)s)")
    co.add_argument("--planning-budget", type=float, default=DEFAULTS.planning_budget_s,
                    metavar="S",
                    help="a plan goes out within this, the best allocation found so far if "
                         "the search is still running, marked improving (default "
                         "%(default)s)")
    co.add_argument("--improve-threshold", type=float, default=DEFAULTS.improve_threshold,
                    metavar="F",
                    help="a better allocation found later moves robots only if it lowers "
                         "the objective by more than this fraction (default %(default)s)")
    co.add_argument("--settle", type=DURATION, default=DEFAULTS.settle_s, metavar="S",
                    help="on taking the lead, wait at most this for the present robots to "
                         "advertise before the first plan (default %(default)s)")
    co.add_argument("--settle-quiet", type=DURATION, default=DEFAULTS.settle_quiet_s,
                    metavar="S",
                    help="... and until no robot has arrived for this long (default "
                         "%(default)s)")
    co.add_argument("--record", metavar="LOG.mcap", help="record the bus to MCAP as well")
    co.add_argument("--rotate-mb", type=POSITIVE, metavar="MB")
    co.add_argument("--rotate-s", type=POSITIVE, metavar="S")
    co.add_argument("--flush-s", type=FLUSH, default=1.0, metavar="S",
                    help="the recording's flush period, as for `record` (default 1)")
    co.add_argument("--seconds", type=DURATION, default=None, help="stop after this long")
    co.set_defaults(func=cmd_coordinator)

    tk = sub.add_parser("task", help="submit, cancel or list the coordinator's tasks")
    tk.add_argument("action", choices=("submit", "cancel", "list"))
    tk.add_argument("name", nargs="?", help="the task (submit, cancel)")
    tk.add_argument("--fleet", default=DEFAULT_FLEET, help="default %(default)s")
    tk.add_argument("--strategies", metavar="JSON",
                    help="submit: the task's strategies, [[v, ...], ...] in the library's trait "
                         "order (default: the library's task of that name)")
    tk.add_argument("--priority", choices=PRIORITIES,
                    help="submit: low, normal (the default), high or must (docs/protocol.md)")
    tk.add_argument("--weight", type=POSITIVE, metavar="W",
                    help="submit: the task's weight in the objective, in place of its "
                         "priority's (0.001 to 1000)")
    tk.add_argument("--lat", type=float)
    tk.add_argument("--lon", type=float)
    tk.add_argument("--alt", type=float)
    tk.add_argument("--request-id", help="submit: the same id again gives the same task "
                    "(default: a new one)")
    tk.add_argument("--requester", metavar="NAME",
                    help="who asks (the query's key names it; requests are rated per "
                         "requester)")
    tk.add_argument("--connect", action="append", metavar="ENDPOINT")
    tk.add_argument("--zenoh-config", metavar="FILE")
    tk.set_defaults(func=cmd_task)

    ro = sub.add_parser("router", help="a plain Zenoh router (coordinators and agents meet "
                                       "there, so none of them is the network)")
    ro.add_argument("--listen", action="append", type=ENDPOINT, metavar="ENDPOINT",
                    help="default tcp/127.0.0.1:7447; repeatable")
    ro.add_argument("--connect", action="append", type=ENDPOINT, metavar="ENDPOINT",
                    help="other routers")
    ro.add_argument("--zenoh-config", metavar="FILE")
    ro.add_argument("--seconds", type=DURATION, default=None, help="stop after this long")
    ro.set_defaults(func=cmd_router)

    rc = sub.add_parser("record", help="record a fleet's bus to MCAP")
    rc.add_argument("--fleet", default=DEFAULT_FLEET, help="default %(default)s")
    rc.add_argument("--out", required=True, metavar="LOG.mcap")
    rc.add_argument("--connect", action="append", type=ENDPOINT, metavar="ENDPOINT")
    rc.add_argument("--zenoh-config", metavar="FILE")
    rc.add_argument("--rotate-mb", type=POSITIVE, metavar="MB", help="start a new file past this")
    rc.add_argument("--rotate-s", type=POSITIVE, metavar="S", help="start a new file this often")
    rc.add_argument("--flush-s", type=FLUSH, default=1.0, metavar="S",
                    help="write and fsync the chunk in progress at most this long after its "
                         "first message, so a killed recorder loses at most this (default 1)")
    rc.add_argument("--seconds", type=DURATION, default=None, help="stop after this long")
    rc.set_defaults(func=cmd_record)

    lg = sub.add_parser("log", help="inspect or salvage a recorded log")
    lg.add_argument("action", choices=("info", "recover", "tasks"),
                    help="info: channels and counts; recover: salvage a broken file; "
                         "tasks: each task's life (submitted, started, ended, durations)")
    lg.add_argument("log", metavar="LOG.mcap")
    lg.add_argument("--out", metavar="FIXED.mcap", help="recover: where the salvage goes")
    lg.set_defaults(func=cmd_log)

    rp = sub.add_parser("replay", help="republish a recorded log with its original timing")
    rp.add_argument("log", metavar="LOG.mcap")
    rp.add_argument("--speed", type=DURATION, default=1.0, help="2 = twice as fast, 0 = at once")
    rp.add_argument("--types", nargs="+", metavar="TYPE",
                    help="message types to replay (default: what the fleet said: presence/1 "
                         "advertisement/1 ack/1 task_status/1 demonstration/1)")
    rp.add_argument("--topics", nargs="+", metavar="KEYEXPR",
                    help="only keys intersecting these key expressions")
    rp.add_argument("--hold", action="store_true",
                    help="keep the agents alive at the end of the log present until Ctrl-C")
    rp.add_argument("--connect", action="append", type=ENDPOINT, metavar="ENDPOINT")
    rp.set_defaults(func=cmd_replay)

    op = sub.add_parser("operator", help="operator actions on a live fleet")
    op.add_argument("action", choices=("demonstrate", "console"),
                    help="demonstrate: publish one demonstration; console: serve the browser "
                         "console on 127.0.0.1")
    op.add_argument("--fleet", default=DEFAULT_FLEET, help="default %(default)s")
    op.add_argument("--port", type=int, default=8765, help="console: its port (0: any free)")
    op.add_argument("--seconds", type=DURATION, default=None, help="console: stop after this long")
    op.add_argument("--assignment", metavar="ASSIGNMENT.json",
                    help='{"task": {"species": count, ...}, ...} for the live team '
                         "(without it: asked task by task)")
    op.add_argument("--operator", help="who demonstrates (kept in the log)")
    op.add_argument("--connect", action="append", type=ENDPOINT, metavar="ENDPOINT")
    op.add_argument("--zenoh-config", metavar="FILE",
                    help="a zenoh JSON5 configuration (e.g. examples/security/operator.json5)")
    op.set_defaults(func=cmd_operator)

    fx = sub.add_parser("foxglove", help="serve a fleet's live bus to Foxglove (its WebSocket "
                                         "protocol; robots and task sites on the Map panel)")
    fx.add_argument("--fleet", default=DEFAULT_FLEET, help="default %(default)s")
    fx.add_argument("--connect", action="append", type=ENDPOINT, metavar="ENDPOINT",
                    help="the fleet's router (default tcp/127.0.0.1:7447); repeatable")
    fx.add_argument("--zenoh-config", metavar="FILE", help="a zenoh JSON5 configuration")
    fx.add_argument("--host", default="127.0.0.1",
                    help="the address to serve on (default 127.0.0.1: this machine only)")
    fx.add_argument("--port", type=int, default=8766, help="default 8766 (0: any free one)")
    fx.add_argument("--seconds", type=DURATION, default=None, help="stop after this long")
    fx.set_defaults(func=cmd_foxglove)

    ag = sub.add_parser("agents", help="start a simulated fleet, one process per robot")
    ag.add_argument("fleet_file", metavar="FLEET.toml")
    ag.add_argument("--connect", action="append", type=ENDPOINT, metavar="ENDPOINT")
    ag.add_argument("--zenoh-config", metavar="FILE",
                    help="a zenoh JSON5 configuration for every robot, instead of --connect "
                         "(e.g. examples/deployment/client.json5)")
    ag.add_argument("--species", metavar="NAME[,NAME...]",
                    help="start only these species' robots (one site's share of the fleet); "
                         "their ids are as in the whole fleet")
    ag.add_argument("--kill-every", type=POSITIVE, metavar="S", help="SIGKILL a random agent")
    ag.add_argument("--add-every", type=POSITIVE, metavar="S", help="start another agent")
    ag.add_argument("--seed", type=COUNT, default=0)
    ag.add_argument("--seconds", type=DURATION, default=None, help="stop after this long")
    ag.set_defaults(func=cmd_agents)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, UserError) as exc:
        print(f"coalition-fleet: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # a file or a port: named, in one line
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"coalition-fleet: {where}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as exc:
        if type(exc).__module__.split(".")[0] != "zenoh":
            raise  # a bug of ours: its traceback is wanted
        from coalition_agent import zenoh_reason

        why = zenoh_reason(exc)
        # a session that cannot listen (an embedded router's port taken) is not unreachable
        what = "cannot listen" if "listener" in why.lower() else "cannot reach the fleet's router"
        print(f"coalition-fleet: {what}: {why}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # e.g. piped into `head`
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
