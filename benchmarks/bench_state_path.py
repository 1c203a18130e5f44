"""One companion's whole state path in a tight loop, over loopback UDP.

Run: ``.venv/bin/python benchmarks/bench_state_path.py [--states 400] [--repeats 5] [--gap S]
[--cpu-latency US]``.
A fake flight controller sends paper-cyclic vehicle 2 its signed ATTITUDE +
LOCAL_POSITION_NED datagram, the companion's :class:`companion.runner.Runner` reads,
decodes and checks it, ``Companion.receive`` steps the law, and the runner packs, signs and
sends the answer (and, at 10 Hz, its broadcasts on a radio link nobody answers on); the
loop waits for the answer before the next state. Prints microseconds per state, whole and
inside ``Companion.receive`` (median of the repeats), as wall time from the state's send to
its answer and as this process's CPU time: the figure a SITL companion's cost per state is
compared with (docs/performance.md). ``--gap S`` sleeps S wall seconds after each answer,
as a real-time companion sleeps between states (0.01 at 100 Hz), to measure what the sleep
costs the next state; ``--cpu-latency US`` holds that PM QoS request meanwhile
(:class:`mavio.loop.CpuLatencyRequest`). Not a test: nothing asserts.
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
from mavio.loop import CpuLatencyRequest  # noqa: E402
from mavio.signing import Signer  # noqa: E402

KEY = bytes(range(32))


def _socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--states", type=int, default=400, help="states per repeat")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--gap", type=float, default=0.0, metavar="S",
                    help="wall seconds to sleep after each answer (default 0: the next state at once)")
    ap.add_argument("--cpu-latency", type=int, metavar="US", help="hold this PM QoS request during the run")
    a = ap.parse_args()
    if a.gap < 0 or a.states < 1 or a.repeats < 1:
        ap.error(f"--gap {a.gap}, --states {a.states}, --repeats {a.repeats}: a gap >= 0 and positive counts")
    qos = None if a.cpu_latency is None else CpuLatencyRequest(a.cpu_latency).open()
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
    spent = [0.0, 0.0]  # wall, CPU seconds inside Companion.receive
    receive = c.receive

    def timed(port, msg):
        t0, c0 = time.perf_counter(), time.thread_time()
        out = receive(port, msg)
        spent[0] += time.perf_counter() - t0
        spent[1] += time.thread_time() - c0
        return out

    c.receive = timed  # type: ignore[method-assign]
    state = [0.0] * 12
    k = 0

    def one() -> tuple[float, float]:
        nonlocal k
        k += 1
        t_ms = 1000 + 10 * k
        fc.sendto(autopilot.encode(messages.attitude(t_ms, state)) +
                  autopilot.encode(messages.local_position(t_ms, state)), addr)
        t0, c0 = time.perf_counter(), time.thread_time()
        end = t0 + 5.0
        while True:
            runner.run_once()
            try:
                fc.recvfrom(4096)
                break
            except BlockingIOError:
                if time.perf_counter() > end:
                    raise RuntimeError("no answer within 5 s")
        dt, dc = time.perf_counter() - t0, time.thread_time() - c0
        try:
            while True:
                radio_peer.recvfrom(4096)
        except BlockingIOError:
            pass
        if a.gap:
            time.sleep(a.gap)
        return dt, dc

    for _ in range(300):  # take-off and warm caches
        one()
    whole, inside, cpu, cpu_inside = [], [], [], []
    for _ in range(a.repeats):
        spent[:] = [0.0, 0.0]
        got = [one() for _ in range(a.states)]
        whole.append(1e6 * sum(w for w, _ in got) / a.states)
        cpu.append(1e6 * sum(c for _, c in got) / a.states)
        inside.append(1e6 * spent[0] / a.states)
        cpu_inside.append(1e6 * spent[1] / a.states)
    held = "" if qos is None else f", holding --cpu-latency {qos.max_us}"
    print(f"one state (ATTITUDE + LOCAL_POSITION_NED in, HIL_ACTUATOR_CONTROLS out), median of {a.repeats} x "
          f"{a.states}, {a.gap:g} s asleep after each answer{held}: {statistics.median(whole):.0f} us wall "
          f"(range {min(whole):.0f} - {max(whole):.0f}), of which Companion.receive {statistics.median(inside):.0f} "
          f"us; CPU {statistics.median(cpu):.0f} us (range {min(cpu):.0f} - {max(cpu):.0f}), of which "
          f"Companion.receive {statistics.median(cpu_inside):.0f} us")
    if qos is not None:
        qos.close()
    for link in links:
        link.close()


if __name__ == "__main__":
    main()
