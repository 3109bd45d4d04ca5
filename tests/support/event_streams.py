"""A crowd of event-stream clients in a process of its own (so their descriptors and CPU are
not the console's):

    python tests/support/event_streams.py HOST PORT N

opens N connections to GET /api/events and keeps reading them.  Each time the fewest
snapshots any one stream has received grows, it prints `min K` (`min 1`: every stream is
live).  It exits when stdin closes.  A refusal or an early close prints `failed …` and exits 1.
"""

from __future__ import annotations

import resource
import selectors
import socket
import sys
import threading


def main(host: str, port: int, n: int) -> int:
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, n + 256), hard))
    request = (f"GET /api/events HTTP/1.1\r\nHost: {host}:{port}\r\n"
               "Accept: text/event-stream\r\n\r\n").encode()
    sel = selectors.DefaultSelector()
    events: dict[socket.socket, int] = {}
    tails: dict[socket.socket, bytes] = {}  # a marker may straddle two reads
    for _ in range(n):
        s = socket.create_connection((host, port))
        s.sendall(request)
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ)
        events[s], tails[s] = 0, b"\n"
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    least = 0
    while not done.is_set():
        for key, _ in sel.select(timeout=0.2):
            s = key.fileobj
            data = s.recv(1 << 20)
            if not data or b" 503 " in data[:20]:
                print(f"failed: a stream was {'refused' if data else 'closed'}", flush=True)
                return 1
            seen = tails[s] + data
            events[s] += seen.count(b"\ndata: ")
            tails[s] = seen[-6:]  # shorter than the marker: nothing is counted twice
        if min(events.values()) > least:
            least = min(events.values())
            print(f"min {least}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3])))
