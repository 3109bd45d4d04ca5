"""One authenticated robot floods its own key (issue 39): the coordinator's memory and its
status query, measured.

    PYTHONPATH=.:tests .venv/bin/python benchmarks/floods.py [--leaf status|ack|advertisement]
        [--size 60000] [--seconds 20] [--count N]

The real coordinator runs in a process of its own with the shipped secure router.json5
embedded (examples/security); robot alpha (agent-alpha.json5) puts messages of `--size`
bytes that fail their schema on its own `--leaf` key as fast as the link takes them, for
`--seconds` (or `--count` messages), from another process.  The
operator (operator.json5) asks `coordinator/status` every 0.25 s meanwhile.  Printed: the
coordinator's resident memory before, its peak (VmHWM) and the growth, the slowest status
answer during the flood, and the coordinator's own counts of what it dropped.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from support.fleet import free_port  # noqa: E402
from support.floods import CoordinatorProcess, ask_status, configure, flood  # noqa: E402

from coalition_fleet.protocol import Keys  # noqa: E402


def junk(leaf: str, size: int) -> bytes:
    """A message of about `size` bytes on alpha's `leaf` that decodes, names alpha, and
    fails its schema (a detail or a field too long): the most work the coordinator does
    before refusing it."""
    tag = {"status": "task_status/1", "ack": "ack/1", "advertisement": "advertisement/1"}[leaf]
    return msgpack.packb({"schema": tag, "agent": "alpha", "task": "transport",
                          "state": "underway", "detail": "x" * max(0, size - 100)})


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--leaf", default="status", choices=("status", "ack", "advertisement"))
    ap.add_argument("--size", type=int, default=60_000)
    ap.add_argument("--count", type=int, default=10**9)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--absent", action="store_true",
                    help="alpha declares no liveliness token (not present)")
    args = ap.parse_args()
    k = Keys("robotarium")
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        c = CoordinatorProcess(Path(tmp), port).start()
        try:
            operator = zenoh.open(zenoh.Config.from_file(str(configure(Path(tmp),
                                                                        "operator.json5", port))))
            status, took = ask_status(operator, k.coordinator("status"), 10)
            before, _ = c.rss_kib()
            print(f"before: RSS {before / 1024:.0f} MiB, status in {took * 1000:.0f} ms")
            worst, answers, unanswered, stop = [0.0], [0], [0], threading.Event()

            def poll() -> None:
                while not stop.is_set():
                    got, took = ask_status(operator, k.coordinator("status"), 60)
                    worst[0] = max(worst[0], took)
                    answers[0] += got is not None
                    unanswered[0] += got is None
                    time.sleep(0.25)

            poller = threading.Thread(target=poll, daemon=True)
            poller.start()
            t0 = time.monotonic()
            payload = junk(args.leaf, args.size)
            proc, done = flood(configure(Path(tmp), "agent-alpha.json5", port),
                               [k.agent("alpha", args.leaf)], [payload], args.count, args.seconds,
                               token=None if args.absent else k.agent("alpha", "alive"))
            sent = done.get(timeout=600)
            proc.join()
            flood_s = time.monotonic() - t0
            # the coordinator takes what it queued; then the status answers promptly again
            while True:
                got, took = ask_status(operator, k.coordinator("status"), 120)
                if got is not None and took < 0.5:
                    break
            drain_s = time.monotonic() - t0
            stop.set()
            poller.join()
            now, peak = c.rss_kib()
            print(f"flood: {sent} × {args.size} B on alpha's {args.leaf} in {flood_s:.1f} s "
                  f"({sent * args.size / flood_s / 2**20:.0f} MiB/s offered)")
            print(f"peak RSS {peak / 1024:.0f} MiB (+{(peak - before) / 1024:.0f} MiB), "
                  f"now {now / 1024:.0f} MiB")
            print(f"status: slowest answer {worst[0]:.2f} s during the flood; {answers[0]} "
                  f"answered, {unanswered[0]} not; quick again {drain_s:.1f} s after the start")
            print("coordinator:", {n: got.get(n) for n in ("adverts", "inbound", "rejections")
                                   if n in got})
            operator.close()
        finally:
            c.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
