"""A raw subscriber at one site of a deployment (run inside the site's network namespace):
every assignment, plan, aerial unit's mission event (mission/1) and robot liveliness change
of a fleet, and when each robot's advertisement was last heard, as JSON lines, so a test can
check what each site saw.

    python tests/support/site_watch.py --fleet F --out FILE [--zenoh-config CLIENT.json5]

Prints "ready" once its subscribers are declared; stops on SIGTERM.  Lines:
{"t": wall seconds, "kind": "assignment" | "plan" | "mission" | "alive" | "gone" | "advert",
 "agent": id or null, "msg": the decoded message (assignment, plan, mission) or null}.
Advertisements are written at most once a second per robot (they come every 2 s).
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import threading
import time

import msgpack
import zenoh
from coalition_agent import load_config
from coalition_agent.keys import Keys


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fleet", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--zenoh-config", default="examples/deployment/client.json5")
    a = ap.parse_args()
    keys = Keys(a.fleet)
    inbox: queue.Queue = queue.Queue()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = zenoh.open(load_config(a.zenoh_config))

    def on(kind):
        return lambda s: inbox.put((time.time(), kind, str(s.key_expr), s.payload.to_bytes()))

    subs = [session.declare_subscriber(keys.agents("assignment"), on("assignment")),
            session.declare_subscriber(keys.plan, on("plan")),
            session.declare_subscriber(keys.agents("mission"), on("mission")),
            session.declare_subscriber(keys.agents("advertisement"), on("advert")),
            session.liveliness().declare_subscriber(
                keys.agents("alive"), lambda s: inbox.put(
                    (time.time(), "alive" if s.kind == zenoh.SampleKind.PUT else "gone",
                     str(s.key_expr), b"")), history=True)]
    print("ready", flush=True)
    heard: dict[str, float] = {}
    with open(a.out, "a", buffering=1) as out:
        while not stop.is_set():
            try:
                t, kind, key, payload = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            agent = keys.agent_id(key)
            msg = None
            if kind == "advert":
                if t - heard.get(agent, 0.0) < 1.0:
                    continue
                heard[agent] = t
            elif kind in ("assignment", "plan", "mission"):
                msg = msgpack.unpackb(payload, raw=False)
            out.write(json.dumps({"t": t, "kind": kind, "agent": agent, "msg": msg}) + "\n")
    del subs
    session.close()


if __name__ == "__main__":
    main()
