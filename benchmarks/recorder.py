"""Recording overhead at 200 agents: bus messages per second and coordinator CPU, without and
with the flight recorder in the coordinator's session, side by side in one run.

    .venv/bin/python benchmarks/recorder.py [--agents 200] [--workers 4] [--flood-s 3]

The agents (benchmarks/bus.py's workers) re-advertise as fast as they can; every message is
recorded (decoded, validated, JSON-encoded, written to zstd chunks).  CPU is the coordinator
process's CPU time (all threads) over the flood, per second of wall time.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bus import start_fleet  # noqa: E402


def flood(c, pipes, seconds: float) -> tuple[float, float]:
    seen0, cpu0, t0 = c.adverts_seen, time.process_time(), time.monotonic()
    for p in pipes:
        p.send(("flood", seconds))
    for p in pipes:
        p.recv()
    time.sleep(0.3)
    wall = time.monotonic() - t0
    return (c.adverts_seen - seen0) / seconds, (time.process_time() - cpu0) / wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=200)
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--flood-s", type=float, default=3.0)
    args = ap.parse_args(argv)

    from coalition_fleet.logs import reading as logs
    from coalition_fleet.logs.recorder import Recorder

    c, pipes, _, _ = start_fleet(args.agents, args.workers)
    rate_off, cpu_off = flood(c, pipes, args.flood_s)
    with tempfile.TemporaryDirectory() as d:
        rec = Recorder(c.session, "bench", Path(d) / "bench.mcap").start()
        time.sleep(0.3)
        rate_on, cpu_on = flood(c, pipes, args.flood_s)
        rec.close()
        info = logs.info(Path(d) / "bench.mcap")
        size = (Path(d) / "bench.mcap").stat().st_size
    print(f"{args.agents} agents, {args.flood_s:g} s floods of advertisements")
    print(f"{'':18}{'ingested msg/s':>16}{'coordinator CPU':>18}")
    print(f"{'without recorder':18}{rate_off:16.0f}{cpu_off:17.0%}")
    print(f"{'with recorder':18}{rate_on:16.0f}{cpu_on:17.0%}")
    print(f"recorded {info.messages} messages ({info.messages / args.flood_s:.0f}/s) into "
          f"{size / 2**20:.1f} MiB")
    for p in pipes:
        p.send(("stop", None))
        p.recv()
    c.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
