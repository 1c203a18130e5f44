"""A listening ground station for the namespace test: ``python netns_gcs.py URL OUT.json``.

Binds ``URL`` (``udpin:HOST:PORT``), reads every datagram until SIGTERM/SIGINT or
``--max-s`` wall seconds, cuts them into MAVLink frames, and writes to OUT.json the
addresses it listened on and heard from, the frames per (sysid, message id), and its own
network namespace (the link ``/proc/self/ns/net``).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import socket
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sim_bridge.udp import frame_header, parse_udp_url, split_frames  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("out")
    ap.add_argument("--max-s", type=float, default=120.0)
    args = ap.parse_args()
    mode, host, port = parse_udp_url(args.url)
    assert mode == "in", args.url
    stop = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    signal.signal(signal.SIGINT, lambda *a: stop.append(1))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((host, port))
    frames: Counter = Counter()
    senders: set = set()
    end = time.monotonic() + args.max_s
    while not stop and time.monotonic() < end:
        r, _, _ = select.select([sock], [], [], 0.2)
        if r:
            data, addr = sock.recvfrom(65535)
            senders.add(addr[0])
            for f in split_frames(data)[0]:
                sysid, _, msgid = frame_header(f)
                frames[f"{sysid}/{msgid}"] += 1
    Path(args.out).write_text(json.dumps({"listened": [host, port], "senders": sorted(senders),
                                          "frames": dict(frames), "netns": os.readlink("/proc/self/ns/net")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
