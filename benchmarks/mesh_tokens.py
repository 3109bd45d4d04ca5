"""Liveliness tokens across two Zenoh routers, with plain zenoh only (issue 19, item 3).

    .venv/bin/python benchmarks/mesh_tokens.py [--sizes 1000 3000 10000] [--per-session 250]
        [--rate-per-token 0.4] [--declare-at-a none|keyexpr|publisher|subscriber]
        [--data-session same|apart] [--key agent|flat|split] [--history]
        [--router-json5 '{"path": value}'] [--losses 10] [--perf DIR]

Two routers in processes of their own (A listens; B listens and connects to A), multicast
scouting off.  N liveliness tokens `mesh/agent/<id>/alive` are declared at B, by client
sessions of `--per-session` tokens each (as `tests/support/crowd.py` does), in a process
of their own.  A liveliness subscriber in a client session at A (with or without history)
notes when it sees each.  Reported per size:
- declare: how long B's sessions took to declare all N tokens;
- all seen at A: from the first declaration to the last token seen at A (and at B, by a
  subscriber there, for comparison);
- loss: with N held, one token undeclared at B, to its DELETE seen at A (p50 / p95 /
  max over `--losses`), and the same for a new token's PUT (join);
- optionally with data flowing B → A meanwhile: `--rate-per-token` puts a second per token
  (each token's session puts `mesh/agent/<id>/advertisement`, on a publisher per key),
  counted at A.
Data starts once all tokens are seen and runs `--warmup-s` before losses are measured.
`--declare-at-a` has a session at A declare every data key (a publisher never put on is
what gives router A the key and its cached route); `--data-session apart` puts A's data
subscriber on that session instead of the liveliness subscriber's, which holds the tokens.
Findings: docs/reliability.md, "Ten thousand robots".  Readiness is signalled (queues),
never slept for, except for `perf` attaching and the warm-up; CLOCK_MONOTONIC is shared.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import signal
import socket
import subprocess
import threading
import time

import zenoh

KEYS = {  # key shapes: (token, data) templates
    "agent": ("mesh/agent/{}/alive", "mesh/agent/{}/advertisement"),  # the protocol's
    "flat": ("mesh/alive/{}", "mesh/advertisement/{}"),
    "split": ("mesh/alive/{}", "mesh/agent/{}/advertisement"),  # tokens apart from data
    # ids spread over 64 shards a level up (`agent/<shard>/<id>`): at most ~N/64 keys a level
    "sharded": ("mesh/agent/{shard}/{}/alive", "mesh/agent/{shard}/{}/advertisement"),
}


def key_of(shape: str, agent: object) -> str:
    """A key of `shape` for `agent` (an id, or "*" for every agent)."""
    shard = "*" if agent == "*" else f"{int(agent) % 64:02x}"
    return shape.format(agent, shard=shard)


def id_of(template: str, key: str) -> int:
    return int(key.split("/")[template.split("/").index("{}")])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(xs: list[float], q: float) -> float:
    if not xs:
        return math.nan
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, math.ceil(q * len(s)) - 1))]


def router_cfg(listen: str, connect: list[str], extra: dict) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps([listen]))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", "false")
    for path, value in extra.items():
        c.insert_json5(path, json.dumps(value))
    return c


def client_cfg(endpoint: str, extra: dict | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    for path, value in (extra or {}).items():
        c.insert_json5(path, json.dumps(value))
    return c


def router_process(listen: str, connect: list[str], extra: dict, ready, stop) -> None:
    s = zenoh.open(router_cfg(listen, connect, extra))
    ready.put(str(s.zid()))
    stop.wait()
    s.close()


def tokens_process(endpoint: str, n: int, per_session: int, rate: float, client_extra: dict,
                   keys: tuple[str, str], commands, replies) -> None:
    """N tokens in sessions of `per_session`; then commands: ("leave", i) → undeclare time,
    ("join", i) → declare time, ("traffic", None) → puts sent, ("stop", None)."""
    count = math.ceil(n / per_session)
    sessions = [zenoh.open(client_cfg(endpoint, client_extra)) for _ in range(count)]
    replies.put(("open", None))
    cmd, _ = commands.get()
    assert cmd == "declare"
    tokens: dict[int, zenoh.LivelinessToken] = {}
    t0 = time.monotonic()
    for i in range(n):
        tokens[i] = sessions[i // per_session].liveliness().declare_token(key_of(keys[0], i))
    replies.put(("declared", (t0, time.monotonic())))
    stop = threading.Event()
    sent = [0]
    pubs: dict[int, zenoh.Publisher] = {}

    go = threading.Event()

    def traffic() -> None:  # every token's advertisement, `rate` a second each, spread out
        if rate <= 0 or not (go.wait() and not stop.is_set()):
            return
        period = 1.0 / (rate * n)
        nxt = time.monotonic()
        i = 0
        while not stop.is_set():
            now = time.monotonic()
            while nxt <= now:
                k = i % n
                p = pubs.get(k)
                if p is None:
                    p = pubs[k] = sessions[k // per_session].declare_publisher(
                        key_of(keys[1], k))
                p.put(b"x" * 120)
                sent[0] += 1
                i += 1
                nxt += period
            stop.wait(max(0.0, min(0.02, nxt - time.monotonic())))

    th = threading.Thread(target=traffic, daemon=True)
    th.start()
    while True:
        cmd, arg = commands.get()
        if cmd == "leave":
            tokens.pop(arg).undeclare()
            replies.put((cmd, time.monotonic()))
        elif cmd == "join":
            at = time.monotonic()
            tokens[arg] = sessions[arg // per_session].liveliness().declare_token(
                key_of(keys[0], arg))
            replies.put((cmd, at))
        elif cmd == "traffic":
            replies.put((cmd, sent[0]))
        elif cmd == "go":
            go.set()
            replies.put((cmd, None))
        elif cmd == "stop":
            break
    stop.set()
    go.set()
    th.join()
    for s in sessions:
        s.close()
    replies.put(("stop", None))


class Seen:
    """A liveliness subscriber: when each token was first seen alive, and gone."""

    def __init__(self, endpoint: str, keys: tuple[str, str], history: bool, data: bool,
                 data_session: zenoh.Session | None = None) -> None:
        self.keys = keys
        self.session = zenoh.open(client_cfg(endpoint))
        self.put: dict[int, float] = {}
        self.gone: dict[int, float] = {}
        self.data = 0
        self.cond = threading.Condition()
        self.sub = self.session.liveliness().declare_subscriber(
            key_of(keys[0], "*"), self._on, history=history)
        self.dsub = ((data_session or self.session).declare_subscriber(key_of(keys[1], "*"),
                                                                       self._on_data)
                     if data else None)

    def _on(self, sample) -> None:
        at = time.monotonic()
        i = id_of(self.keys[0], str(sample.key_expr))
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.put.setdefault(i, at)
                self.gone.pop(i, None)
            else:
                self.gone[i] = at
                self.put.pop(i, None)
            self.cond.notify_all()

    def _on_data(self, sample) -> None:
        self.data += 1

    def until(self, pred, timeout: float) -> bool:
        with self.cond:
            return self.cond.wait_for(pred, timeout)

    def close(self) -> None:
        self.session.close()


def run(n: int, args) -> dict:
    ctx = mp.get_context("spawn")
    pa, pb = free_port(), free_port()
    ea, eb = f"tcp/127.0.0.1:{pa}", f"tcp/127.0.0.1:{pb}"
    extra = json.loads(args.router_json5) if args.router_json5 else {}
    cextra = json.loads(args.client_json5) if args.client_json5 else {}
    stop = ctx.Event()
    ready = ctx.Queue()
    routers = [ctx.Process(target=router_process, args=(ea, [], extra, ready, stop)),
               ctx.Process(target=router_process, args=(eb, [ea], extra, ready, stop))]
    for r in routers:
        r.start()
    for _ in routers:
        ready.get(timeout=60)
    out: dict = {"n": n}
    keys = KEYS[args.key]
    commands, replies = ctx.Queue(), ctx.Queue()
    tok = ctx.Process(target=tokens_process, args=(
        eb, n, args.per_session, args.rate_per_token, cextra, keys, commands, replies))
    tok.start()
    try:
        assert replies.get(timeout=120)[0] == "open"
        # the data subscriber on a session of its own (no tokens), or with the liveliness one
        apart = zenoh.open(client_cfg(ea)) if args.data_session == "apart" else None
        at_a = Seen(ea, keys, args.history, args.rate_per_token > 0, apart)
        at_b = Seen(eb, keys, args.history, False) if args.watch_b else None
        # the subscribers' declarations reach the routers: a probe token from B seen at A
        probe = zenoh.open(client_cfg(eb))
        ptok = probe.liveliness().declare_token(key_of(keys[0], 10**9))
        assert at_a.until(lambda: 10**9 in at_a.put, 30), "probe token not seen at A"
        ptok.undeclare()
        assert at_a.until(lambda: 10**9 in at_a.gone, 30)
        probe.close()
        spy = None
        if args.perf:
            spy = subprocess.Popen(["perf", "record", "-F", "499", "-o",
                                    f"{args.perf}/routerB-{n}.data", "-p", str(routers[1].pid)],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            time.sleep(0.5)  # perf attaching (not a readiness wait of the system measured)
        commands.put(("declare", None))
        kind, (t0, t1) = replies.get(timeout=600)
        out["declare_s"] = t1 - t0
        done = at_a.until(lambda: sum(1 for i in at_a.put if i < n) >= n, args.timeout)
        with at_a.cond:
            seen = [t for i, t in at_a.put.items() if i < n]
        if spy is not None:
            spy.send_signal(signal.SIGINT)
            spy.wait(timeout=60)
        out["seen_a"] = len(seen)
        out["all_seen_a_s"] = (max(seen) - t0) if done else None
        out["half_seen_a_s"] = sorted(seen)[len(seen) // 2] - t0 if seen else None
        if at_b is not None:
            at_b.until(lambda: sum(1 for i in at_b.put if i < n) >= n, args.timeout)
            with at_b.cond:
                sb = [t for i, t in at_b.put.items() if i < n]
            out["all_seen_b_s"] = max(sb) - t0 if len(sb) >= n else None
        if not done:
            print(f"  {n}: only {len(seen)} of {n} seen at A within {args.timeout:g} s",
                  flush=True)
        if args.late_subscriber:  # a subscriber declared once all are held (history)
            t = time.monotonic()
            late = Seen(ea, keys, True, False)
            ok = late.until(lambda: len(late.put) >= n, args.timeout)
            out["late_history_s"] = time.monotonic() - t if ok else None
            late.close()
        spies = []
        if args.perf and args.rate_per_token > 0:  # both routers while data flows
            spies = [subprocess.Popen(["perf", "record", "-F", "499", "-o",
                                       f"{args.perf}/traffic-{'AB'[k]}-{n}.data",
                                       "-p", str(routers[k].pid)],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                      for k in (0, 1)]
        helper, held = None, []
        if args.declare_at_a != "none":  # resources at A for the data keys, from a session there
            helper = apart or zenoh.open(client_cfg(ea))
            t = time.monotonic()
            for i in range(n):
                key = key_of(keys[1], i)
                held.append(helper.declare_keyexpr(key) if args.declare_at_a == "keyexpr" else
                            helper.declare_publisher(key) if args.declare_at_a == "publisher"
                            else helper.declare_subscriber(key, lambda s: None))
            out["declare_at_a_s"] = time.monotonic() - t
        commands.put(("go", None))
        replies.get(timeout=60)
        if args.rate_per_token > 0:  # every data key put once, and the flow steady
            time.sleep(args.warmup_s)
        d0 = at_a.data
        s0 = (commands.put(("traffic", None)), replies.get(timeout=60))[1][1]
        w0 = time.monotonic()
        losses, joins = [], []

        def seen_through(cmd: str, i: int, seen: dict, out: list) -> int:
            """Token i left or joined at B; how long until A saw it (appended to `out`);
            returns 1 if A did not within --wait-s."""
            commands.put((cmd, i))
            _, at = replies.get(timeout=60)
            if at_a.until(lambda: i in seen, args.wait_s):
                out.append(seen[i] - at)
                return 0
            return 1

        missed = 0
        for j in range(args.losses):
            i = (j * 7919) % n
            missed += seen_through("leave", i, at_a.gone, losses)
            with at_a.cond:
                at_a.put.pop(i, None)
            missed += seen_through("join", i, at_a.put, joins)
            time.sleep(args.gap_s)
        w1 = time.monotonic()
        for sp in spies:
            sp.send_signal(signal.SIGINT)
            sp.wait(timeout=60)
        s1 = (commands.put(("traffic", None)), replies.get(timeout=60))[1][1]
        out["puts_sent_per_s"] = (s1 - s0) / (w1 - w0)
        out["puts_seen_a_per_s"] = (at_a.data - d0) / (w1 - w0)
        out["loss_ms"] = [round(1000 * pct(losses, q), 1) for q in (0.5, 0.95, 1.0)]
        out["join_ms"] = [round(1000 * pct(joins, q), 1) for q in (0.5, 0.95, 1.0)]
        out["missed"] = missed
        at_a.close()
        for extra in {id(x): x for x in (helper, apart) if x is not None}.values():
            extra.close()
        if at_b is not None:
            at_b.close()
        return out
    finally:
        commands.put(("stop", None))
        tok.join(timeout=60)
        if tok.is_alive():
            tok.kill()
        stop.set()
        for r in routers:
            r.join(timeout=20)
            if r.is_alive():
                r.kill()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1000, 3000, 10000])
    p.add_argument("--per-session", type=int, default=250)
    p.add_argument("--rate-per-token", type=float, default=0.0,
                   help="data puts a second per token, B → A (0: none)")
    p.add_argument("--history", action="store_true", help="the subscriber at A with history")
    p.add_argument("--late-subscriber", action="store_true",
                   help="also: a history subscriber declared once all are held")
    p.add_argument("--watch-b", action="store_true", help="a subscriber at B too")
    p.add_argument("--router-json5", help='routers\' extra settings {"path": value}')
    p.add_argument("--client-json5", help='token sessions\' extra settings {"path": value}')
    p.add_argument("--declare-at-a", choices=("none", "keyexpr", "publisher", "subscriber"),
                   default="none", help="a session at A declares each data key so")
    p.add_argument("--data-session", choices=("same", "apart"), default="same",
                   help="A's data subscriber on the liveliness subscriber's session, or on "
                        "one of its own (which also makes the --declare-at-a declarations)")
    p.add_argument("--key", choices=sorted(KEYS), default="agent")
    p.add_argument("--perf", metavar="DIR", help="perf record router B while declaring")
    p.add_argument("--losses", type=int, default=10)
    p.add_argument("--warmup-s", type=float, default=10.0,
                   help="data flowing before losses are measured")
    p.add_argument("--gap-s", type=float, default=0.5, help="between losses")
    p.add_argument("--wait-s", type=float, default=30.0)
    p.add_argument("--timeout", type=float, default=300.0)
    args = p.parse_args(argv)
    with open("/proc/loadavg") as f:
        print(f"load before: {f.read().strip()}", flush=True)
    for n in args.sizes:
        print(json.dumps(run(n, args)), flush=True)
    with open("/proc/loadavg") as f:
        print(f"load after: {f.read().strip()}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
