"""The bridge's lockstep and real-time semantics against fake companions over loopback UDP.

The bridge runs in a thread of the test process (its loop is the real one: real UDP links,
real selects); the companions are :class:`sitl_fakes.FakeCompanion` driven by the test.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from mavio.link import MAV_COMP_ID_AUTOPILOT1, open_link
from sim_bridge import dynamics
from sim_bridge.bridge import Bridge, BridgeOptions
from sim_bridge.dynamics import FAILSAFE_THRUST_WEIGHTS, failsafe_input
from sim_bridge.fleet import FleetSim
from sim_bridge.serve import load_mission
from sim_bridge.udp import pick_port_block

from sitl_fakes import FakeCompanion, hover  # tests/ is on sys.path (pytest rootdir-relative import)

pytestmark = pytest.mark.sitl
N = 3


@pytest.fixture
def fc_base():
    return pick_port_block("127.0.0.1", 21000 + (os.getpid() % 200) * 40, range(1, N + 1))


@pytest.fixture
def rig(fc_base):
    """make(options) -> (bridge, fakes, thread); everything is closed and joined afterwards."""
    made = []

    def make(**opts):
        sc, mission = load_mission("paper-cyclic", [], duration=opts.get("duration_s", 60.0))
        fleet = FleetSim(mission)
        fleet.warm_up()
        links = {i: open_link(f"udpin:127.0.0.1:{fc_base + i}", i, MAV_COMP_ID_AUTOPILOT1) for i in range(1, N + 1)}
        bridge = Bridge(fleet, links, None, BridgeOptions(**opts))
        fakes = {i: FakeCompanion(i, fc_base + i) for i in range(1, N + 1)}
        out = {}

        def body():
            out["missing"] = bridge.wait_for_companions()
            out["reason"] = bridge.run() if not out["missing"] else None

        th = threading.Thread(target=body, daemon=True)
        made.append((bridge, fakes, links, th))
        for f in fakes.values():
            f.heartbeat()
        th.start()
        return bridge, fakes, th, out

    yield make
    for bridge, fakes, links, th in made:
        bridge.request_stop(15)
        th.join(5.0)
        assert not th.is_alive(), "the bridge loop did not stop within 5 s"
        for f in fakes.values():
            f.close()
        for link in links.values():
            link.close()


def test_physics_waits_for_every_actuator_of_the_current_tick(rig):
    bridge, fakes, th, out = rig(lockstep=True, duration_s=60.0, failsafe_timeout_s=30.0, startup_timeout_s=30.0)
    for f in fakes.values():
        s = f.wait_state(10.0)
        assert s is not None and s[0] == 0
    time.sleep(0.3)
    assert bridge.fleet.tick == 0
    assert all(f.poll() == [] for f in fakes.values()), "a state for t > 0 was sent before any answer"
    fakes[1].answer(0)
    fakes[2].answer(0)
    fakes[3].answer(10)  # an answer for another tick does not count
    time.sleep(0.3)
    assert bridge.fleet.tick == 0
    assert all(f.poll() == [] for f in fakes.values())
    fakes[3].answer(0)
    for f in fakes.values():
        s = f.wait_state(2.0)
        assert s is not None and s[0] == 10
    assert bridge.fleet.tick == 1
    assert bridge.fc[3].stale == 1
    # climb at 1.3 weights for 49 more ticks; the reported altitude is the reference integration
    thrust = np.float32(1.3)
    for k in range(1, 50):
        for f in fakes.values():
            f.answer(10 * k, (float(thrust), 0.0, 0.0, 0.0))
        for f in fakes.values():
            s = f.wait_state(2.0)
            assert s is not None and s[0] == 10 * (k + 1)
    ref = FleetSim(bridge.fleet.mission)
    u = np.zeros((N, 4))
    u[:, 0] = 1.0  # tick 0 answered with hover
    dynamics.integrate_fleet(ref.states, u, ref.steps_per_tick, ref.dt, ref.model, ref.vp, np.zeros((N, 3)))
    u[:, 0] = float(thrust)
    dynamics.integrate_fleet(ref.states, u, 49 * ref.steps_per_tick, ref.dt, ref.model, ref.vp, np.zeros((N, 3)))
    for i, f in fakes.items():
        ms, att, pos = f.states[-1]
        assert ms == 500
        assert -pos.z == pytest.approx(ref.states[i - 1, 2], abs=1e-5)  # NED z is down
        assert -pos.vz == pytest.approx(ref.states[i - 1, 8], abs=1e-5)
        assert ref.states[i - 1, 2] == pytest.approx(0.5 * 0.3 * 0.49 ** 2, rel=0.01)  # a = 0.3 g_norm


def _serve_fakes(fakes, bridge, th, policy, limit_s=20.0):
    """Answer states by ``policy(sysid, ms) -> controls | None`` until the bridge ends."""
    start = time.monotonic()
    while th.is_alive() and time.monotonic() - start < limit_s:
        busy = False
        for i, f in fakes.items():
            for ms, att, pos in f.poll():
                busy = True
                c = policy(i, ms, att, pos)
                if c is not None:
                    f.answer(ms, c)
        if not busy:
            time.sleep(0.0003)
    return time.monotonic() - start


def test_silent_companion_gets_the_failsafe_and_does_not_stall_the_others(rig):
    timeout = 0.5
    bridge, fakes, th, out = rig(lockstep=True, duration_s=3.0, failsafe_timeout_s=timeout, startup_timeout_s=10.0)

    def policy(i, ms, att, pos):
        if i == 3 and 500 <= ms < 2000:
            return None  # companion 3 goes silent from t = 0.5 s to t = 2.0 s
        return hover(att, pos)

    wall = _serve_fakes(fakes, bridge, th, policy)
    th.join(2.0)
    assert out["reason"] == "duration"
    assert wall < timeout + 8.0  # bounded: one failsafe timeout plus 300 quick ticks
    v3 = bridge.fc[3]
    assert [e for _, e in v3.events] == ["lost", "rejoined"]
    t_lost, t_back = v3.events[0][0], v3.events[1][0]
    assert t_lost == pytest.approx(0.5, abs=0.011)
    assert 2.0 <= t_back <= 2.1
    assert 140 <= v3.failsafe_ticks <= 160
    assert bridge.fc[1].failsafe_ticks == 0 and bridge.fc[2].failsafe_ticks == 0
    assert bridge.fc[1].answers == 300 and bridge.fc[2].answers == 300
    res = bridge.fleet.result(bridge.inputs, bridge.wall_s)
    t = res.t
    k_lost, k_back = np.searchsorted(t, 0.6), np.searchsorted(t, 1.95)
    u3 = res.inputs[k_lost:k_back, 0, 2]
    assert np.allclose(u3[:, 0], FAILSAFE_THRUST_WEIGHTS)
    vz3 = res.states[:, 0, 2, 8]  # 0.9 weights: vz falls at 0.1 (normalised g) per second
    assert vz3[k_back] - vz3[k_lost] == pytest.approx(-0.1 * (t[k_back] - t[k_lost]), abs=0.01)
    assert np.all(np.abs(res.states[k_lost:k_back, 0, 2, 3:5]) < 0.05)  # level


def test_realtime_uses_the_latest_command_and_fails_safe_when_stale(rig):
    bridge, fakes, th, out = rig(lockstep=False, duration_s=1.5, failsafe_timeout_s=0.3, startup_timeout_s=5.0)

    def policy(i, ms, att, pos):
        if i == 3:
            return None  # never answers: flies the failsafe throughout
        if i == 2 and ms >= 700:
            return None  # goes stale at 0.7 s
        return (1.2, 0.0, 0.0, 0.0)

    wall = _serve_fakes(fakes, bridge, th, policy)
    th.join(2.0)
    assert out["reason"] == "duration"
    assert 1.4 <= wall <= 3.5  # real time
    assert bridge.fc[3].failsafe_ticks == 150 and bridge.fc[3].events == []
    assert [e for _, e in bridge.fc[2].events] == ["lost"]
    assert bridge.fc[2].events[0][0] == pytest.approx(1.0, abs=0.1)
    res = bridge.fleet.result(bridge.inputs, bridge.wall_s)
    assert res.states[-1, 0, 0, 2] > 0.2  # vehicle 1 climbed on its commands
    assert res.states[-1, 0, 2, 2] == 0.0  # vehicle 3 never left the ground


def test_realtime_a_companion_that_answers_late_is_logged_and_its_first_answer_time_reported(rig):
    """A companion booted after the clock started (another machine, powered on late) flies
    the failsafe until its first answer: the bridge says when it joined, summary.json has it."""
    bridge, fakes, th, out = rig(lockstep=False, duration_s=2.0, failsafe_timeout_s=0.3, startup_timeout_s=5.0)
    logs: list[str] = []
    bridge.log = logs.append

    def policy(i, ms, att, pos):
        return None if i == 3 and ms < 1300 else (1.2, 0.0, 0.0, 0.0)

    _serve_fakes(fakes, bridge, th, policy)
    th.join(2.0)
    assert out["reason"] == "duration"
    rep = bridge.report()
    # real time: an answer is timed when the bridge reads it, so a loaded host's scheduling
    # (this thread and the bridge's share the GIL) delays it by tens of ms; the late one's
    # is still more than a second after the others'
    assert rep["1"]["first_answer_t"] <= 0.3 and rep["2"]["first_answer_t"] <= 0.3  # the first ticks
    assert 1.3 - 0.02 <= rep["3"]["first_answer_t"] <= 1.3 + 0.4
    assert bridge.fc[3].events == []  # not "lost": it had never answered
    joined = [m for m in logs if m.startswith("vehicle 3: first answer")]
    assert len(joined) == 1 and "failsafe" in joined[0], logs
    assert not any(m.startswith(("vehicle 1: first", "vehicle 2: first")) for m in logs)


def test_failsafe_levels_and_stops_rotation():
    s = np.zeros(12)
    s[3], s[4], s[11] = 0.3, -0.2, 0.5
    out = failsafe_input(s, np.zeros(4))
    assert out[0] == FAILSAFE_THRUST_WEIGHTS
    assert out[1] < 0 and out[2] > 0 and out[3] < 0
    for _ in range(3000):  # 3 s of the paper model under the failsafe
        s = dynamics.step(s, failsafe_input(s, np.zeros(4)), 0.001)
    assert np.all(np.abs(s[[3, 4, 9, 10, 11]]) < 1e-2)


def _bridge_cmd(*args):
    return [sys.executable, "-m", "sim_bridge.cli", "serve", "--scenario", "paper-cyclic", *args]


def test_serve_exits_1_naming_companions_that_never_said_heartbeat(tmp_path, fc_base):
    radio_base = pick_port_block("127.0.0.1", fc_base + 100, range(1, N + 1))
    p = subprocess.run(_bridge_cmd("--startup-timeout", "1", "--base-port", str(fc_base),
                                   "--radio-base-port", str(radio_base), "--gcs-url", "none",
                                   "--out", str(tmp_path)), capture_output=True, text=True, timeout=60)
    assert p.returncode == 1, p.stderr
    assert "no HEARTBEAT from companion(s) 1, 2, 3" in p.stderr
    assert "vehicle 1: nothing received" in p.stderr  # the datagrams never came (not: came and were refused)


def test_serve_warns_of_a_key_file_others_can_read(tmp_path, fc_base):
    """A key copied to the bridge's machine without its mode: warned, as a companion does."""
    from mavio.signing import keygen

    key = keygen(tmp_path / "signing.key")
    key.chmod(0o644)
    radio_base = pick_port_block("127.0.0.1", fc_base + 100, range(1, N + 1))
    p = subprocess.run(_bridge_cmd("--startup-timeout", "1", "--base-port", str(fc_base), "--key", str(key),
                                   "--radio-base-port", str(radio_base), "--gcs-url", "none",
                                   "--out", str(tmp_path / "run")), capture_output=True, text=True, timeout=60)
    assert p.returncode == 1, p.stderr
    assert "readable by others (mode 644); chmod 600 it" in p.stderr


@pytest.mark.parametrize("args, needle", [
    (["--set", "radio.bogus=1"], "radio.bogus"),
    (["--set", "radio.loss=2"], "radio.loss=2"),
    (["--vehicles", "0"], "--vehicles 0"),
    (["--fc-url-template", "udpin:127.0.0.1:{nope}"], "--fc-url-template"),
    (["--gcs-url", "tcp:1.2.3.4"], "tcp:1.2.3.4"),
    (["--failsafe-timeout", "0"], "argument --failsafe-timeout: '0' must be a positive number"),
    (["--spin-wait", "0.5"], "--spin-wait 0.5"),
    (["--set", "sim.control_rate_hz=300", "--set", "sim.dt=0.0003333333333333333"], "whole milliseconds"),
])
def test_serve_refuses_bad_values_with_exit_2(tmp_path, args, needle):
    p = subprocess.run(_bridge_cmd(*args, "--out", str(tmp_path)), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr


def test_realtime_scores_each_answer_against_one_control_period(rig):
    """Vehicle 1 answers at once, vehicle 2 answers every state 25 ms late, vehicle 3 answers
    every other state: the deadline (answer within 10 ms of the state) is met by 1, missed
    by 2, and half met by 3."""
    bridge, fakes, th, out = rig(lockstep=False, duration_s=1.5, failsafe_timeout_s=1.0, startup_timeout_s=5.0)
    delayed = []  # (due wall time, ms) of vehicle 2's answers
    start = time.monotonic()
    while th.is_alive() and time.monotonic() - start < 20.0:
        now = time.monotonic()
        for i, f in fakes.items():
            for ms, att, pos in f.poll():
                if i == 2:
                    delayed.append((now + 0.025, ms))
                elif i == 1 or (ms // 10) % 2 == 0:
                    f.answer(ms, (1.0, 0.0, 0.0, 0.0))
        while delayed and delayed[0][0] <= now:
            fakes[2].answer(delayed.pop(0)[1], (1.0, 0.0, 0.0, 0.0))
        time.sleep(0.0003)
    th.join(2.0)
    assert out["reason"] == "duration"
    score = {i: (v.on_time, v.missed) for i, v in bridge.fc.items()}
    assert all(on + miss >= 100 for on, miss in score.values()), score  # ~150 ticks, start-up unscored
    on1, miss1 = score[1]
    assert on1 / (on1 + miss1) >= 0.8, score
    on2, miss2 = score[2]
    assert on2 / (on2 + miss2) <= 0.1, score
    on3, miss3 = score[3]
    assert 0.3 <= on3 / (on3 + miss3) <= 0.6, score
    assert all(not v.awaiting or max(v.awaiting) >= 1_400_000 for v in bridge.fc.values())  # nothing piles up
    # summary.json: the misses of each vehicle by the run's second (of a 1.5 s run: 0 and 1);
    # vehicle 2 misses every state of the second half second, vehicle 3 every other one
    by_s = {i: dict(r["deadline_missed_by_s"]) for i, r in ((int(k), r) for k, r in bridge.report().items())}
    assert set(by_s[2]) == {0, 1} and by_s[2][1] >= 40, by_s
    assert by_s[3].get(1, 0) >= 15, by_s


def test_a_missed_deadline_is_counted_in_the_runs_second_of_its_state():
    """A vehicle whose clock started 1.5 s into the run (``--stagger-start``): its state
    stamped 0.6 s of its own time was flown at 2.1 s of the run."""
    from sim_bridge import bridge as bridge_mod

    v = bridge_mod.VehicleFC(3, link=None, boot_ms=1500)  # type: ignore[arg-type]
    for stamp_us in (600_000, 400_000, 499_999, 2_600_000):
        bridge_mod._missed(v, stamp_us)
    assert v.missed == 4 and v.missed_by_s == {2: 1, 1: 2, 4: 1}


def test_a_late_bridge_scores_answers_by_their_arrival_not_by_when_it_reads_them(fc_base):
    """The bridge falls 40 ms behind while an answer sits unread: the kernel's receive time
    says it came within the control period, so it is on time, not missed."""
    sc, mission = load_mission("paper-cyclic", ["formation.shape=polygon"], vehicles=1, duration=1.0)
    fleet = FleetSim(mission)
    fleet.warm_up()
    link = open_link(f"udpin:127.0.0.1:{fc_base + 1}", 1, MAV_COMP_ID_AUTOPILOT1, whole_datagrams=True)
    fake = FakeCompanion(1, fc_base + 1)
    try:
        link.enable_rx_timestamps()
        bridge = Bridge(fleet, {1: link}, None, BridgeOptions(lockstep=False, duration_s=1.0))
        fake.heartbeat()
        assert bridge.wait_for_companions(timeout_s=5.0, settle_s=0.05) == []
        bridge._rt_wall0, bridge._running = bridge.clock(), True
        for k in range(3):
            bridge._tick()  # sends the state of tick k
            got = fake.wait_state(2.0)
            assert got is not None and got[0] == 10 * k
            fake.answer(got[0])
            time.sleep(0.04 if k == 1 else 0.002)  # the bridge is busy elsewhere after tick 1
        bridge._tick()
        v = bridge.fc[1]
        assert v.answers == 3
        assert (v.on_time, v.missed) == (2, 0), (v.on_time, v.missed)  # the first answer is not scored
    finally:
        fake.close()
        link.close()


class HubRig:
    """A bridge with the radio hub and a fake companion on each FC and radio link; its run
    and the fakes' answers (hover) in threads, started by :meth:`start`; :meth:`close` stops
    and closes everything."""

    def __init__(self, fc_base, tmp_path, radio_base, gcs_url, duration_s, **opts):
        from sim_bridge.radio import RadioConfig
        from sim_bridge.serve import open_radio_hub

        sc, mission = load_mission("paper-cyclic", [], duration=duration_s)
        fleet = FleetSim(mission)
        fleet.warm_up()
        self.links = {i: open_link(f"udpin:127.0.0.1:{fc_base + i}", i, MAV_COMP_ID_AUTOPILOT1)
                      for i in range(1, N + 1)}
        self.hub = open_radio_hub(range(1, N + 1), "127.0.0.1", radio_base, gcs_url, RadioConfig(), 0,
                                  tmp_path / "radio.tlog")
        self.logs: list[str] = []
        self.bridge = Bridge(fleet, self.links, self.hub, BridgeOptions(duration_s=duration_s, **opts),
                             log=self.logs.append)
        self.fakes = {i: FakeCompanion(i, fc_base + i, radio_base + i) for i in range(1, N + 1)}
        self.out: dict = {}
        self.th = threading.Thread(target=self._body, daemon=True)
        self.serving = threading.Thread(target=_serve_fakes, daemon=True,
                                        args=(self.fakes, self.bridge, self.th, lambda i, ms, a, p: hover(a, p)))

    def _body(self):
        self.out["missing"] = self.bridge.wait_for_companions()
        self.out["reason"] = self.bridge.run()

    def start(self) -> None:
        for f in self.fakes.values():
            f.heartbeat()  # FC and radio: the hub learns every companion's address
        self.th.start()
        self.serving.start()

    def close(self, *threads) -> None:
        self.bridge.request_stop(15)
        self.th.join(5.0)
        for t in (self.serving, *threads):
            if t.ident is not None:
                t.join(5.0)  # it stops once the bridge has: not mid-read of a fake we close
        for f in self.fakes.values():
            f.close()
        for link in self.links.values():
            link.close()
        self.hub.close()


def _gcs_lockstep_rig(fc_base, tmp_path, duration_s: float, failsafe_timeout_s: float):
    """A --gcs-lockstep HubRig whose ground station is a plain UDP socket (5 s receive
    timeout) on the rig's GCS port: (socket, rig)."""
    import socket

    radio_base = pick_port_block("127.0.0.1", fc_base + 100, range(0, N + 1))
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", radio_base))
    gcs.settimeout(5.0)
    rig = HubRig(fc_base, tmp_path, radio_base, f"udpout:127.0.0.1:{radio_base}", duration_s, lockstep=True,
                 failsafe_timeout_s=failsafe_timeout_s, startup_timeout_s=10.0, gcs_lockstep=True)
    return gcs, rig


def test_gcs_lockstep_waits_for_the_ground_station_then_drops_a_silent_one(fc_base, tmp_path):
    """--gcs-lockstep: the clock waits at a tick until the ground station has answered the
    radio's TIMESYNC request; a ground station silent for failsafe_timeout_s leaves the
    lockstep and the run goes on."""

    from mavio.link import mavlink2

    gcs, rig = _gcs_lockstep_rig(fc_base, tmp_path, 3.0, failsafe_timeout_s=0.5)
    bridge, hub, th, out, logs = rig.bridge, rig.hub, rig.th, rig.out, rig.logs
    try:
        rig.start()
        parser = mavlink2.MAVLink(None)
        enc = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        requests = []
        while len(requests) < 3:  # what reaches the GCS here: RADIO_STATUS at t = 0, 1, 2 s
            for m in parser.parse_buffer(gcs.recvfrom(65535)[0]) or []:
                if m.get_type() == "TIMESYNC":
                    requests.append(m.ts1)
                    if len(requests) < 3:
                        gcs.sendto(bytes(enc.timesync_encode(1, m.ts1).pack(enc)),
                                   ("127.0.0.1", hub.endpoints[255].local[1]))
        tick = bridge.fleet.tick
        time.sleep(0.3)  # the third request is not answered yet: the clock stays at its tick
        assert bridge.fleet.tick == tick and hub.gcs_awaiting == requests[-1]
        assert requests == [0, 1_000_000_000, 2_000_000_000]  # ts1: the tick's simulated time, ns
        th.join(20.0)
        assert out == {"missing": [], "reason": "duration"}
        assert hub.counters.gcs_answers == 2 and bridge.gcs_left_at == pytest.approx(requests[-1] / 1e9, abs=0.011)
        assert any("leaves the lockstep" in line for line in logs), logs
        assert all(v.failsafe_ticks == 0 for v in bridge.fc.values())
    finally:
        rig.close()
        gcs.close()


def test_gcs_lockstep_sends_an_unanswered_request_again_so_a_late_ground_station_joins(fc_base, tmp_path):
    """--gcs-lockstep: a ground station that missed the first TIMESYNC request (it was not
    listening yet) gets it again every 0.5 s; answering the repeat, it joins within a second
    instead of holding the clock for the startup timeout and leaving the lockstep."""

    from mavio.link import mavlink2
    from sim_bridge.bridge import GCS_SYNC_REPEAT_S

    gcs, rig = _gcs_lockstep_rig(fc_base, tmp_path, 2.0, failsafe_timeout_s=2.0)
    bridge, hub, th, out, logs = rig.bridge, rig.hub, rig.th, rig.out, rig.logs
    try:
        rig.start()
        parser = mavlink2.MAVLink(None)
        enc = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        seen: list[tuple[int, float]] = []  # (ts1, wall) of every request received
        while th.is_alive():
            try:
                data = gcs.recvfrom(65535)[0]
            except TimeoutError:
                break
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "TIMESYNC":
                    seen.append((m.ts1, time.monotonic()))
                    if len(seen) > 1:  # the first copy is missed; every later one answered
                        gcs.sendto(bytes(enc.timesync_encode(1, m.ts1).pack(enc)),
                                   ("127.0.0.1", hub.endpoints[255].local[1]))
        th.join(20.0)
        assert out == {"missing": [], "reason": "duration"}
        assert seen[0][0] == seen[1][0] == 0  # t = 0's request, twice
        assert seen[1][1] - seen[0][1] == pytest.approx(GCS_SYNC_REPEAT_S, abs=0.25)
        assert hub.counters.gcs_sync_repeats >= 1 and hub.counters.gcs_answers >= 2
        assert bridge.gcs_left_at is None and not any("leaves the lockstep" in line for line in logs), logs
    finally:
        rig.close()
        gcs.close()


def test_realtime_radio_deliveries_go_out_once_per_tick_before_the_states(fc_base, tmp_path):
    """Real time: a neighbour's frames go on the air as they arrive, but what the radio
    delivers reaches a node at the next tick, together: 5 frames sent 4 ms apart (over 2-3
    ticks) arrive in 2.6 datagrams on average, not one per frame as when the bridge delivered
    each time it woke for an arrival, and none is lost."""
    import select

    from mavio.link import mavlink2
    from sim_bridge.udp import frame_header, split_frames

    radio_base = pick_port_block("127.0.0.1", fc_base + 100, range(0, N + 1))
    rig = HubRig(fc_base, tmp_path, radio_base, "udpout:127.0.0.1:9", 4.0, lockstep=False, failsafe_timeout_s=1.0,
                 startup_timeout_s=10.0)
    fakes, th, out = rig.fakes, rig.th, rig.out
    got: list[int] = []  # per datagram node 2 receives: the frames of vehicle 1 in it
    sock = fakes[2].radio.port

    def listen():
        while th.is_alive():
            if select.select([sock], [], [], 0.05)[0]:
                frames, _ = split_frames(sock.recvfrom(65535)[0])
                got.append(sum(1 for f in frames if frame_header(f)[0] == 1
                               and frame_header(f)[2] == mavlink2.MAVLINK_MSG_ID_NAMED_VALUE_INT))

    listener = threading.Thread(target=listen, daemon=True)
    try:
        rig.start()
        listener.start()
        time.sleep(1.0)  # running
        bursts = 20
        for b in range(bursts):
            for k in range(5):  # five datagrams, 4 ms apart: each on the air before the next comes
                fakes[1].radio.mav.named_value_int_send(b, b"N", k)
                time.sleep(0.004)
            time.sleep(0.05)
        th.join(20.0)
        assert out == {"missing": [], "reason": "duration"}
        with_frames = [n for n in got if n]
        assert sum(with_frames) == 5 * bursts  # none lost (no loss, one sender: no collision)
        assert len(with_frames) <= 3.5 * bursts, with_frames  # delivered as the bridge woke: ~5 per burst
    finally:
        rig.close(listener)


def test_each_vehicles_radio_datagram_goes_out_right_before_its_state(fc_base, tmp_path):
    """Every tick the bridge writes each vehicle's radio deliveries right before that
    vehicle's state (so its companion wakes once for both), in vehicle order, and holds
    nothing after the tick."""
    radio_base = pick_port_block("127.0.0.1", fc_base + 100, range(0, N + 1))
    rig = HubRig(fc_base, tmp_path, radio_base, "udpout:127.0.0.1:9", 1.0, lockstep=True, failsafe_timeout_s=2.0,
                 startup_timeout_s=10.0)
    events: list[tuple] = []
    release, send_state, release_all = rig.hub.release, rig.bridge._send_state, rig.hub.release_all
    rig.hub.release = lambda node: events.append(("radio", node)) or release(node)  # type: ignore[method-assign]
    rig.hub.release_all = lambda: events.append(("rest",)) or release_all()  # type: ignore[method-assign]
    rig.bridge._send_state = (  # type: ignore[method-assign]
        lambda v, *a, **k: events.append(("state", v.sysid)) or send_state(v, *a, **k))
    try:
        def policy(i, ms, att, pos):
            if i == 1 and ms in (200, 300, 400):  # vehicle 1 broadcasts, for nodes 2, 3 and the ground station
                rig.fakes[1].radio.mav.named_value_int_send(ms, b"N", ms)
            return hover(att, pos)

        rig.serving = threading.Thread(target=_serve_fakes, daemon=True, args=(rig.fakes, rig.bridge, rig.th, policy))
        rig.start()
        rig.th.join(30.0)
        assert rig.out == {"missing": [], "reason": "duration"}
        assert rig.hub.hold_nodes == frozenset() and rig.hub._held_out == {}
        tick = [e for i in range(1, N + 1) for e in (("radio", i), ("state", i))] + [("rest",)]
        ticks = len(events) // len(tick)
        assert ticks >= 99 and events[:ticks * len(tick)] == tick * ticks
        c = rig.hub.counters  # what went on the air reached both neighbours and the ground station
        assert c.frames_on_air == 3 and c.deliveries == 3 * 3
    finally:
        rig.close()


@pytest.mark.parametrize("where", ["_select", "_sleep_until"])
def test_realtime_radio_delivers_again_at_once_after_the_bridge_stalls(fc_base, tmp_path, where):
    """Real time: a bridge that stalls (here 2.5 s in one tick, as a descheduled process:
    inside its wait for the tick, or once the wait is over) restarts its schedule; the radio
    restarts with it: what a node broadcasts after the stall reaches its neighbours within a
    few ticks, not once the simulated clock has caught up with the wall clock of the stall
    (what arrived during it went on the air at the stall's wall time, the medium ran ahead of
    the simulated clock by the stall's length and delivered nothing as long again)."""
    import select

    from mavio.link import mavlink2
    from sim_bridge.udp import frame_header, split_frames

    radio_base = pick_port_block("127.0.0.1", fc_base + 100, range(0, N + 1))
    rig = HubRig(fc_base, tmp_path, radio_base, "udpout:127.0.0.1:9", 6.0, lockstep=False, failsafe_timeout_s=5.0,
                 startup_timeout_s=10.0)
    fakes, th, out, bridge = rig.fakes, rig.th, rig.out, rig.bridge
    original, stalled = getattr(bridge, where), []

    def stall_once(arg):  # the first tick at t >= 1 s is 2.5 s late
        original(arg)
        if not stalled and bridge.fleet.t_s >= 1.0:
            stalled.append(time.monotonic())
            time.sleep(2.5)
    setattr(bridge, where, stall_once)
    sent: dict[int, float] = {}  # frame value -> wall time sent by vehicle 1
    heard: dict[int, float] = {}  # ... -> wall time node 2 received it
    sock = fakes[2].radio.port

    def listen():
        while th.is_alive():
            if select.select([sock], [], [], 0.05)[0]:
                now = time.monotonic()
                frames, _ = split_frames(sock.recvfrom(65535)[0])
                for f in frames:
                    if frame_header(f)[0] == 1 and frame_header(f)[2] == mavlink2.MAVLINK_MSG_ID_NAMED_VALUE_INT:
                        m = mavlink2.MAVLink(None).parse_char(f)
                        heard.setdefault(m.value, now)

    listener = threading.Thread(target=listen, daemon=True)
    try:
        rig.start()
        listener.start()
        time.sleep(0.5)
        k = 0
        while th.is_alive() and k < 200:
            k += 1
            sent[k] = time.monotonic()
            fakes[1].radio.mav.named_value_int_send(k, b"N", k)
            time.sleep(0.05)
        th.join(20.0)
        assert out == {"missing": [], "reason": "duration"}
        assert stalled and bridge.slips == 1, (stalled, rig.logs)
        end = max(sent.values())  # about when the run ended: what was sent in its last ticks may not be delivered
        after = {v: t for v, t in sent.items() if stalled[0] + 2.6 < t < end - 0.3}  # once the bridge runs again
        assert len(after) >= 10, (sent, stalled)
        delays = sorted(heard[v] - t for v, t in after.items() if v in heard)
        assert len(delays) == len(after), (sorted(after), sorted(heard))  # none lost (no loss configured)
        assert delays[-1] < 0.3, delays  # a tick or two, not the stall's 2.5 s
    finally:
        rig.close(listener)


def _rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ZYX Euler angles -> rotation matrix."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


@pytest.mark.parametrize("angles", [(450.0, -7.5, 20.0), (0.3, 2.0, -1.0), (-3.0, -1.9, 3.1), (0.3, -0.2, 3.0)])
def test_a_flipped_vehicles_attitude_is_sent_inside_common_xml_ranges(angles):
    """ATTITUDE roll and yaw in [-pi, pi], pitch in [-pi/2, pi/2] (as the conformance check
    holds them), whatever the simulated angles' winding (a vehicle that flipped has a roll of
    hundreds of rad) and the same rotation; inside the ranges the very floats."""
    import math

    from mavio.link import mavlink2
    from mavio.conformance import check_message
    from sim_bridge.bridge import VehicleFC

    class Capture:
        def send_fields(self, msgs):
            self.msgs = msgs

    link = Capture()
    v = VehicleFC(2, link)  # type: ignore[arg-type]
    s = np.zeros(12)
    s[3:6] = angles  # roll, pitch, yaw (rad)
    Bridge._send_state(None, v, s, 1234)  # type: ignore[arg-type]  (no battery: self unused)
    (att_cls, att), (pos_cls, _) = link.msgs
    assert att_cls is mavlink2.MAVLink_attitude_message and att[0] == 1234
    roll, pitch, yaw = att[1:4]
    assert -math.pi <= roll <= math.pi and -math.pi / 2 <= pitch <= math.pi / 2 and -math.pi <= yaw <= math.pi
    assert np.allclose(_rotation(roll, pitch, yaw), _rotation(*angles), atol=1e-9)
    problems: list[str] = []
    check_message(att_cls(*att), problems, "ATTITUDE")
    assert problems == []
    if angles == (0.3, -0.2, 3.0):
        assert (roll, pitch, yaw) == angles  # unchanged inside the ranges


def test_a_companion_that_is_heard_but_refused_is_named_with_the_reason(fc_base):
    """On separate machines the usual start-up failures are a key not copied, another key, a
    machine whose clock is off (signing timestamps are wall clock), a companion given the
    wrong --sysid or port, and datagrams that never arrive: each is named, not only 'no
    HEARTBEAT' (the companion is running)."""
    from mavio.signing import Signer
    from sim_bridge.bridge import silence_reason

    key, other = bytes(range(32)), bytes(range(1, 33))
    n = 6
    sc, mission = load_mission("paper-cyclic", ["formation.shape=polygon"], vehicles=n, duration=1.0)
    fleet = FleetSim(mission)
    base = pick_port_block("127.0.0.1", fc_base + 300, range(1, n + 1))
    links = {i: open_link(f"udpin:127.0.0.1:{base + i}", i, MAV_COMP_ID_AUTOPILOT1, whole_datagrams=True,
                          signer=Signer(key)) for i in range(1, n + 1)}
    fakes = [FakeCompanion(1, base + 1, key=other), FakeCompanion(2, base + 2),
             FakeCompanion(1, base + 3, key=key), FakeCompanion(4, base + 4)]
    Signer(key, clock=lambda: time.time() - 3600.0).attach(fakes[3].fc.mav)  # its machine's clock is 1 h slow
    fakes.append(FakeCompanion(6, base + 6, key=key))  # vehicle 5: nobody sends to it
    try:
        bridge = Bridge(fleet, links, None, BridgeOptions(lockstep=True, duration_s=1.0))
        for f in fakes:
            f.heartbeat()
        assert bridge.wait_for_companions(timeout_s=1.0, settle_s=0.05) == [1, 2, 3, 4, 5]
        why = {i: silence_reason(bridge.fc[i]) for i in range(1, 6)}
        assert "signed with another key" in why[1] and "--key" in why[1]
        assert "unsigned" in why[2] and "without --key" in why[2]
        assert "from sysid 1" in why[3] and "--sysid 1" in why[3]
        assert "signing timestamp out of range" in why[4] and "clock" in why[4]
        assert "nothing received" in why[5] and "--autopilot" in why[5]
    finally:
        for f in fakes:
            f.close()
        for link in links.values():
            link.close()
