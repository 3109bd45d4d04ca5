"""Foxglove live: how long a pose takes from the bus to a Foxglove client's map, and how many
poses a second the bridge serves.

    .venv/bin/python benchmarks/foxglove_live.py [--robots 200] [--poses 20000] [--samples 200]

A Zenoh router, the Foxglove bridge (`coalition-fleet foxglove`'s) and a Foxglove WebSocket
client (tests/support/foxglove_ws.py, subscribed to every channel), all in this process
(named `foxglove_live.py`: a script `foxglove.py` would shadow the SDK).  The poses come
from another Zenoh session of this process, on `--robots` robots' keys.

- Latency: one pose put at a time, from the put to the client holding its LocationFix (the
  bridge decodes and checks the pose, serves it and derives the fix).
- Throughput: `--poses` poses put as fast as the session takes them (congestion control
  BLOCK: a robot's poses are DROP, and a flood of them loses some in Zenoh), until the bridge has
  served all of them, and how many LocationFix messages reached the client (the SDK drops
  the oldest data past 1,024 queued messages per client).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import msgpack  # noqa: E402
import zenoh  # noqa: E402
from coalition_agent import client_config  # noqa: E402
from coalition_agent.keys import Keys  # noqa: E402
from support.fleet import free_port, subscribed, wait  # noqa: E402
from support.foxglove_ws import FoxgloveClient  # noqa: E402

from coalition_fleet import location_fix  # noqa: E402
from coalition_fleet.console.foxglove_bridge import FoxgloveBridge  # noqa: E402
from coalition_fleet.coordinator import router_config  # noqa: E402


def pose(aid: str, k: int) -> bytes:
    return msgpack.packb({"schema": "pose/1", "agent": aid, "lat": 33.7756 + k * 1e-7,
                          "lon": -84.3963, "alt": 0.0, "speed_m_s": 1.0})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=200)
    p.add_argument("--poses", type=int, default=20_000)
    p.add_argument("--samples", type=int, default=200)
    a = p.parse_args(argv)
    ep = f"tcp/127.0.0.1:{free_port()}"
    robots = [f"bench-{i}" for i in range(a.robots)]
    with zenoh.open(router_config([ep])), \
            FoxgloveBridge("bench", [ep], port=0) as bridge, \
            zenoh.open(client_config([ep])) as s:
        assert subscribed(s, Keys("bench").agent("probe", "pose"))
        for aid in robots:  # every channel exists before the client connects
            s.put(Keys("bench").agent(aid, "pose"), pose(aid, 0))
        assert wait(lambda: bridge.counts.by_type.get("pose/1", 0) >= len(robots), 60)
        with FoxgloveClient(bridge.url) as fox:
            topics = [location_fix.robot_topic("bench", aid) for aid in robots]
            assert wait(lambda: set(topics) <= fox.topics(), 60)  # subscribed (and resent)
            lat = []
            for k in range(1, a.samples + 1):
                aid = robots[k % len(robots)]
                topic = location_fix.robot_topic("bench", aid)
                before = len(fox.messages(topic))
                t0 = time.perf_counter()
                s.put(Keys("bench").agent(aid, "pose"), pose(aid, k))
                assert wait(lambda t=topic, b=before: len(fox.messages(t)) > b, 10, step=0.0002)
                lat.append((time.perf_counter() - t0) * 1000)
            lat.sort()
            print(f"pose → client's LocationFix: p50 {statistics.median(lat):.2f} ms, "
                  f"p95 {lat[int(0.95 * len(lat)) - 1]:.2f} ms, max {lat[-1]:.2f} ms "
                  f"({len(lat)} poses, one at a time)")
            served0 = bridge.counts.by_type.get("pose/1", 0)
            fixes0 = len([m for m in fox.messages() if m.topic.endswith("/location")])
            t0 = time.perf_counter()
            for k in range(a.poses):
                aid = robots[k % len(robots)]
                s.put(Keys("bench").agent(aid, "pose"), pose(aid, 10_000 + k),
                      congestion_control=zenoh.CongestionControl.BLOCK)  # none lost on the way
            put_s = time.perf_counter() - t0
            ok = wait(lambda: bridge.counts.by_type.get("pose/1", 0) - served0 >= a.poses, 120)
            wall = time.perf_counter() - t0
            served = bridge.counts.by_type.get("pose/1", 0) - served0
            wait(lambda: False, 1.0)  # let the client's socket drain
            got = len([m for m in fox.messages() if m.topic.endswith("/location")]) - fixes0
            print(f"{a.poses} poses put in {put_s:.2f} s; the bridge served {served} "
                  f"({served / wall:,.0f}/s{'' if ok else ', timed out'}), dropped "
                  f"{bridge.counts.dropped} at its queue; the client got {got} LocationFix "
                  f"of them; rejections {bridge.rejections.total}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
