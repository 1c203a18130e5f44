"""Broadcast slots phase-locked to the lowest sysid heard (companion/ratecontrol.py, SlotSync).

A small pure fleet: each vehicle's clock is its own (``time_boot_ms`` = wall + boot offset),
each steps every 10 ms at its own sub-step phase from its own start, and a broadcast sent at
a step reaches the others ``latency`` ms later (air time, CSMA) and is handled before
their next step, stamped with the clock of their last one (as the companion's runner hands
radio frames over: companion/ground.py, ``_stamp``)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from companion.config import Setup
from companion import ratecontrol
from companion.ratecontrol import SYNC_MAX_STEP, BroadcastSchedule
from flightcore.companion_settings import CompanionConfig
from flightcore.errors import FormationError

P = 100  # ms, the broadcast period at 10 Hz
TICK = 10  # ms, the companions' control period
NAMES = ("hb", "bcast", "target", "health", "batt", "global", "cfg")


class Fleet:
    """``starts[i]``: wall ms of vehicle i+1's first step; ``boots[i]``: its clock's offset
    on the wall clock (time_boot_ms = wall + boot). ``silent``: sysid -> wall ms from which
    its broadcasts are no longer heard."""

    def __init__(self, starts, boots=None, sync=True, slots=True, silent=None, latency=3, estimate=None,
                 setting=-1.0):
        self.n = len(starts)
        cfg = replace(CompanionConfig(), slot_sync=sync, broadcast_slots=slots, slot_sync_latency_ms=setting)
        self.s = [BroadcastSchedule(i + 1, self.n, cfg) for i in range(self.n)]
        if estimate is not None:  # the radio link's latency estimate (companion/cli.py)
            for sched in self.s:
                sched.set_radio_latency(estimate)
        self.starts = list(starts)
        self.boots = list(boots) if boots is not None else [0] * self.n
        self.silent = silent or {}
        self.fires: dict[int, list[int]] = {i + 1: [] for i in range(self.n)}  # wall ms of bcast
        self.local: dict[int, list[int]] = {i + 1: [] for i in range(self.n)}  # own clock ms of bcast
        self.latency = latency
        self.inbox: list[list[tuple[int, int, int]]] = [[] for _ in range(self.n)]
        self.last_clock: list[int | None] = [None] * self.n

    def run(self, until_ms: int) -> "Fleet":
        for w in range(0, until_ms, 1):  # 1 ms resolution of the wall clock
            for i in range(self.n):
                if w < self.starts[i] or (w - self.starts[i]) % TICK:
                    continue
                sched = self.s[i]
                for src, stamp, _ in (m for m in self.inbox[i] if m[2] <= w):  # delivered by now
                    sched.heard(src, stamp, self.last_clock[i])
                self.inbox[i] = [m for m in self.inbox[i] if m[2] > w]
                t = w + self.boots[i]
                self.last_clock[i] = t
                for name in NAMES:
                    if sched.due(name, t) and name == "bcast":
                        self.fires[i + 1].append(w)
                        self.local[i + 1].append(t)
                        if w < self.silent.get(i + 1, 10 ** 9):
                            for j in range(self.n):
                                if j != i:
                                    self.inbox[j].append((i + 1, t, w + self.latency))
        return self

    def phase_error(self, sysid: int, after_ms: int) -> list[int]:
        """Each broadcast of ``sysid`` after ``after_ms`` less its slot on vehicle 1's grid,
        wrapped to +-P/2, ms (wall clock: the truth the vehicles cannot see)."""
        ref = [w for w in self.fires[1]]
        slot = self.s[sysid - 1].slot_ms(sysid)
        out = []
        for w in self.fires[sysid]:
            if w < after_ms:
                continue
            r = max(x for x in ref if x <= w)  # vehicle 1's broadcast before it
            out.append((w - r - slot + P // 2) % P - P // 2)
        return out


def test_converges_from_an_arbitrary_phase_within_eight_periods_and_stays():
    # vehicle 2 of 3 boots 1.247 s after vehicle 1: 47 ms of phase (its slot: 33 ms after 1's)
    f = Fleet([0, 1250, 2000], boots=[5000, 123, 77_777]).run(8000)
    start2 = 1250
    errs = f.phase_error(2, after_ms=start2)
    assert abs(errs[0]) > 20  # the problem: a late boot lands in another slot
    settled = f.phase_error(2, after_ms=start2 + 8 * P + 3 * P)  # 3 frames to learn, 8 to converge
    assert settled and all(abs(e) < TICK for e in settled), settled
    assert all(abs(e) < TICK for e in f.phase_error(3, after_ms=2000 + 11 * P))
    assert f.s[1].sync.reference == 1 and f.s[2].sync.reference == 1


@pytest.mark.parametrize("start2", [1220, 1240, 1260])  # 27, 47, -33 ms off its slot
def test_bounded_step_never_skips_or_doubles_a_broadcast(start2):
    f = Fleet([0, start2]).run(6000)
    fires = f.local[2]
    gaps = [b - a for a, b in zip(fires, fires[1:])]
    limit = int(P * SYNC_MAX_STEP)
    assert min(gaps) >= P - limit - TICK and max(gaps) <= P + limit + TICK, gaps
    span = fires[-1] - fires[0]
    assert len(fires) - 1 == pytest.approx(span / P, abs=1)  # one broadcast a period, give or take the slew
    assert f.s[1].sync.corrections >= 2  # it did have to move (more than one bounded step)
    # every slotted message moved with the broadcasts: the 1 Hz ones stay 1 s apart, +-the slew
    assert f.s[1].sync.moved_ms <= P // 2 + TICK


def test_without_sync_a_late_boot_keeps_its_arbitrary_phase():
    f = Fleet([0, 1250], sync=False).run(4000)
    errs = f.phase_error(2, after_ms=2500)
    assert errs and set(errs) == {-P // 2}  # slot 50 of 2 vehicles: 1250 + 50 is half a period off, for good
    assert f.s[1].sync.corrections == 0


def test_falls_back_to_free_running_when_the_reference_goes_silent():
    f = Fleet([0, 1250], silent={1: 4000}).run(9000)
    s2 = f.s[1]
    fires = f.fires[2]
    after = [w for w in fires if w >= 4000 + 1000 + P]  # past the neighbour timeout (1 s)
    gaps = {b - a for a, b in zip(after, after[1:])}
    assert gaps == {P}  # free-running at the nominal period
    assert s2.sync.reference is None
    # the phase it had when the reference went silent is kept (no jump back)
    assert all(abs(e) < TICK for e in f.phase_error(2, after_ms=3000) if e is not None)


def test_hands_the_lock_to_the_next_lowest_sysid():
    # vehicle 1 goes silent; vehicle 3 then locks to vehicle 2 (slot 33 ms -> its own 67 ms)
    f = Fleet([0, 1250, 1630], silent={1: 3000}).run(9000)
    assert f.s[2].sync.reference == 2
    f2, f3 = f.fires[2], f.fires[3]
    late = [w for w in f3 if w >= 6000]
    for w in late:
        r = max(x for x in f2 if x <= w)
        assert abs(((w - r) - 34 + P // 2) % P - P // 2) < TICK  # 67 - 33


def test_aligned_start_makes_no_correction_and_matches_the_free_schedule():
    """Lockstep and the batch engine: one clock, one first step: the slots are aligned by
    construction, so the sync never moves them (sim_bridge/kernel.py ``_due`` has no sync)."""
    for n in (3, 7, 10):
        on = Fleet([0] * n).run(5000)
        off = Fleet([0] * n, sync=False).run(5000)
        assert on.local == off.local
        assert all(s.sync.corrections == 0 for s in on.s)
    # slots off: every vehicle at the same instant, with or without the sync
    on, off = Fleet([0] * 4, slots=False).run(3000), Fleet([0] * 4, slots=False, sync=False).run(3000)
    assert on.local == off.local


def test_ten_vehicles_booted_at_random_times_take_distinct_slots():
    starts = [0, 370, 760, 1110, 1490, 1850, 2230, 2610, 2980, 3330]
    boots = [17 * i * i for i in range(10)]
    on = Fleet(starts, boots=boots).run(12_000)
    for sysid in range(2, 11):
        errs = on.phase_error(sysid, after_ms=9000)
        assert errs and all(abs(e) < TICK for e in errs), (sysid, errs)
    phases = {w % P for v in range(1, 11) for w in on.fires[v] if 11_000 <= w < 11_100}
    assert len(phases) == 10  # one vehicle per 10 ms step of the period
    off = Fleet(starts, boots=boots, sync=False).run(12_000)
    phases_off = [w % P for v in range(1, 11) for w in off.fires[v] if 11_000 <= w < 11_100]
    assert len(set(phases_off)) < 10  # unsynchronised, some share a step


def test_a_serial_modems_latency_is_taken_off_each_arrival():
    """Through two transparent modems a broadcast arrives ~32 ms after it was sent (57600
    baud, a signed state burst): taken for its send time, every follower would sit that much
    late in its slot, and the third of 3 vehicles (slot 67 ms) would run into the leader's
    next burst. With the link's estimate (or a setting) the slots are where they belong."""
    lat = 32
    starts, boots = [0, 1250, 2030], [5000, 123, 77_777]
    late = Fleet(starts, boots=boots, latency=lat).run(8000)  # no estimate: the lag stays
    for sysid in (2, 3):
        errs = late.phase_error(sysid, after_ms=6000)
        assert errs and all(abs(e - lat) <= TICK for e in errs), (sysid, errs)
    for kw in ({"estimate": ratecontrol.state_burst_latency_ms(57600, signed=True)}, {"setting": float(lat)}):
        on = Fleet(starts, boots=boots, latency=lat, **kw).run(8000)
        for sysid in (2, 3):
            errs = on.phase_error(sysid, after_ms=6000)
            assert errs and all(abs(e) < TICK for e in errs), (kw, sysid, errs)
    # a setting wins over the estimate; -1 leaves the estimate
    both = Fleet(starts, boots=boots, latency=lat, estimate=80.0, setting=float(lat)).run(8000)
    assert all(abs(e) < TICK for e in both.phase_error(3, after_ms=6000))
    assert both.s[2].sync.latency_ms == lat


def test_modem_latency_estimate_at_57600_baud():
    # a signed state burst: two 53-byte frames; the first 100-byte RF packet crosses the
    # sender's UART (17.4 ms), CSMA-CA + CCA + turnaround (1.44 ms), 117 bytes on air at
    # 250 kb/s (3.74 ms), the first frame out of the receiver's UART (9.2 ms)
    assert ratecontrol.state_burst_latency_ms(57600, signed=True) == pytest.approx(31.75, abs=0.01)
    # unsigned: an 80-byte burst is one packet sent after RO (3 chars) of silence
    assert ratecontrol.state_burst_latency_ms(57600, signed=False) == pytest.approx(
        (80 + 3 + 40) * 10 / 57600 * 1e3 + 1.44 + 97 * 8 / 250e3 * 1e3, abs=0.01)
    assert ratecontrol.state_burst_latency_ms(None, signed=True) == 0.0  # UDP
    # twice the baud halves the UART parts only
    assert ratecontrol.state_burst_latency_ms(115200, signed=True) == pytest.approx(
        (100 + 53) * 10 / 115200 * 1e3 + 1.44 + 3.744, abs=0.01)
    with pytest.raises(Exception, match="slot_sync_latency_ms=-2"):
        CompanionConfig(slot_sync_latency_ms=-2.0)


def test_the_companion_takes_the_baud_of_its_serial_radio():
    from companion.cli import radio_baud
    assert radio_baud("/dev/ttyUSB0,115200") == 115200
    assert radio_baud("/dev/ttyUSB0") == 57600  # the serial link's default
    assert radio_baud("udpout:127.0.0.1:14701") is None and radio_baud(None) is None
    assert radio_baud("/dev/ttyUSB0,fast") is None  # opening the link names the bad baud (exit 2)


def test_the_latency_survives_a_parameter_change_and_a_new_one_restarts_the_samples():
    s = BroadcastSchedule(2, 3, CompanionConfig())
    s.set_radio_latency(31.7)
    for k in range(5):
        s.heard(1, 100 * k, 232 + 100 * k)
    assert s.sync.latency_ms == 32 and s.sync.source(700) == 1
    s.configure(3, replace(CompanionConfig(), broadcast_rate_hz=5.0))  # Companion.install: a new Setup
    assert s.sync.latency_ms == 32 and s.sync.source(700) == 1  # kept, and so are the samples
    s.configure(3, replace(CompanionConfig(), slot_sync_latency_ms=10.0))
    assert s.sync.latency_ms == 10 and s.sync.source(700) is None  # measured with 32 ms: dropped


def test_reference_clock_jump_restarts_its_samples():
    s = BroadcastSchedule(2, 3, CompanionConfig())
    for k in range(10):
        s.heard(1, 5000 + 100 * k, 200 + 100 * k)
    assert s.sync.source(1200) == 1
    s.heard(1, 10, 1300)  # vehicle 1 rebooted: its clock went back
    assert s.sync.source(1300) is None  # one sample of the new clock: not a reference yet
    s.heard(1, 110, 1400), s.heard(1, 210, 1500)
    assert s.sync.source(1500) == 1
    # the new offset 1290 ms: its broadcast at 210 is at our 1500, our slot 33 ms later
    assert s.sync.error_ms(1523, P, 33, s.slot_ms) == -10
    higher = BroadcastSchedule(1, 3, CompanionConfig())
    for k in range(10):
        higher.heard(2, 100 * k, 100 * k)
    assert higher.sync.source(1000) is None  # vehicle 1 locks to nobody: it is the time base


def test_slot_sync_is_a_scenario_setting_refused_when_misspelt():
    assert CompanionConfig().slot_sync is False  # opt-in: docs/radio.md, Slot synchronisation
    assert Setup.load("paper-cyclic", ["companion.slot_sync=true"]).config.slot_sync is True
    with pytest.raises(FormationError, match="slot_synk"):
        Setup.load("paper-cyclic", ["companion.slot_synk=false"])


# ------------------------------------------------------------------ real time, real companions

@pytest.mark.sitl
def test_realtime_staggered_start_slots_align(tmp_path):
    """3 companions whose flight controllers boot 0.37 s apart (their own time_boot_ms,
    first states in arbitrary slots): from 3 s on, every broadcast of vehicles 2 and 3 is
    in its slot of vehicle 1's grid (radio.tlog times): median |error| under one control
    step (10 ms), at least 75% within 16 ms (half of a 33 ms slot)."""
    import os
    import subprocess
    import sys

    from procs import stop_run
    from sim_bridge import slotphase
    from sim_bridge.udp import pick_port_block

    base = pick_port_block("127.0.0.1", 26000 + (os.getpid() % 200) * 40, range(1, 4))
    radio = pick_port_block("127.0.0.1", base + 10, range(0, 4), avoid={base + 1, base + 2, base + 3})
    cmd = [sys.executable, "-m", "sim_bridge.cli", "up", "--vehicles", "3", "--scenario", "paper-cyclic",
           "--realtime", "--duration", "5", "--stagger-start", "0.37", "--set", "companion.slot_sync=true",
           "--out", str(tmp_path),
           "--base-port", str(base), "--radio-base-port", str(radio + 1), "--gcs-url", f"udpout:127.0.0.1:{radio}"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _, err = p.communicate(timeout=120)
    finally:
        stop_run(p, tmp_path)
    assert p.returncode == 0, err[-2000:]
    times = slotphase.broadcast_times(tmp_path / "radio.tlog", after_s=3.0)
    errs = slotphase.phase_errors(times, 3, 100)
    assert all(len(errs[s]) >= 15 for s in (2, 3)), {s: len(e) for s, e in errs.items()}
    for sysid, (median, _) in slotphase.summarise(errs).items():
        within = sum(abs(e) < 16.0 for e in errs[sysid]) / len(errs[sysid])
        # unsynchronised, this start puts them 23 and 43 ms off (docs/radio.md); the tail is
        # the companions' own send delay on a loaded host, not the schedule
        assert median < 10.0 and within >= 0.75, (sysid, median, within, errs[sysid][:20])
    for sysid in (2, 3):
        assert "broadcast slots locked to vehicle 1's" in (tmp_path / f"companion-{sysid}.log").read_text()


def test_slotphase_from_the_shell_prints_each_followers_error(tmp_path, capsys):
    """``python -m sim_bridge.slotphase RADIO.TLOG``: vehicle 2 in its slot (33 ms after
    vehicle 1 at 3 vehicles, 10 Hz), vehicle 3 27 ms late; a missing file is exit 2."""
    from pymavlink.dialects.v20 import common as mav2

    from mavio.tlog import TlogWriter
    from sim_bridge import slotphase

    w = TlogWriter(tmp_path / "radio.tlog")
    encoders = {i: mav2.MAVLink(None, srcSystem=i, srcComponent=slotphase.COMPANION_COMPID) for i in (1, 2, 3)}
    for k in range(20):
        for sysid, late in ((1, 0.0), (2, 0.0), (3, 0.027)):
            at = slotphase.slot_offset_ms("bcast", sysid, 3, 100) / 1000.0 + late
            msg = mav2.MAVLink_local_position_ned_message(100 * k, 0, 0, 0, 0, 0, 0)
            w.write(msg.pack(encoders[sysid]), t_s=1000.0 + 0.1 * k + at)
    w.close()
    assert slotphase.main([str(tmp_path / "radio.tlog"), "--after", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "vehicle 2: median 0.0, p90 0.0 (15 broadcasts)" in out
    assert "vehicle 3: median 27.0" in out
    with pytest.raises(SystemExit) as exc:
        slotphase.main([str(tmp_path / "missing.tlog")])
    assert exc.value.code == 2
    assert "missing.tlog: no such file" in capsys.readouterr().err


@pytest.mark.parametrize("seed", range(4))
def test_quiet_answers_exactly_what_the_seven_due_calls_would(seed):
    """BroadcastSchedule.quiet (a step that skips asking, Companion._due_broadcasts) is True
    only where every due() of the step would be False, and leaves the schedule as those calls
    would: steps with jitter, a clock that goes back, announcements, a RADIO_STATUS slowdown,
    a new Setup, slot locking to a heard vehicle 1."""
    import random

    rng = random.Random(seed)
    cfg = replace(CompanionConfig(), slot_sync=True)
    asked, skipped = BroadcastSchedule(2, 3, cfg), BroadcastSchedule(2, 3, cfg)
    t = 1000
    quiet_steps = 0
    for step in range(3000):
        t += rng.choice((10, 10, 10, 9, 11, 20, 0)) if rng.random() > 0.002 else -500
        if rng.random() < 0.1:  # vehicle 1's broadcast, heard at our last step
            for s in (asked, skipped):
                s.heard(1, t - 3 + 1234, t)
        if rng.random() < 0.005:
            for s in (asked, skipped):
                s.announce()
        if rng.random() < 0.01:
            txbuf = rng.choice((10, 60, 95))
            for s in (asked, skipped):
                s.rate.update(txbuf)
        if rng.random() < 0.002:
            new = replace(cfg, broadcast_rate_hz=rng.choice((5.0, 10.0)))
            for s in (asked, skipped):
                s.configure(3, new)
        want = [asked.due(name, t) for name in NAMES]
        if skipped.quiet(t):
            quiet_steps += 1
            got = [False] * len(NAMES)
        else:
            got = [skipped.due(name, t) for name in NAMES]
        assert got == want, (step, t)
        assert skipped._next == asked._next and skipped.tick_ms == asked.tick_ms, (step, t)
    assert quiet_steps > 1000  # most steps have nothing due


@pytest.mark.parametrize("flag", ["0", "-1", "1"])
def test_slotphase_refuses_a_fleet_without_a_follower_as_a_bad_flag(tmp_path, capsys, flag):
    """``--vehicles`` below 2 is a bad flag, exit 2 naming it (0 was read as not given, a
    negative count as a log with nothing to measure, exit 1)."""
    from sim_bridge import slotphase

    tlog = tmp_path / "radio.tlog"
    tlog.write_bytes(b"")
    with pytest.raises(SystemExit) as exc:
        slotphase.main([str(tlog), "--vehicles", flag])
    assert exc.value.code == 2
    assert f"--vehicles {flag} must be at least 2" in capsys.readouterr().err


def test_slotphase_names_a_directory_as_one_not_as_a_missing_file(tmp_path, capsys):
    """A run directory given for its radio.tlog: exit 2 saying it is a directory (it said
    'no such file' of a directory that exists)."""
    from sim_bridge import slotphase

    with pytest.raises(SystemExit) as exc:
        slotphase.main([str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"{tmp_path} is a directory: give the run's radio.tlog in it" in err and "no such file" not in err
