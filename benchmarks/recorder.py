"""Recording overhead at 200 agents: bus messages per second and coordinator CPU, without
the flight recorder and with it at several flush periods, side by side in one run.

    .venv/bin/python benchmarks/recorder.py [--agents 200] [--workers 4] [--flood-s 3]
                                            [--flush-s 1 0.1 3600]

The agents (benchmarks/bus.py's workers) re-advertise as fast as they can; every message is
recorded (decoded, validated, JSON-encoded, written to zstd chunks).  CPU is the coordinator
process's CPU time (all threads) over the flood, per second of wall time.  A flush closes the
chunk in progress and fsyncs the file (the default, 1 s, bounds what a kill loses); 3600 s
means chunks are written only when they reach 64 KiB, as before flushing existed.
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
    ap.add_argument("--flush-s", type=float, nargs="+", default=[1.0, 0.1, 3600.0])
    args = ap.parse_args(argv)

    from coalition_fleet.logs import reading as logs
    from coalition_fleet.logs.recorder import Recorder

    c, pipes, _, _ = start_fleet(args.agents, args.workers)
    rate_off, cpu_off = flood(c, pipes, args.flood_s)
    rows = [("without recorder", rate_off, cpu_off, "")]
    for flush_s in args.flush_s:
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "bench.mcap"
            rec = Recorder(c.session, "bench", out, flush_s=flush_s).start()
            time.sleep(0.3)
            rate_on, cpu_on = flood(c, pipes, args.flood_s)
            rec.close()
            info = logs.info(out)
            size = out.stat().st_size
        rows.append((f"flush every {flush_s:g} s", rate_on, cpu_on,
                     f"{info.messages / args.flood_s:.0f}/s into {size / 2**20:.1f} MiB"))
    print(f"{args.agents} agents, {args.flood_s:g} s floods of advertisements")
    print(f"{'':22}{'ingested msg/s':>16}{'ratio':>8}{'coordinator CPU':>18}  recorded")
    for name, rate, cpu, recorded in rows:
        print(f"{name:22}{rate:16.0f}{rate / rate_off:8.2f}{cpu:17.0%}  {recorded}")
    for p in pipes:
        p.send(("stop", None))
        p.recv()
    c.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
