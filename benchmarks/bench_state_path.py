"""One companion's whole state path in a tight loop, over loopback UDP.

Run: ``.venv/bin/python benchmarks/bench_state_path.py [--states 400] [--repeats 5]``.
A fake flight controller sends paper-cyclic vehicle 2 its signed ATTITUDE +
LOCAL_POSITION_NED datagram, the companion's :class:`companion.runner.Runner` reads,
decodes and checks it, ``Companion.receive`` steps the law, and the runner packs, signs and
sends the answer (and, at 10 Hz, its broadcasts on a radio link nobody answers on); the
loop waits for the answer before the next state. Prints microseconds per state, whole and
inside ``Companion.receive`` (median of the repeats): the figure a SITL companion's cost per
state is compared with (docs/performance.md). Not a test: nothing asserts.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion import messages  # noqa: E402
from companion.runner import Runner  # noqa: E402
from companion.vehicle import Companion  # noqa: E402
from mavio.codec import FrameCodec  # noqa: E402
from mavio.link import MAV_COMP_ID_ONBOARD_COMPUTER, open_link  # noqa: E402
from mavio.signing import Signer  # noqa: E402

KEY = bytes(range(32))


def _socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--states", type=int, default=400, help="states per repeat")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    c = Companion.from_scenario(2, "paper-cyclic")
    fc, radio_peer = _socket(), _socket()
    links = [open_link(f"udpout:127.0.0.1:{s.getsockname()[1]}", 2, MAV_COMP_ID_ONBOARD_COMPUTER,
                       whole_datagrams=True, signer=Signer(KEY)) for s in (fc, radio_peer)]
    runner = Runner(c, links[0], links[1], None)
    c.warm_up()
    autopilot = FrameCodec(2, 1, signer=Signer(KEY))
    runner.send(c.heartbeats())  # the fake flight controller learns the companion's address
    time.sleep(0.05)
    addr = fc.recvfrom(4096)[1]
    spent = [0.0]
    receive = c.receive

    def timed(port, msg):
        t0 = time.perf_counter()
        out = receive(port, msg)
        spent[0] += time.perf_counter() - t0
        return out

    c.receive = timed  # type: ignore[method-assign]
    state = [0.0] * 12
    k = 0

    def one() -> float:
        nonlocal k
        k += 1
        t_ms = 1000 + 10 * k
        fc.sendto(autopilot.encode(messages.attitude(t_ms, state)) +
                  autopilot.encode(messages.local_position(t_ms, state)), addr)
        t0 = time.perf_counter()
        end = t0 + 5.0
        while True:
            runner.run_once()
            try:
                fc.recvfrom(4096)
                break
            except BlockingIOError:
                if time.perf_counter() > end:
                    raise RuntimeError("no answer within 5 s")
        dt = time.perf_counter() - t0
        try:
            while True:
                radio_peer.recvfrom(4096)
        except BlockingIOError:
            pass
        return dt

    for _ in range(300):  # take-off and warm caches
        one()
    whole, inside = [], []
    for _ in range(a.repeats):
        spent[0] = 0.0
        whole.append(1e6 * sum(one() for _ in range(a.states)) / a.states)
        inside.append(1e6 * spent[0] / a.states)
    print(f"one state (ATTITUDE + LOCAL_POSITION_NED in, HIL_ACTUATOR_CONTROLS out), median of {a.repeats} x "
          f"{a.states}: {statistics.median(whole):.0f} us (range {min(whole):.0f} - {max(whole):.0f}), of which "
          f"Companion.receive {statistics.median(inside):.0f} us")
    for link in links:
        link.close()


if __name__ == "__main__":
    main()
