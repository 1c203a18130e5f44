"""One companion's whole state path in a tight loop, over loopback UDP.

Run: ``.venv/bin/python benchmarks/bench_state_path.py [--states 400] [--repeats 5] [--gap S]
[--cpu-latency US] [--vehicles N]``.
A fake flight controller sends paper-cyclic vehicle 2 its signed ATTITUDE +
LOCAL_POSITION_NED datagram, the companion's :class:`companion.runner.Runner` reads,
decodes and checks it, ``Companion.receive`` steps the law, and the runner packs, signs and
sends the answer (and, at 10 Hz, its broadcasts on the radio link); the loop waits for the
answer before the next state. With ``--vehicles N`` the companion is vehicle 2 of the
deadline benchmark's N-vehicle fleet (``bench_sitl.fleet_overrides``) and a fake radio
plays its N - 1 neighbours as the hub delivers them: before each state, one datagram with
the signed LOCAL_POSITION_NED + ATTITUDE broadcasts of the neighbours whose 10 Hz slot it
is, every neighbour holding its slot, and once a second what else each broadcasts, each
with its own burst: HEARTBEAT, POSITION_TARGET_LOCAL_NED, the three link-health
NAMED_VALUE_INT, GLOBAL_POSITION_INT, SYS_STATUS, and the fleet's CFG_VER then CFG_ID.

Prints microseconds per state (median of the repeats): the wall time from the state's send
to its answer, of which inside every ``Companion.receive`` (wall: a CPU clock read per
message would cost a system call each), and this process's CPU time per state, the figure
a SITL companion's cost per state is compared with (docs/performance.md). ``--gap S``
sleeps S wall seconds after each answer, as a real-time companion sleeps between states
(0.01 at 100 Hz), to measure what the sleep costs the next state; ``--cpu-latency US``
holds that PM QoS request meanwhile (:class:`mavio.loop.CpuLatencyRequest`). Not a test:
nothing asserts.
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
sys.path.insert(0, str(Path(__file__).resolve().parent))

from companion import messages  # noqa: E402
from companion.model import FlightState  # noqa: E402
from companion.runner import Runner  # noqa: E402
from companion.vehicle import Companion  # noqa: E402
from mavio.codec import FrameCodec  # noqa: E402

from mavio.link import MAV_COMP_ID_ONBOARD_COMPUTER, mavlink2, open_link  # noqa: E402
from mavio.loop import CpuLatencyRequest  # noqa: E402
from mavio.signing import Signer  # noqa: E402

import bench_companion_step  # noqa: E402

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
    ap.add_argument("--vehicles", type=int, default=0, metavar="N",
                    help="fly vehicle 2 of an N-vehicle fleet, its neighbours played on the radio (default: "
                         "paper-cyclic, no neighbour heard)")
    a = ap.parse_args()
    if a.gap < 0 or a.states < 1 or a.repeats < 1 or a.vehicles in (1, 2) or a.vehicles < 0:
        ap.error(f"--gap {a.gap}, --states {a.states}, --repeats {a.repeats}, --vehicles {a.vehicles}: a gap >= 0, "
                 "positive counts and at least 3 vehicles")
    qos = None if a.cpu_latency is None else CpuLatencyRequest(a.cpu_latency).open()
    c = (Companion(2, bench_companion_step.setup_for(a.vehicles)) if a.vehicles
         else Companion.from_scenario(2, "paper-cyclic"))
    fc, radio_peer = _socket(), _socket()
    links = [open_link(f"udpout:127.0.0.1:{s.getsockname()[1]}", 2, MAV_COMP_ID_ONBOARD_COMPUTER,
                       whole_datagrams=True, signer=Signer(KEY)) for s in (fc, radio_peer)]
    runner = Runner(c, links[0], links[1], None)
    c.warm_up()
    autopilot = FrameCodec(2, 1, signer=Signer(KEY))
    runner.send(c.heartbeats())  # the fake flight controller learns the companion's address
    time.sleep(0.05)
    addr = fc.recvfrom(4096)[1]
    radio_addr = radio_peer.recvfrom(4096)[1]
    m = c.mission
    neighbours = [(j, FrameCodec(j, MAV_COMP_ID_ONBOARD_COMPUTER, signer=Signer(KEY)),
                   [float(m.slots[j - 1, 0]), float(m.slots[j - 1, 1]), 1.0 + float(m.slots[j - 1, 2])] + [0.0] * 9)
                  for j in range(1, a.vehicles + 1) if j != 2]
    neighbour_hb = messages.heartbeat(True, FlightState.FLYING, True, mavlink2.MAV_STATE_ACTIVE)  # in the consensus
    cfg = [o.msg for o in c.agreement.report(0)]  # the fleet's configuration id: every neighbour agrees

    def once_a_second(k: int, j: int, t_ms: int, st) -> list:
        """A neighbour's 1 Hz broadcasts, each with its own state burst (in its 10 Hz slot)."""
        slot = (k - j) % 100
        if slot == 0:
            return [neighbour_hb]
        if slot == 10:
            return [messages.position_target(t_ms, st[0], st[1], st[2], 0.0)]
        if slot == 20:
            return [messages.named_value_int(t_ms, name, 0) for name in ("SIG_DROP", "BAD_FRM", "VAL_DROP")]
        if slot == 30:
            return [messages.global_position_int(t_ms, st, c.origin)]
        if slot == 40:
            return [mavlink2.MAVLink_sys_status_message(0, 0, 0, 500, 11800, 900, 60, 0, 0, 0, 0, 0, 0)]
        if slot in (50, 60):
            return [m for m in cfg if (messages.text_field(m.name) == "CFG_ID") == (slot == 60)]
        return []
    spent = [0.0]  # wall seconds inside Companion.receive (perf_counter: a CPU clock costs a system call)
    receive = c.receive

    def timed(port, msg):
        t0 = time.perf_counter()
        out = receive(port, msg)
        spent[0] += time.perf_counter() - t0
        return out

    c.receive = timed  # type: ignore[method-assign]
    state = [0.0] * 12
    k = 0

    def one() -> tuple[float, float]:
        nonlocal k
        k += 1
        t_ms = 1000 + 10 * k
        burst = b"".join(codec.encode(messages.local_position(t_ms, st)) + codec.encode(messages.attitude(t_ms, st))
                         + b"".join(codec.encode(m) for m in once_a_second(k, j, t_ms, st))
                         for j, codec, st in neighbours if j % 10 == k % 10)
        if burst:
            radio_peer.sendto(burst, radio_addr)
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
    whole, inside, cpu = [], [], []
    for _ in range(a.repeats):
        spent[:] = [0.0]
        got = [one() for _ in range(a.states)]
        whole.append(1e6 * sum(w for w, _ in got) / a.states)
        cpu.append(1e6 * sum(c for _, c in got) / a.states)
        inside.append(1e6 * spent[0] / a.states)
    held = "" if qos is None else f", holding --cpu-latency {qos.max_us}"
    print(f"one state (ATTITUDE + LOCAL_POSITION_NED in, HIL_ACTUATOR_CONTROLS out), median of {a.repeats} x "
          f"{a.states}, {a.gap:g} s asleep after each answer{held}: {statistics.median(whole):.0f} us wall "
          f"(range {min(whole):.0f} - {max(whole):.0f}), of which Companion.receive {statistics.median(inside):.0f} "
          f"us (wall); CPU {statistics.median(cpu):.0f} us (range {min(cpu):.0f} - {max(cpu):.0f})")
    if qos is not None:
        qos.close()
    for link in links:
        link.close()


if __name__ == "__main__":
    main()
