"""A UDP echo and a paced prober: measure what a flow's link does to packets (delay, loss).

The prober stamps each datagram with a sequence number and its send time and sends it at a fixed
pace, without waiting for answers (so a slow packet never holds back the next, as with the
paper's independent per-packet delays); the echo sends each one straight back. The round trip of
datagram j is then (delay on the way out) + (the return path's own small latency). Run each side
in its own namespace::

    ip netns exec NS_RX python -m pathsim.udp_probe serve 169.254.1.2 --count 100
    ip netns exec NS_TX python -m pathsim.udp_probe probe 169.254.1.2 PORT --count 100

``serve`` prints ``PORT`` on its first line once bound; ``probe`` prints one JSON object
``{"sent": n, "rtt": [seconds or null for a lost datagram, ...]}``. Every loop is bounded by a
count and a deadline.
"""

from __future__ import annotations

import argparse
import json
import select
import socket
import struct
import sys
import time

MAGIC = b"SDNP"
_HEADER = struct.Struct("!4sId")  # magic, sequence number, send time (prober's monotonic clock)


def serve(addr: str, port: int = 0, count: int = 1000, idle_s: float = 5.0, max_s: float = 120.0,
          out=sys.stdout) -> int:
    """Echo up to ``count`` datagrams; stop after ``idle_s`` of silence or ``max_s`` in all."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((addr, port))
        print(sock.getsockname()[1], file=out, flush=True)
        echoed = 0
        end = time.monotonic() + max_s
        while echoed < count and time.monotonic() < end:
            ready, _, _ = select.select([sock], [], [], min(idle_s, max(0.0, end - time.monotonic())))
            if not ready:
                break
            data, peer = sock.recvfrom(2048)
            if data.startswith(MAGIC):
                sock.sendto(data, peer)
                echoed += 1
        return echoed


def probe(addr: str, port: int, count: int = 100, interval_s: float = 0.002, timeout_s: float = 2.0
          ) -> list[float | None]:
    """Send ``count`` stamped datagrams every ``interval_s``; round trips (None: no echo by timeout)."""
    rtt: list[float | None] = [None] * count
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.setblocking(False)
        next_send, sent = time.monotonic(), 0
        deadline: float | None = None
        received = 0
        while received < count:
            now = time.monotonic()
            if sent < count and now >= next_send:
                sock.sendto(_HEADER.pack(MAGIC, sent, now), (addr, port))
                sent += 1
                next_send += interval_s
                if sent == count:
                    deadline = time.monotonic() + timeout_s
            if deadline is not None and now >= deadline:
                break
            if sent < count:
                wait = next_send - now
            else:
                assert deadline is not None  # set when the last datagram went out
                wait = deadline - now
            ready, _, _ = select.select([sock], [], [], max(0.0, min(wait, 0.05)))
            if ready:
                data = sock.recv(2048)
                t_back = time.monotonic()
                if len(data) >= _HEADER.size:
                    magic, seq, t_sent = _HEADER.unpack_from(data)
                    if magic == MAGIC and seq < count and rtt[seq] is None:
                        rtt[seq] = t_back - t_sent
                        received += 1
    return rtt


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pathsim.udp_probe", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="role", required=True)
    s = sub.add_parser("serve", help="echo datagrams back")
    s.add_argument("addr")
    s.add_argument("--port", type=int, default=0)
    s.add_argument("--count", type=int, default=1000)
    s.add_argument("--idle", type=float, default=5.0)
    s.add_argument("--max-time", type=float, default=120.0)
    p = sub.add_parser("probe", help="send paced stamped datagrams, print round trips as JSON")
    p.add_argument("addr")
    p.add_argument("port", type=int)
    p.add_argument("--count", type=int, default=100)
    p.add_argument("--interval", type=float, default=0.002)
    p.add_argument("--timeout", type=float, default=2.0)
    args = parser.parse_args(argv)
    if args.role == "serve":
        serve(args.addr, args.port, args.count, args.idle, args.max_time)
    else:
        rtt = probe(args.addr, args.port, args.count, args.interval, args.timeout)
        print(json.dumps({"sent": args.count, "rtt": rtt}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
