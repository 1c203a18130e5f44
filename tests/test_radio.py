"""Emulated 802.15.4 radio medium: timing against the standard's formulas, loss statistics
within stated confidence bounds, determinism, saturation, range, fragmentation, config."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from sim_bridge import radio_budget
from sim_bridge.radio import (Delivery, RadioConfig, RadioConfigError, RadioError, RadioMedium,
                              airtime_s, fragment_sizes, frames_needed, stationary_loss)
from sim_bridge.radio_budget import channel_budget, max_nodes_at_rate, mavlink2_frame_bytes

Z999 = 3.2905  # two-sided 99.9 % normal quantile
SYM_S = 16e-6


def stream(cfg, n_frames, spacing_s=0.01, size=40, n_nodes=2, seed=0):
    """Node 0 broadcasts n_frames numbered frames on an otherwise idle channel."""
    m = RadioMedium(cfg, list(range(n_nodes)), seed)
    for k in range(n_frames):
        m.send(0, k.to_bytes(4, "little") + bytes(size - 4), k * spacing_s)
    return m, m.poll(n_frames * spacing_s + 1.0)


# ---------------------------------------------------------------- timing formulas

@pytest.mark.parametrize("payload", [1, 40, 100, 116])
def test_airtime_matches_formula(payload):
    cfg = RadioConfig()
    assert airtime_s(payload, cfg) == pytest.approx((6 + 11 + payload) * 8 / 250_000, abs=1e-15)


def test_full_frame_airtime_is_4_256_ms():
    cfg = RadioConfig()
    assert cfg.max_payload_bytes == 116  # 127 - 11
    assert airtime_s(cfg.max_payload_bytes, cfg) == pytest.approx(4.256e-3, abs=1e-12)
    assert cfg.symbol_s == pytest.approx(SYM_S, abs=1e-15)
    with pytest.raises(RadioError, match="117"):
        airtime_s(117, cfg)


def test_frames_needed_and_fragment_sizes():
    cfg = RadioConfig()
    assert [frames_needed(n, cfg) for n in (1, 116, 117, 232, 233, 300)] == [1, 1, 2, 2, 3, 3]
    assert fragment_sizes(300, cfg) == [116, 116, 68]
    with pytest.raises(RadioError, match="payload_bytes=0"):
        frames_needed(0, cfg)


def test_idle_channel_latency_bounds_and_mean_backoff():
    """Alone on the channel a frame waits 0..2^macMinBE-1 backoff periods, uniformly, then
    CCA (8 sym) + turnaround (12 sym) + airtime."""
    cfg = RadioConfig()
    n = 2000
    _, got = stream(cfg, n)
    assert len(got) == n
    t_min = (8 + 12) * SYM_S + airtime_s(40, cfg)
    unit = 20 * SYM_S
    periods = np.array([(d.latency_s - t_min) / unit for d in got])
    assert periods.min() >= -1e-6 and periods.max() <= 7 + 1e-6
    assert np.allclose(periods, np.round(periods), atol=1e-6)  # whole backoff periods
    sd = math.sqrt((8 ** 2 - 1) / 12)  # discrete uniform on 0..7
    assert periods.mean() == pytest.approx(3.5, abs=Z999 * sd / math.sqrt(n))


# ---------------------------------------------------------------- fragmentation

def test_fragmented_message_reassembled_at_every_receiver():
    cfg = RadioConfig()
    m = RadioMedium(cfg, [1, 2, 3], seed=3)
    payload = np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8).tobytes()
    assert m.send(1, payload, 0.0)
    got = m.poll(1.0)
    assert sorted(d.dst for d in got) == [2, 3]
    assert all(d.payload == payload and d.src == 1 for d in got)
    st = m.status(1)
    assert (st.sent, st.frames_sent, st.fragments) == (1, 3, 3)
    # three frames, each with at least CCA + turnaround, and an LIFS between them
    floor = sum(airtime_s(s, cfg) for s in (116, 116, 68)) + 3 * 20 * SYM_S + 2 * 40 * SYM_S
    assert all(d.latency_s >= floor - 1e-12 for d in got)


def test_oversize_refused_when_fragmentation_off():
    cfg = RadioConfig(fragment=False)
    m = RadioMedium(cfg, [1, 2], seed=0)
    assert m.send(1, bytes(117), 0.0) is False
    assert m.send(1, bytes(116), 0.0) is True
    got = m.poll(1.0)
    assert [len(d.payload) for d in got] == [116]
    st = m.status(1)
    assert (st.refused_oversize, st.sent, st.fragments) == (1, 1, 0)


def test_losing_any_fragment_loses_the_message():
    """With per-frame loss p a 3-fragment message arrives with probability (1-p)^3."""
    cfg = RadioConfig(loss=0.3)
    n = 2000
    _, got = stream(cfg, n, spacing_s=0.05, size=300)
    p = 0.7 ** 3
    assert len(got) / n == pytest.approx(p, abs=Z999 * math.sqrt(p * (1 - p) / n))
    assert all(len(d.payload) == 300 for d in got)


# ---------------------------------------------------------------- loss models

def test_independent_loss_rate_within_binomial_bound():
    p, n = 0.2, 20_000
    m, got = stream(RadioConfig(loss=p), n)
    lost = n - len(got)
    assert lost / n == pytest.approx(p, abs=Z999 * math.sqrt(p * (1 - p) / n))
    st = m.status(1)
    assert st.lost_independent == lost and st.lost_burst == 0
    assert st.rxerrors == lost % 65536
    assert st.delivered == len(got)


def test_gilbert_elliott_burst_length_and_loss_ratio():
    p_gb, p_bg, n = 0.05, 0.25, 20_000
    cfg = RadioConfig(burst_p_good_to_bad=p_gb, burst_p_bad_to_good=p_bg,
                      burst_loss_good=0.0, burst_loss_bad=1.0)
    m, got = stream(cfg, n)
    received = np.zeros(n, dtype=bool)
    received[[int.from_bytes(d.payload[:4], "little") for d in got]] = True
    lost = ~received
    # lengths of runs of consecutive losses = sojourns in the bad state, geometric(p_bg)
    edges = np.diff(np.concatenate(([0], lost.astype(int), [0])))
    runs = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    sd = math.sqrt(1 - p_bg) / p_bg
    assert runs.mean() == pytest.approx(1 / p_bg, abs=Z999 * sd / math.sqrt(len(runs)))
    # loss ratio: mean of a two-state Markov chain, variance inflated by (1+lam)/(1-lam)
    pi_bad = stationary_loss(cfg)
    assert pi_bad == pytest.approx(p_gb / (p_gb + p_bg), abs=1e-15)
    lam = 1 - p_gb - p_bg
    sd_mean = math.sqrt(pi_bad * (1 - pi_bad) * (1 + lam) / (1 - lam) / n)
    assert lost.mean() == pytest.approx(pi_bad, abs=Z999 * sd_mean)
    assert m.status(1).lost_burst == lost.sum()


def test_stationary_loss_combines_models():
    cfg = RadioConfig(loss=0.1, burst_p_good_to_bad=0.1, burst_p_bad_to_good=0.3,
                      burst_loss_good=0.02, burst_loss_bad=0.8)
    ge = 0.75 * 0.02 + 0.25 * 0.8
    assert stationary_loss(cfg) == pytest.approx(1 - 0.9 * (1 - ge), abs=1e-15)
    assert stationary_loss(RadioConfig()) == 0.0


# ---------------------------------------------------------------- determinism

def _busy_scenario(seed, poll_every_s=None):
    cfg = RadioConfig(loss=0.1, burst_p_good_to_bad=0.05, burst_p_bad_to_good=0.3)
    m = RadioMedium(cfg, [1, 2, 3, 4], seed)
    sends = np.random.default_rng(123)
    times = np.sort(sends.uniform(0.0, 2.0, 400))
    srcs = sends.integers(1, 5, 400)
    sizes = sends.integers(20, 200, 400)
    out = []
    next_poll = 0.0
    for t, s, n in zip(times, srcs, sizes):
        while poll_every_s and next_poll <= t:
            out += m.poll(next_poll)
            next_poll += poll_every_s
        m.send(int(s), bytes([int(s)]) * int(n), float(t))
    return out + m.poll(3.0)


def test_same_seed_same_deliveries_and_poll_cadence_does_not_matter():
    a = _busy_scenario(7)
    assert len(a) > 100
    assert a == _busy_scenario(7)
    assert a == _busy_scenario(7, poll_every_s=0.013)
    assert a != _busy_scenario(8)
    times = [d.t_delivered_s for d in a]
    assert times == sorted(times)


# ---------------------------------------------------------------- channel access

def test_latency_at_least_access_plus_airtime_under_load():
    cfg = RadioConfig()
    got = _busy_scenario(1)
    for d in got:
        sizes = fragment_sizes(len(d.payload), cfg)
        floor = sum(airtime_s(s, cfg) + 20 * SYM_S for s in sizes)
        assert d.latency_s >= floor - 1e-12


def test_saturation_caps_throughput_and_fills_queues():
    """Three nodes each offer 400 full frames/s (about 5x capacity) for 1 s."""
    cfg = RadioConfig()
    nodes = [0, 1, 2]
    m = RadioMedium(cfg, nodes, seed=5)
    duration = 1.0
    txbuf_min = 100
    for k in range(400):
        for i in nodes:
            m.send(i, bytes([i]) * 116, k / 400 + i * 1e-4)
        txbuf_min = min(txbuf_min, m.status(0).txbuf)
    got = m.poll(duration)
    frames = {(d.src, d.t_sent_s) for d in got}  # distinct frames delivered by t=1 s
    bits_per_s = len(frames) * (6 + 11 + 116) * 8 / duration
    assert bits_per_s <= 250_000
    # tighter: back-to-back frames from different nodes still pay CCA + turnaround each
    assert bits_per_s <= 133 * 8 / (airtime_s(116, cfg) + 20 * SYM_S)
    assert m.on_air_s <= duration + 1e-9
    st = [m.status(i) for i in nodes]
    assert sum(s.dropped_queue_full for s in st) > 0
    assert txbuf_min <= 10


def test_budget_half_load_is_delivered_without_drops():
    """channel_budget < 0.5 (6 nodes, 10 Hz position+attitude, 1 Hz heartbeat): all arrive."""
    cfg = RadioConfig()
    lpn = mavlink2_frame_bytes(28)
    hb = mavlink2_frame_bytes(9)
    sizes = {"pos": lpn, "att": lpn, "hb": hb}
    rates = {"pos": 10.0, "att": 10.0, "hb": 1.0}
    n_nodes = 6
    assert channel_budget(sizes, rates, n_nodes, cfg) < 0.5
    m = RadioMedium(cfg, list(range(n_nodes)), seed=2)
    phase = np.random.default_rng(2).uniform(0, 0.1, n_nodes)
    events = sorted((phase[i] + k * 0.1, i) for i in range(n_nodes) for k in range(30))
    for t, i in events:
        m.send(i, bytes(lpn), t)
        m.send(i, bytes(lpn), t)
        if round((t - phase[i]) / 0.1) % 10 == 0:
            m.send(i, bytes(hb), t)
    got = m.poll(5.0)
    offered = sum(m.status(i).sent for i in range(n_nodes))
    assert len(got) == offered * (n_nodes - 1)
    assert all(m.status(i).dropped_channel_access == 0 for i in range(n_nodes))


@pytest.mark.parametrize("collisions", [False, True])
def test_simultaneous_senders_serialised_or_colliding(collisions):
    """Zero backoff: two nodes CCA at the same instant. Serialised: one sends, the other
    finds the channel busy five times and drops its frame. Collisions: both send, all lost."""
    cfg = RadioConfig(mac_min_be=0, mac_max_be=0, collisions=collisions)
    m = RadioMedium(cfg, [0, 1, 2], seed=0)
    m.send(0, bytes(100), 0.0)
    m.send(1, bytes(100), 0.0)
    got = m.poll(1.0)
    s0, s1, s2 = (m.status(i) for i in range(3))
    if collisions:
        assert got == []
        assert (s0.lost_collision, s1.lost_collision, s2.lost_collision) == (1, 1, 2)
        assert s0.frames_sent == s1.frames_sent == 1
    else:
        assert sorted((d.src, d.dst) for d in got) == [(0, 1), (0, 2)]
        assert s1.dropped_channel_access == 1 and s1.frames_sent == 0
        assert s1.noise == 254  # every CCA of node 1 was busy


# ---------------------------------------------------------------- range

def test_range_limit():
    cfg = RadioConfig(range_m=100.0)
    m = RadioMedium(cfg, [0, 1, 2], seed=0)
    m.set_position(0, (0.0, 0.0, 0.0))
    m.set_position(1, (60.0, 0.0, 0.0))
    m.set_position(2, (0.0, 200.0, 0.0))
    m.send(0, b"hello", 0.0)
    assert [(d.src, d.dst) for d in m.poll(0.1)] == [(0, 1)]
    m.set_position(2, (0.0, 99.0, -10.0), t_s=0.2)  # now 99.5 m from node 0
    m.send(0, b"again", 0.2)
    assert [(d.src, d.dst) for d in m.poll(0.3)] == [(0, 1), (0, 2)]
    assert m.status(2).rxerrors == 0  # an unheard frame is not a receive error
    with pytest.raises(RadioError, match="position of node 1"):
        m.set_position(1, (1.0, 2.0))


# ---------------------------------------------------------------- status

def test_status_fields():
    cfg = RadioConfig(tx_queue_limit_frames=16)
    m = RadioMedium(cfg, [1, 2], seed=0)
    st = m.status(2)
    assert (st.rssi, st.remrssi, st.noise, st.txbuf, st.fixed) == (255, 255, 255, 100, 0)
    for _ in range(4):
        m.send(1, bytes(50), 0.0)
    assert m.status(1).txbuf == 75 and m.status(1).queue_frames == 4
    m.poll(1.0)
    s1, s2 = m.status(1), m.status(2)
    assert (s2.rssi, s1.remrssi, s1.txbuf, s2.delivered) == (254, 254, 100, 4)
    # alone on the channel, node 1's four CCAs all found it idle; node 2 never sensed it
    assert (s1.noise, s1.remnoise) == (0, 255)
    from pymavlink.dialects.v20 import common
    mav = common.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = common.MAVLink_radio_status_message(**s1.mavlink_fields()).pack(mav)
    back, = common.MAVLink(None).parse_buffer(frame)
    assert back.get_type() == "RADIO_STATUS" and {k: getattr(back, k) for k in s1.mavlink_fields()} == {
        "rssi": 255, "remrssi": 254, "txbuf": 100, "noise": 0, "remnoise": 255, "rxerrors": 0, "fixed": 0}


def test_rssi_tracks_loss_over_window():
    p = 0.5
    m, _ = stream(RadioConfig(loss=p, status_window_frames=1000), 4000)
    # 1000-frame window: binomial bound on the ratio, scaled to 0..254, plus rounding
    tol = 254 * Z999 * math.sqrt(p * (1 - p) / 1000) + 1
    assert m.status(1).rssi == pytest.approx(254 * (1 - p), abs=tol)


# ---------------------------------------------------------------- channel budget

def test_channel_budget_hand_computation():
    cfg = RadioConfig()
    access_s = (3.5 * 20 + 8 + 12 + 40) * SYM_S  # mean backoff, CCA, turnaround, LIFS
    lpn = mavlink2_frame_bytes(28)
    hb = mavlink2_frame_bytes(9)
    assert (lpn, hb, mavlink2_frame_bytes(28, signed=True)) == (40, 21, 53)
    sizes = {"LOCAL_POSITION_NED": lpn, "ATTITUDE": lpn, "HEARTBEAT": hb}
    rates = {"LOCAL_POSITION_NED": 10.0, "ATTITUDE": 10.0, "HEARTBEAT": 1.0}
    per_node = 20 * (access_s + (17 + 40) * 8 / 250e3) + (access_s + (17 + 21) * 8 / 250e3)
    assert channel_budget(sizes, rates, 1, cfg) == pytest.approx(per_node, rel=1e-12)
    assert channel_budget(sizes, rates, 7, cfg) == pytest.approx(7 * per_node, rel=1e-12)
    airtime_only = 20 * (57 * 8 / 250e3) + 38 * 8 / 250e3
    assert channel_budget(sizes, rates, 1, cfg, include_access=False) == pytest.approx(
        airtime_only, rel=1e-12)
    n = max_nodes_at_rate(sizes, rates, cfg)
    assert n == 12 and n * per_node <= 1.0 < (n + 1) * per_node
    r10 = radio_budget.max_rate_hz(10, cfg)
    rates10 = {"LOCAL_POSITION_NED": r10, "ATTITUDE": r10, "HEARTBEAT": 1.0}
    assert channel_budget(sizes, rates10, 10, cfg) == pytest.approx(1.0, abs=1e-12)
    # a 300-byte message costs three frames
    three = channel_budget({"big": 300}, {"big": 1.0}, 1, cfg, include_access=False)
    assert three == pytest.approx(sum(airtime_s(s, cfg) for s in (116, 116, 68)), rel=1e-12)
    with pytest.raises(RadioError, match="same messages"):
        channel_budget(sizes, {"HEARTBEAT": 1.0}, 1, cfg)


def test_mavlink_payload_sizes_match_pymavlink():
    from pymavlink.dialects.v20 import common
    by_name = {cls.msgname: cls for cls in common.mavlink_map.values()}
    for name, size in radio_budget.MAVLINK2_PAYLOAD_BYTES.items():
        assert by_name[name].unpacker.size == size, name
    mav = common.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = common.MAVLink_local_position_ned_message(1, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert len(msg.pack(mav)) == mavlink2_frame_bytes(28)


# ---------------------------------------------------------------- configuration and errors

def test_from_dict_refuses_unknown_key_by_name():
    msg = r"radio\.foo is not a radio setting; accepted: .*loss"
    with pytest.raises(RadioConfigError, match=msg):
        RadioConfig.from_dict({"loss": 0.1, "foo": 1})
    assert issubclass(RadioConfigError, ValueError)


@pytest.mark.parametrize("key,value", [
    ("loss", 1.5), ("burst_p_good_to_bad", -0.1), ("burst_loss_bad", float("nan")),
    ("bitrate_bps", 0), ("symbol_rate_hz", -1.0), ("tx_queue_limit_frames", 0),
    ("fragment", "yes"), ("range_m", 0.0), ("mac_max_csma_backoffs", 1.5),
])
def test_from_dict_names_bad_value(key, value):
    with pytest.raises(RadioConfigError, match=rf"radio\.{key}={value!r}"):
        RadioConfig.from_dict({key: value})


def test_from_dict_cross_checks_and_roundtrip():
    with pytest.raises(RadioConfigError, match="mac_min_be=6"):
        RadioConfig.from_dict({"mac_min_be": 6})
    cfg = RadioConfig.from_dict({"loss": 0.1, "range_m": 50, "fragment": False})
    assert cfg == RadioConfig(loss=0.1, range_m=50, fragment=False)


def test_medium_refuses_bad_calls_by_name():
    m = RadioMedium(RadioConfig(), [1, 2], seed=0)
    with pytest.raises(RadioError, match=r"node 9 is not on this medium; nodes: \[1, 2\]"):
        m.send(9, b"x", 0.0)
    m.poll(1.0)
    with pytest.raises(RadioError, match="t_s=0.5 is earlier"):
        m.send(1, b"x", 0.5)
    with pytest.raises(RadioError, match="payload is empty"):
        m.send(1, b"", 1.0)
    with pytest.raises(RadioError, match="distinct"):
        RadioMedium(RadioConfig(), [1, 1], seed=0)
    with pytest.raises(RadioError, match="seed=None"):
        RadioMedium(RadioConfig(), [1, 2], seed=None)


def test_radio_modules_are_pure():
    """The maths layer: stdlib and numpy only (no sockets, no pymavlink) and the project's
    error classes (flightcore.errors, stdlib only); the medium and its channel budget import
    only each other besides."""
    from sim_bridge import radio, radio_budget

    allowed = {"__future__", "collections", "dataclasses", "heapq", "math", "numbers", "typing",
               "numpy", "flightcore"}
    for module in (radio, radio_budget):
        tree = ast.parse(Path(module.__file__).read_text())
        mods = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
                for a in n.names}
        mods |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and not n.level}
        local = {n.module or a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level
                 for a in n.names}
        assert mods <= allowed, (module.__name__, mods - allowed)
        ours = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and not n.level
                and n.module.startswith("flightcore")}
        # the error classes and the setting-table helpers (both stdlib only)
        assert ours <= {"flightcore.errors", "flightcore.config"}, (module.__name__, ours)
        assert local <= {"radio", "radio_budget"}, (module.__name__, local)


def test_delivery_is_frozen():
    d = Delivery(1, 2, b"x", 0.0, 0.001)
    assert d.latency_s == pytest.approx(0.001, abs=1e-15)
    with pytest.raises(AttributeError):
        d.dst = 3


def test_the_budget_module_imports_on_its_own():
    """sim_bridge.radio_budget imports the medium, never the other way round."""
    import subprocess
    import sys

    code = ("import sys\n"
            "from sim_bridge import radio\n"
            "assert 'sim_bridge.radio_budget' not in sys.modules\n"
            "from sim_bridge.radio_budget import max_rate_hz\n"
            "print(round(max_rate_hz(10), 1))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "12.4"
