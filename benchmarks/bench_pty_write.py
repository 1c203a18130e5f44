"""Cost of one write to a pseudo-terminal against one loopback UDP send, with a reader process
draining each (docs/hardware.md, Measured): why ``sim-bridge up --serial`` is slower than UDP.

    .venv/bin/python benchmarks/bench_pty_write.py [--writes 20000] [--size 53]
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
import tty

READER_PTY = """
import os, select, sys
fd = os.open(sys.argv[1], os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
need = int(sys.argv[2])
while need > 0:
    select.select([fd], [], [], 1.0)
    try:
        need -= len(os.read(fd, 65536))
    except BlockingIOError:
        pass
"""

READER_UDP = """
import select, socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
s.settimeout(2.0)
need = int(sys.argv[1])
while need > 0:
    try:
        need -= len(s.recv(65536))
    except socket.timeout:
        break
"""


def bench_pty(n: int, size: int) -> float:
    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    reader = subprocess.Popen([sys.executable, "-c", READER_PTY, os.ttyname(slave), str(n * size)])
    try:
        time.sleep(0.5)  # the slave stays open here too, as in `sim-bridge up --serial`
        os.set_blocking(master, False)
        data = b"x" * size
        t0 = time.perf_counter()
        for _ in range(n):
            view = data
            while view:  # a pty write may take only part of the bytes
                try:
                    view = view[os.write(master, view):]
                except BlockingIOError:
                    time.sleep(0.0001)
        dt = time.perf_counter() - t0
        reader.wait(60)
    finally:
        if reader.poll() is None:
            reader.kill()
            reader.wait()
        os.close(master)
        os.close(slave)
    return dt / n


def bench_udp(n: int, size: int) -> float:
    reader = subprocess.Popen([sys.executable, "-c", READER_UDP, str(n * size)], stdout=subprocess.PIPE, text=True)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        port = int(reader.stdout.readline())
        data = b"x" * size
        t0 = time.perf_counter()
        for _ in range(n):
            s.sendto(data, ("127.0.0.1", port))
        dt = time.perf_counter() - t0
        reader.wait(30)
    finally:
        if reader.poll() is None:
            reader.kill()
            reader.wait()
        reader.stdout.close()
        s.close()
    return dt / n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--writes", type=int, default=20000)
    ap.add_argument("--size", type=int, default=53, help="bytes per write (a signed 28-byte-payload frame)")
    a = ap.parse_args()
    pty_us, udp_us = 1e6 * bench_pty(a.writes, a.size), 1e6 * bench_udp(a.writes, a.size)
    print(f"{a.writes} writes of {a.size} bytes: pty {pty_us:.1f} us/write, UDP {udp_us:.1f} us/send "
          f"(ratio {pty_us / udp_us:.1f}); load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
