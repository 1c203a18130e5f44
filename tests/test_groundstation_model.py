"""The console's pure parts: FleetModel, link quality, commands, formation plans, yaw
profiles and metrics. No UI, no network."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from groundstation import commands
from groundstation.experiment import analysis, profile
from groundstation.fleet import FleetModel
from groundstation.formation import FormationContext, FormationSettings, check, plan
from groundstation.linkstats import StreamStats
from groundstation.source import stamp
from groundstation.synthetic import SyntheticFleet, write_tlog
from mavio.tlog import TlogWriter


def test_ned_is_converted_to_the_paper_frame_and_roles_follow_the_leader():
    m = FleetModel(leader_sysid=2)
    m.ingest(stamp(mav.MAVLink_local_position_ned_message(1500, 1.0, -2.0, -3.5, 0.1, 0.2, -0.3), 1), 10.0)
    m.ingest(stamp(mav.MAVLink_local_position_ned_message(1500, 0.0, 0.0, -1.0, 0, 0, 0), 2), 10.0)
    m.ingest(stamp(mav.MAVLink_attitude_message(1500, 0.3, 0.4, 1.2, 0, 0, 0), 1), 10.0)
    m.ingest(stamp(mav.MAVLink_position_target_local_ned_message(
        1500, 1, 2552, 4.0, 5.0, -1.5, 0, 0, 0, 0, 0, 0, 0.7, 0), 1), 10.0)
    v = m.vehicles[1]
    assert v.position == pytest.approx((1.0, -2.0, 3.5))  # altitude up
    assert v.velocity == pytest.approx((0.1, 0.2, 0.3))
    assert v.target == pytest.approx((4.0, 5.0, 1.5, 0.7))
    assert v.heading == pytest.approx(1.2)
    assert v.tilt == pytest.approx(math.acos(math.cos(0.3) * math.cos(0.4)), abs=1e-6)
    assert (v.role, m.vehicles[2].role) == ("follower", "leader")
    m.ingest(stamp(mav.MAVLink_param_value_message(b"LEADER_SYSID", 1.0, 9, 25, 24), 2), 11.0)
    assert (m.vehicles[1].role, m.vehicles[2].role) == ("leader", "follower")


def test_heartbeat_mode_armed_failsafe_and_age():
    m = FleetModel()
    hb = mav.MAVLink_heartbeat_message(2, 0, mav.MAV_MODE_FLAG_SAFETY_ARMED, 2, mav.MAV_STATE_ACTIVE, 3)
    m.ingest(stamp(hb, 1), 100.0)
    v = m.vehicles[1]
    assert (v.armed, v.mode, v.failsafe) == (True, "FLYING", False)
    m.ingest(stamp(mav.MAVLink_heartbeat_message(2, 0, 0, 3, mav.MAV_STATE_EMERGENCY, 3), 1), 101.0)
    assert (v.armed, v.mode, v.failsafe) == (False, "LANDING", True)
    assert m.age_s(1, 103.5) == pytest.approx(2.5) and m.is_stale(1, 103.5) and not m.is_stale(1, 102.9)
    assert any("FAILSAFE (EMERGENCY)" in e.text for e in m.events)


@pytest.mark.parametrize("base_mode, state, cell", [
    (mav.MAV_MODE_FLAG_SAFETY_ARMED, 2, "ARMED/FLYING"), (mav.MAV_MODE_FLAG_SAFETY_ARMED, 1, "ARMED/ARMED"),
    (0, 0, "DISARMED"), (mav.MAV_MODE_FLAG_SAFETY_ARMED, 3, "LANDING"),  # "safe/DISARMED", "ARMED/LANDING": 13
    (0, 3, "safe/LANDING"), (mav.MAV_MODE_FLAG_SAFETY_ARMED, 0, "ARMED/DISARM")])  # a flag the state contradicts
def test_the_fleet_tables_mode_cell_fits_its_column(base_mode, state, cell):
    from groundstation.widgets.fleet_table import COLUMN_WIDTHS, COLUMNS, row_cells

    m = FleetModel()
    m.ingest(stamp(mav.MAVLink_heartbeat_message(2, 0, base_mode, state, mav.MAV_STATE_ACTIVE, 3), 1), 100.0)
    text = row_cells(m, m.vehicles[1], 100.0, 2.0)[[k for k, _ in COLUMNS].index("mode")].plain
    assert text[:COLUMN_WIDTHS["mode"]] == cell  # what the column shows


@pytest.mark.parametrize("bad_s", [1.6e7 * 86_400, 1.0])  # a stamp's byte flipped: year ~45 000, or 1970
@pytest.mark.parametrize("bad_at", [0, 20, 49])  # the first record, one in the middle, the last
def test_replay_plays_past_a_corrupted_record_stamp(tmp_path, bad_s, bad_at):
    from groundstation.source import ReplaySource

    path = tmp_path / "flipped.tlog"
    w = TlogWriter(path)
    for i in range(50):
        hb = stamp(mav.MAVLink_heartbeat_message(2, 0, 0, 0, mav.MAV_STATE_ACTIVE, 3), 1, seq=i)
        w.write(hb.get_msgbuf(), bad_s if i == bad_at else 1000.0 + 0.1 * i)
    w.close()
    wall = [0.0]
    src = ReplaySource(path, speed=1.0, wall=lambda: wall[0])
    times = [t for t, _ in src.records]
    assert len(times) == 50 and times == sorted(times)
    good = [1000.0 + 0.1 * i for i in range(50) if i != bad_at]
    assert good[0] - 1e-6 <= src.t_start and src.t_end <= good[-1] + 1e-6, (src.t_start, src.t_end)
    if 0 < bad_at < 49:
        # between its neighbours (the one before it may have taken the stamp before that)
        assert 1000.0 + 0.1 * (bad_at - 2) - 1e-6 <= times[bad_at] <= 1000.0 + 0.1 * (bad_at + 1) + 1e-6
    kept = [i for i in range(50) if i not in (bad_at - 1, bad_at)]  # the one before may take an earlier stamp
    assert [times[i] for i in kept] == pytest.approx([1000.0 + 0.1 * i for i in kept], abs=1e-6)
    wall[0] = 10.0  # 10 s of replay at x1: the whole 4.9 s log
    assert len(src.recv(0.0).items) == 50 and src.finished


def test_the_status_line_says_when_frames_are_not_signed_with_the_consoles_key():
    """--connect with a --key that is not the run's: every frame dropped, no vehicle, and it said nothing."""
    from types import SimpleNamespace

    from groundstation.app import make_app
    from groundstation.source import MemorySource
    from groundstation.widgets.status_bar import SourceState, status_text
    from mavio.signing import SigningCounters

    src = MemorySource()
    src.link = SimpleNamespace(signer=SimpleNamespace(counters=SigningCounters(
        accepted=4, unsigned=2, bad_signature=795, replay=7)))  # a replayed frame is no key mismatch
    state = make_app(src).source_state()
    assert state.sig_dropped == 797
    assert "797 frames dropped: not signed with the console's key" in status_text(FleetModel(), state).plain
    assert "dropped" not in status_text(FleetModel(), SourceState("udpin:127.0.0.1:14550")).plain
    # a normal signed run: the hub's first RADIO_STATUS, before the console knows its modem, is no alarm
    src.link = SimpleNamespace(signer=SimpleNamespace(counters=SigningCounters(
        accepted=2000, unsigned=1, unsigned_not_modem=1)))
    assert make_app(src).source_state().sig_dropped == 0


@pytest.mark.parametrize("seqs, lost", [([0, 1, 2, 3], 0), ([0, 2, 3], 1), ([250, 255, 0, 4], 7),
                                        ([10, 9, 11], 0)])
def test_sequence_gaps_count_lost_frames_across_the_wrap(seqs, lost):
    s = StreamStats()
    for q in seqs:
        s.on_frame(q)
    assert s.lost == lost
    assert s.quality == pytest.approx(len(seqs) / (len(seqs) + lost))


def test_link_quality_of_a_vehicle_from_its_stream():
    m = FleetModel()
    for k, seq in enumerate([0, 1, 2, 5, 6, 7, 8, 9]):  # 2 lost of 10
        m.ingest(stamp(mav.MAVLink_attitude_message(k, 0, 0, 0, 0, 0, 0), 3, seq=seq), float(k))
    assert m.link_quality(3) == pytest.approx(0.8)
    assert m.link_quality(4) is None


def test_statustext_chunks_are_reassembled_and_mark_refusals():
    m = FleetModel()
    m.expect_param(2, "TOPO_KIND", 2.0, 0.0)
    text = "TOPO_KIND refused: complete topology of 6 vehicles with unit consensus gain 1 is unstable"
    parts = [text[k:k + 50] for k in range(0, len(text), 50)]
    for k, p in enumerate(parts):
        m.ingest(stamp(mav.MAVLink_statustext_message(4, p.encode(), 7, k), 2), 1.0)
    assert [e.text for e in m.events if e.kind == "status"] == [text]
    m.ingest(stamp(mav.MAVLink_param_value_message(b"TOPO_KIND", 1.0, 9, 25, 4), 2), 1.1)
    req = m.params[(2, "TOPO_KIND")]
    assert req.status == "refused" and req.reason == text and req.echo == 1.0


def test_param_echo_accepts_float32_rounding():
    m = FleetModel()
    m.expect_param(1, "FORM_SPACING", 1.2, 0.0)
    m.ingest(stamp(mav.MAVLink_param_value_message(b"FORM_SPACING", 1.2, 9, 25, 2), 1), 0.5)
    assert m.params[(1, "FORM_SPACING")].status == "accepted"


def _cfg(m, sysid, t_ms, version, h, t_s=None):
    """A CFG_VER + CFG_ID pair from ``sysid`` (docs/protocol.md, Fleet configuration)."""
    t_s = t_ms / 1000.0 if t_s is None else t_s
    m.ingest(stamp(mav.MAVLink_named_value_int_message(t_ms, b"CFG_VER", version), sysid), t_s)
    m.ingest(stamp(mav.MAVLink_named_value_int_message(t_ms, b"CFG_ID", h), sysid), t_s)


def test_configuration_ids_pair_and_the_odd_vehicle_is_marked_at_once():
    m = FleetModel()
    for t in (0, 1000):
        for s in (1, 2):
            _cfg(m, s, t, 0, 111)
    m.ingest(stamp(mav.MAVLink_named_value_int_message(1000, b"CFG_VER", 5), 3), 1.0)
    m.ingest(stamp(mav.MAVLink_named_value_int_message(900, b"CFG_ID", 999), 3), 1.0)  # not its pair: ignored
    assert m.vehicles[3].config is None and not m.config_split
    _cfg(m, 3, 1100, 0, 222)  # a restarted companion with other settings: no change of ours explains it
    assert m.vehicles[3].odd and not m.vehicles[1].odd and m.config_majority == 111
    assert m.vehicles[3].config_text == "v0 #000000de"
    ev = [e.text for e in m.events if e.kind == "config"]
    assert ev == ["fleet configuration split: 1, 2 v0 #0000006f; 3 v0 #000000de"]
    _cfg(m, 3, 2100, 0, 111)
    assert not m.vehicles[3].odd and not m.config_split
    assert [e.text for e in m.events if e.kind == "config"][-1] == "fleet configuration agreed: v0 #0000006f"


def test_a_change_overheard_is_not_a_split_while_it_is_applied_and_confirms_the_request():
    m = FleetModel()
    for s in (1, 2, 3):
        m.ingest(stamp(mav.MAVLink_param_value_message(b"FORM_RADIUS", 1.0, 9, 25, 1), s), 0.0)
        _cfg(m, s, 0, 0, 111)
        m.expect_param(s, "FORM_RADIUS", 2.0, 0.0, fleet=True)
    hi, lo = 0x1234 >> 0, 0x5678
    new = (hi << 16) | lo
    m.ingest(stamp(mav.MAVLink_command_long_message(0, 0, 31011, 0, 1.0, 2.0, 1.0, float(hi), float(lo),
                                                    0.0, 3000.0), 1), 1.0)  # vehicle 1 commits it
    assert any(e.text == "vehicle 1 commits v1 #12345678 (FORM_RADIUS=2) at t=3.00 s" for e in m.events)
    _cfg(m, 1, 3000, 1, new)
    _cfg(m, 2, 3000, 1, new)
    assert not m.config_split  # vehicle 3's id of t = 3 s is on its way
    m.ingest(stamp(mav.MAVLink_param_value_message(b"FORM_RADIUS", 1.0, 9, 25, 1), 3), 3.0)  # the old value
    assert m.params[(3, "FORM_RADIUS")].status == "pending"  # a fleet-wide request waits for the change
    _cfg(m, 3, 3000, 1, new)
    assert all(m.params[(s, "FORM_RADIUS")].status == "accepted" for s in (1, 2, 3))  # by their ids
    assert not any(e.kind == "config" and "split" in e.text for e in m.events)
    _cfg(m, 1, 6000, 1, new)
    _cfg(m, 2, 6000, 1, new)
    _cfg(m, 3, 6000, 0, 111)  # back to the old one, long after: odd
    assert m.vehicles[3].odd


def test_a_fleet_wide_refusal_marks_every_vehicle_and_a_silence_asks_for_a_retry():
    m = FleetModel()
    for s in (1, 2, 3):
        m.expect_param(s, "FORM_RADIUS", 2.0, 0.0, fleet=True)
    m.ingest(stamp(mav.MAVLink_statustext_message(
        4, b"FORM_RADIUS refused: 3 did not acknowledge in 2 s", 0, 0), 1), 1.0)
    assert [m.params[(s, "FORM_RADIUS")].status for s in (1, 2, 3)] == ["pending"] * 3
    assert all(m.params[(s, "FORM_RADIUS")].retry for s in (1, 2, 3))
    m.ingest(stamp(mav.MAVLink_statustext_message(4, b"FORM_RADIUS refused: out of range", 0, 0), 1), 2.0)
    assert [m.params[(s, "FORM_RADIUS")].status for s in (1, 2, 3)] == ["refused"] * 3


def test_coordination_and_cm_error_from_targets():
    m = FleetModel()
    fleet = SyntheticFleet(3, wobble_m=0.0, cm=(2.0, 1.0))
    for msg in fleet.messages_at(0.0, full=True):
        m.ingest(msg, 0.0)
    coord, cm = m.errors()
    assert coord == pytest.approx(0.0, abs=1e-6) and cm == pytest.approx(0.0, abs=1e-6)
    m.vehicles[1].position = (m.vehicles[1].position[0] + 0.3, m.vehicles[1].position[1], 1.0)
    coord, cm = m.errors()
    assert cm == pytest.approx(0.1, abs=1e-6)
    # RMS over the 3 pairs of the relative error: 0.3 m in the two pairs with vehicle 1, 0 in (2, 3)
    assert coord == pytest.approx(math.sqrt((0.3 ** 2 + 0.3 ** 2 + 0.0) / 3), abs=1e-6)
    assert m.cm_reference() == pytest.approx((2.0, 1.0), abs=1e-6)


def test_series_are_sampled_on_the_simulated_clock():
    m = FleetModel(sample_period_s=0.5)
    fleet = SyntheticFleet(2)
    for k in range(31):
        for msg in fleet.messages_at(k / 10):
            m.ingest(msg, 1000.0 + k)
    assert list(m.series.t) == pytest.approx([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0])
    assert set(m.series.heading) == {1, 2}


def test_commands_convert_paper_to_ned_and_mask_what_they_do_not_set():
    wp = commands.cm_waypoint(1, 3.0, -2.0, 1.5, t_ms=1234)
    assert (wp.x, wp.y, wp.z, wp.time_boot_ms) == (3.0, -2.0, -1.5, 1234)
    assert wp.type_mask & commands.MASK_YAW and not wp.type_mask & (commands.MASK_X | commands.MASK_Z)
    keep_alt = commands.cm_waypoint(1, 3.0, -2.0, None)
    assert keep_alt.type_mask & commands.MASK_Z
    hd = commands.heading(1, 4.0)
    assert hd.yaw == pytest.approx(4.0 - 2 * math.pi) and commands.is_heading_command(hd)
    assert hd.type_mask == 2559 and not commands.is_heading_command(wp)
    assert commands.manual_control(1, 2.0).r == 1000 and commands.manual_control(1, -0.25).r == -250
    arm = commands.arm(3)
    assert (arm.command, arm.param1, arm.target_system, arm.target_component) == (400, 1.0, 3, 191)
    assert commands.takeoff(2, 1.5).param7 == 1.5 and commands.land(2).command == 21


def test_formation_plan_refuses_unstable_and_orders_a_safe_change():
    ctx = FormationContext("paper-cyclic", (), 6)
    cur = FormationSettings("polygon", 1.0, 1.0, "cyclic", False, 1.0)
    bad = plan(ctx, cur, FormationSettings("polygon", 1.0, 1.0, "complete", False, 1.0))
    assert not bad.ok and bad.sets == () and "unstable topology" in bad.verdict.text
    good = plan(ctx, cur, FormationSettings("polygon", 1.5, 1.0, "complete", True, 1.0))
    assert good.ok
    names = [k for k, _ in good.sets]
    assert set(names) == {"FORM_RADIUS", "TOPO_NORM", "TOPO_KIND"}
    assert names.index("TOPO_NORM") < names.index("TOPO_KIND"), "complete before normalising is unstable"
    assert not check(FormationContext("paper-cyclic"), FormationSettings(shape="triangle", radius_m=0.1)).ok


def test_settings_round_trip_through_param_values():
    s = FormationSettings("v", 2.0, 1.5, "star", True, 0.7)
    back = FormationSettings()
    for k, v in s.param_values().items():
        back = back.with_param(k, v)
    assert back == s


def test_step_profile_and_holds():
    p = profile.steps(100.0)
    assert p.times == (0.0, 20.0, 40.0, 60.0, 80.0) and p.values == (0.5, -0.5, 0.5, -0.5, 0.5)
    assert p.value_at(-1) is None and p.value_at(39.9) == -0.5
    assert p.holds(100.0)[-1] == (80.0, 100.0, 0.5)


def test_csv_profile_errors_name_the_file(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("t,yaw_ref\n0,0.1\n10,0.3\n")
    assert profile.from_csv(f).values == (0.1, 0.3)
    f.write_text("time,yaw\n0,1\n")
    with pytest.raises(profile.ProfileError, match="p.csv"):
        profile.from_csv(f)
    with pytest.raises(profile.ProfileError, match="nope.csv"):
        profile.from_csv(tmp_path / "nope.csv")
    f.write_text("t,yaw_ref\n0,0.3\n10,-0.3\n5,0.1\n")  # was flown sorted: 0.3, 0.1 at 5 s, -0.3 at 10 s
    with pytest.raises(profile.ProfileError, match=r"p.csv' line 4: t 5 s is before the line above's 10 s"):
        profile.from_csv(f)
    f.write_text("t,yaw_ref\n0,0.3\n10,nan\n")
    with pytest.raises(profile.ProfileError, match=r"p.csv' line 3: t '10', yaw_ref 'nan' must be finite"):
        profile.from_csv(f)


def test_profile_from_a_console_tlog_integrates_the_yaw_stick(tmp_path):
    """Absolute headings take their stamped sim time; stick messages are integrated."""
    path = tmp_path / "console.tlog"
    w = TlogWriter(path)
    gcs = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    lead = mav.MAVLink(None, srcSystem=1, srcComponent=191)
    t_wall = 1000.0
    for k in range(0, 61):  # 6 s of leader broadcasts at 10 Hz, sim time 10.0 .. 16.0 s
        t = 10.0 + k / 10
        w.write(mav.MAVLink_attitude_message(int(t * 1000), 0, 0, 0.2, 0, 0, 0).pack(lead), t_wall + k / 10)
        if k == 5:
            w.write(commands.heading(1, 0.3, int(t * 1000)).pack(gcs), t_wall + k / 10)
        if 20 <= k <= 30:  # full right stick for 1 s (11 frames at 10 Hz)
            w.write(commands.manual_control(1, 1.0).pack(gcs), t_wall + k / 10 + 0.01)
    w.close()
    p = profile.from_tlog(path)
    assert p.times[0] == pytest.approx(10.5) and p.values[0] == pytest.approx(0.3)
    assert p.values[-1] == pytest.approx(0.3 + 1.0 * 0.5, abs=1e-6)  # 1 s at 0.5 rad/s
    assert p.times[-1] == pytest.approx(13.01, abs=1e-6)


def test_profile_from_tlog_without_commands_is_an_error(tmp_path):
    path = tmp_path / "empty.tlog"
    write_tlog(path, SyntheticFleet(2), 1.0)
    with pytest.raises(profile.ProfileError, match="no heading command"):
        profile.from_tlog(path)


def test_lag_by_cross_correlation_finds_a_known_delay():
    t = np.arange(0, 60, 0.1)
    a = np.sign(np.sin(2 * np.pi * t / 20)) * 0.5
    b = np.interp(t - 1.3, t, a, left=a[0])
    assert analysis.xcorr_lag(t, a, b) == pytest.approx(1.3, abs=0.06)


def test_lag_of_a_two_pole_response_does_not_shrink_with_the_record():
    """The heading loops are critically damped, (s + 1)^2: a 30 s record of the experiment's
    20 s holds (one and a half of them) reads the lag of a 100 s one. The plain correlation
    sum read 1.18 s against 1.68 s here (0.58 s against 1.76 s on the experiment)."""
    dt, h = 0.1, 0.001
    t = np.arange(0, 100, dt)
    a = np.where((t // 20) % 2 == 0, 0.5, -0.5)
    b = np.zeros_like(a)
    m = y = 0.0
    for i in range(1, t.size):  # two first-order lags of 1 s, the input held over each sample
        for _ in range(int(round(dt / h))):
            m += h * (a[i - 1] - m)
            y += h * (m - y)
        b[i] = y
    long = analysis.xcorr_lag(t, a, b)
    short = analysis.xcorr_lag(t[t < 30], a[t < 30], b[t < 30])
    assert 1.6 < long < 2.1, long
    assert short == pytest.approx(long, abs=0.1), (short, long)


def test_lag_of_a_short_record_is_not_its_length():
    """Over a few seconds the last lags share a handful of samples, whose correlation is +-1:
    a 4 s record of noisy sines delayed 0.5 s read 3.85 s."""
    t = np.arange(0, 4, 0.05)
    for seed in range(5):
        rng = np.random.default_rng(seed)
        a = np.sin(2 * np.pi * t / 2.0) + 0.05 * rng.standard_normal(t.size)
        b = np.sin(2 * np.pi * (t - 0.5) / 2.0) + 0.05 * rng.standard_normal(t.size)
        assert analysis.xcorr_lag(t, a, b) == pytest.approx(0.5, abs=0.1), seed


def test_analysis_checks_every_hold_end():
    t = np.arange(0, 40, 0.1)
    ref = np.where(t < 20, 0.5, -0.5)
    leader = ref + 0.005
    follower = leader - np.where(t < 20, 0.0, 0.05)
    m = analysis.analyse(t, ref, leader, follower, [(0, 20, 0.5), (20, 40, -0.5)])
    assert [h["ok"] for h in m["holds"]] == [True, False] and not m["pass"]
    assert m["holds"][1]["follower_error_rad"] == pytest.approx(-0.05)


def test_drop_counters_from_named_value_int_reach_the_model():
    """The companion's NAMED_VALUE_INT drop counters (docs/protocol.md) are shown per vehicle."""
    from pymavlink.dialects.v20 import common as mav2

    from groundstation.fleet import FleetModel

    m = FleetModel()
    enc = mav2.MAVLink(None, srcSystem=2, srcComponent=191)

    def nvi(name, value, t):
        msg = enc.named_value_int_encode(0, name.encode(), value)
        msg.pack(enc)
        frame = mav2.MAVLink(None).parse_char(msg.get_msgbuf())
        m.ingest(frame, t)

    nvi("SIG_DROP", 0, 1.0)
    nvi("BAD_FRM", 3, 1.0)
    assert m.vehicles[2].drops == 3
    nvi("SIG_DROP", 5, 2.0)
    assert m.vehicles[2].drops == 8
    assert any("SIG_DROP = 5" in e.text for e in m.events)


def test_headings_are_paired_by_simulated_time_never_with_a_later_heading_alone():
    leader = {0: 0.0, 100: 0.10, 200: 0.20, 300: 0.30, 400: 0.40}
    # slotted follower (50 ms after the leader), its 250 ms broadcast lost, nothing after 350 ms
    follower = {50: 1.0, 150: 2.0, 350: 3.0}
    rows = analysis.pair_headings(leader, follower)
    assert [r[0] for r in rows] == [0.0, 0.1, 0.2, 0.3, 0.4]
    assert [r[1] for r in rows] == [0.0, 0.10, 0.20, 0.30, 0.40]
    t, yl, yf, filled = zip(*rows)
    assert math.isnan(yf[0])  # nothing at or before t = 0: no heading, not the one of 50 ms
    assert yf[1] == pytest.approx(1.5, abs=1e-12)  # halfway between 50 and 150 ms
    assert yf[2] == pytest.approx(2.0 + 1.0 * 50 / 200, abs=1e-12)  # across the lost frame
    assert yf[3] == pytest.approx(2.0 + 1.0 * 150 / 200, abs=1e-12)
    assert yf[4] == 3.0  # after the last broadcast: held, never extrapolated
    assert filled == ("missing",) + ("follower",) * 4  # the nan row is no interpolation
    # broadcasts at the same instants need no filling; the interpolation takes the short way round
    same = analysis.pair_headings({0: 0.1, 100: 0.2}, {0: -0.1, 100: -0.2})
    assert same == [(0.0, 0.1, -0.1, "none"), (0.1, 0.2, -0.2, "none")]
    wrap = analysis.pair_headings({50: 0.0}, {0: math.pi - 0.1, 100: -math.pi + 0.1})
    assert abs(abs(wrap[0][2]) - math.pi) < 1e-9
    # the order in which the broadcasts arrived does not matter
    shuffled = dict(reversed(list(follower.items())))
    assert analysis.pair_headings(dict(reversed(list(leader.items()))), shuffled)[1:] == rows[1:]


# ------------------------------------------------------------------ duplicate sysids

class _Sender:
    """One node sending as (sysid, 191) with its own sequence numbers and clock."""

    def __init__(self, sysid, seq0=0, clock_ms=0, mode=2):
        self.sysid, self.seq, self.clock_ms, self.mode = sysid, seq0, clock_ms, mode

    def frames(self, x):
        out = []
        for m in (mav.MAVLink_attitude_message(self.clock_ms, 0, 0, 0.1, 0, 0, 0),
                  mav.MAVLink_local_position_ned_message(self.clock_ms, x, 0.0, -1.0, 0, 0, 0)):
            out.append(stamp(m, self.sysid, seq=self.seq))
            self.seq += 1
        self.clock_ms += 100
        return out

    def heartbeat(self):
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED
        m = stamp(mav.MAVLink_heartbeat_message(2, 0, base, self.mode, mav.MAV_STATE_ACTIVE, 3), self.sysid,
                  seq=self.seq)
        self.seq += 1
        return m


def test_two_sources_with_one_sysid_are_detected_and_named_one_source_restarting_is_not():
    m = FleetModel()
    a, b = _Sender(2, seq0=10, clock_ms=50_000), _Sender(2, seq0=200, clock_ms=3_000, mode=1)
    other = _Sender(1)
    t = 100.0
    for k in range(20):  # vehicle 2 alone, then restarted (seq and clock from 0): one source
        for f in a.frames(1.0) + other.frames(0.0):
            m.ingest(f, t)
        t += 0.1
    a.seq, a.clock_ms = 0, 0
    for k in range(40):
        for f in a.frames(1.0) + other.frames(0.0):
            m.ingest(f, t)
        t += 0.1
    assert m.vehicles[2].duplicate is None and not any(e.kind == "duplicate" for e in m.events)
    m.ingest(a.heartbeat(), t)
    for k in range(6):  # a second node claims sysid 2: the frames interleave
        for f in b.frames(-4.0) + a.frames(1.0) + other.frames(0.0):
            m.ingest(f, t)
        t += 0.1
    m.ingest(b.heartbeat(), t)
    v = m.vehicles[2]
    assert v.duplicate is not None and m.vehicles[1].duplicate is None
    dup = [e for e in m.events if e.kind == "duplicate"]
    assert len(dup) == 1 and dup[0].severity == mav.MAV_SEVERITY_ERROR and dup[0].sysid == 2
    assert dup[0].text.startswith("vehicle 2: DUPLICATE SYSID, two sources send as 2/191: source A (seq ")
    assert "time_boot_ms 4.500 s, ARMED/FLYING ACTIVE" in v.duplicate  # a, restarted at 0 and 45 steps on
    assert "source B (seq 2" in v.duplicate and "time_boot_ms 3.500 s" in v.duplicate
    assert "time_boot_ms went back" in v.duplicate
    for k in range(60):  # the second node goes away: one source again after 3 s (and the clock window)
        for f in a.frames(1.0) + other.frames(0.0):
            m.ingest(f, t)
        t += 0.2
    assert m.vehicles[2].duplicate is None
    assert [e.text for e in m.events if e.kind == "duplicate"][-1] == "vehicle 2: one source again on 2/191"


def test_two_sources_with_nearly_the_same_sequence_numbers_are_told_by_their_content():
    """Two companions started together number their frames alike: the same seq with other
    bytes gives them away."""
    m = FleetModel()
    a, b = _Sender(3, seq0=5, clock_ms=1_000), _Sender(3, seq0=5, clock_ms=1_000)
    t = 10.0
    for k in range(5):
        for fa, fb in zip(a.frames(1.0), b.frames(2.0)):
            m.ingest(fa, t)
            m.ingest(fb, t)
        t += 0.1
    assert m.vehicles[3].duplicate is not None and "reused with other content" in m.vehicles[3].duplicate


def test_lossy_link_and_repeated_frames_of_one_source_are_not_a_duplicate():
    import random

    rng = random.Random(4)
    m = FleetModel()
    a = _Sender(2)
    t = 0.0
    for k in range(3000):
        for f in a.frames(1.0):
            if rng.random() < 0.4:
                continue  # 40 % loss
            m.ingest(f, t)
            if rng.random() < 0.05:
                m.ingest(f, t)  # the same frame twice (a radio retry)
        if k % 500 == 250:  # a 2 s outage
            a.seq += 50
            a.clock_ms += 2000
        t += 0.1
    assert m.vehicles[2].duplicate is None and not any(e.kind == "duplicate" for e in m.events)


def test_the_status_line_says_when_a_live_link_has_heard_nothing():
    """--connect on an address or port the bridge does not send to (another machine's
    --gcs-url, a firewall): after 5 s with no frame at all the status line says what to check;
    a key mismatch keeps its own message, and the first frame ends it."""
    from types import SimpleNamespace

    from groundstation.app import make_app
    from groundstation.source import LinkSource
    from groundstation.widgets.status_bar import SourceState, status_text

    now = [100.0]
    link = SimpleNamespace(url="udpin:0.0.0.0:14550", signer=None)
    app = make_app(LinkSource(link, clock=lambda: now[0]))
    assert app.source_state().silent_s == 0.0
    assert "nothing heard" not in status_text(app.model, app.source_state()).plain
    now[0] += 6.0
    line = status_text(app.model, app.source_state()).plain
    assert "nothing heard on udpin:0.0.0.0:14550 for 6 s: does the bridge's --gcs-url send to this machine" in line
    keyed = SourceState("udpin:0.0.0.0:14550", sig_dropped=12, silent_s=6.0)
    assert "nothing heard" not in status_text(app.model, keyed).plain  # the key message says it
    app.model.messages = 1
    assert app.source_state().silent_s is None
    # --sitl: the console's own stack is given its start-up time, and its logs are what to check
    sitl = make_app(LinkSource(link, clock=lambda: now[0]), nothing_heard=(30.0, "the SITL stack sends nothing"))
    now[0] += 29.0
    assert "nothing heard" not in status_text(sitl.model, sitl.source_state()).plain
    now[0] += 1.0
    assert "for 30 s: the SITL stack sends nothing" in status_text(sitl.model, sitl.source_state()).plain
