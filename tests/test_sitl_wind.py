"""Wind in the SITL: ``sim-bridge up`` flies the scenario's ``[wind]`` (the bridge's FleetSim
draws the same gusts as the batch engine), the bridge reports the wind it applies as
WIND_COV from each vehicle's simulated flight controller to the ground station (not on the
air, signed, in radio.tlog), and the console's fleet view shows it."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from flightcore import scenario
from groundstation.app import make_app
from groundstation.fleet import FleetModel
from groundstation.widgets import FleetTable
from mavio.link import mavlink2
from mavio.signing import Signer
from sim_bridge import batch
from sim_bridge.fleet import FleetSim
from sim_bridge.radio import RadioConfig
from sim_bridge.serve import open_radio_hub
from sim_bridge.udp import pick_port_block

from gcs_support import loaded_source, run_async, settle
from test_sitl_hub import HOST

WIND = ["dynamics.model=si", "wind.mean_mps=[2.0,0.0,0.0]", "wind.gust_std_mps=1.0"]


def _wind_cov(sysid, t_s, n, e, d, std=1.0):
    enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=mav.MAV_COMP_ID_AUTOPILOT1)
    msg = enc.wind_cov_encode(int(t_s * 1e6), n, e, d, std, std, 1.0, 0.0, 0.0)
    msg.pack(enc)
    return msg


def test_fleetsim_draws_the_batch_gusts_and_starts_at_the_mean():
    """Without noise the bridge's physics draws the same gust sequence from its seed as the
    batch engine's run of that seed: one (N, 3) normal draw per control period."""
    m = scenario.load("paper-cyclic", WIND).resolve()
    f = FleetSim(m, seed=0)
    assert f.have_wind and np.array_equal(f.wind, np.tile([2.0, 0.0, 0.0], (3, 1)))
    g = np.random.default_rng(0)
    w = m.scenario.wind
    a = math.exp(-f.tick_s / w.gust_tau_s)
    b = w.gust_std_mps * math.sqrt(1 - a * a)
    gust = np.zeros((3, 3))
    for _ in range(5):
        f.advance(np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)))
        gust = a * gust + b * g.normal(size=(3, 3))
    np.testing.assert_allclose(f.wind, np.array(w.mean_mps) + gust, rtol=0, atol=1e-15)
    assert not FleetSim(scenario.load("paper-cyclic").resolve()).have_wind  # the paper model: no drag


def test_hub_sends_signed_wind_cov_to_the_ground_station_only(tmp_path):
    base = pick_port_block(HOST, 24000 + (os.getpid() % 200) * 40, range(0, 4))
    import socket

    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind((HOST, base))
    node = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    key = os.urandom(32)
    hub = open_radio_hub([1, 2], HOST, base, f"udpout:{HOST}:{base}", RadioConfig(), 0, tmp_path / "r.tlog", key=key)
    try:
        node.sendto(b"", (HOST, base + 1))
        n = hub.send_wind(3.0, {1: (2.0, 0.5, -0.1, 1.0, 1.0, 1.2), 2: (1.5, 0.0, 0.0, 1.0, 1.0, 0.9)})
        assert n == 2 and hub.counters.wind_sent == 2 and hub.counters.frames_on_air == 0
        raw = gcs.recvfrom(65535)[0]
        checker = Signer(key)
        frames = []
        i = 0
        while i < len(raw):  # two signed MAVLink 2 frames in one datagram
            ln = 12 + raw[i + 1] + 13
            frames.append(raw[i:i + ln])
            i += ln
        assert [checker.check_frame(f) for f in frames] == [None, None]
        msgs = mavlink2.MAVLink(None).parse_buffer(raw)
        assert [(m.get_type(), m.get_srcSystem(), m.get_srcComponent()) for m in msgs] == [
            ("WIND_COV", 1, 1), ("WIND_COV", 2, 1)]
        assert (msgs[0].time_usec, msgs[0].wind_x, msgs[0].wind_y) == (3_000_000, 2.0, 0.5)
        assert msgs[0].wind_z == pytest.approx(-0.1) and msgs[0].wind_alt == pytest.approx(1.2)
        assert hub.medium.poll(10.0) == []  # nothing on the air
        hub.flush()
        log = mavutil.mavlink_connection(str(tmp_path / "r.tlog"))
        assert [log.recv_match(type="WIND_COV").get_srcSystem() for _ in range(2)] == [1, 2]
    finally:
        hub.close()
        gcs.close()
        node.close()


def test_console_model_keeps_the_wind_apart_from_the_vehicles():
    model = FleetModel()
    model.ingest(_wind_cov(1, 1.0, 2.0, 0.0, 0.0), 10.0)
    assert model.vehicles == {}  # the simulator's report is not the vehicle being heard
    model.ingest(_wind_cov(2, 1.0, 1.0, 1.0, -0.5), 10.0)
    w = model.wind[2]
    assert (w.x, w.y, w.z) == (1.0, 1.0, 0.5) and w.from_deg == pytest.approx(225.0)
    assert model.wind[1].from_deg == pytest.approx(180.0)  # blowing north: from the south
    text = model.wind_summary(11.0)
    assert text.startswith("wind (sim) 1.6 m/s from 198") and "vehicles 1.4-2.0" in text
    assert "vertical +0.2" in text and "gusts 1.0" in text
    assert model.wind_summary(13.5) is None  # reports older than 3 s: no line
    model.ingest(_wind_cov(3, 2.0, float("nan"), 0.0, 0.0), 12.0)
    assert 3 not in model.wind


@run_async
async def test_fleet_view_shows_the_wind():
    src, _, n = loaded_source(3, seconds=2.0)
    src.push_many([(src.t, _wind_cov(i, 2.0, 2.0, 0.0, 0.0)) for i in (1, 2, 3)])
    app = make_app(src, heartbeat=False, plot_redraw_s=0.0)
    async with app.run_test(size=(120, 40)) as pilot:
        await settle(pilot, app, n + 3)
        table = app.screen.query_one(FleetTable)
        assert table.border_subtitle == "wind (sim) 2.0 m/s from 180\N{DEGREE SIGN}, vehicles 2.0-2.0, gusts 1.0 (1-sd)"


@pytest.mark.sitl
@pytest.mark.lockstep
def test_up_flies_the_wind_section_and_reports_it(tmp_path):
    """``sim-bridge up`` in 2 m/s with 1 m/s gusts (SI model), 60 s: the formation holds with
    the integral action (CM within 0.1 m of (3, 0), sides within 0.2 m of sqrt 3), as the
    batch engine flies the same gusts (within 0.05 m of its figures); radio.tlog holds one
    WIND_COV per vehicle and simulated second, and the console reads the wind from it."""
    from test_sitl_e2e import run_up

    out = tmp_path / "run"
    args = [a for kv in WIND for a in ("--set", kv)]
    p, _ = run_up(out, "--duration", "60", *args)
    assert p.returncode == 0, p.stderr[-2000:]
    import json

    summ = json.loads((out / "summary.json").read_text())
    ck = summ["checkpoints"][0]
    assert ck["t"] == pytest.approx(59.95) and ck["cm_error_m"] <= 0.1 and ck["distance_error_m"] <= 0.2
    r = batch.simulate(scenario.load("paper-cyclic", WIND + ["duration=60"]).resolve())
    s = r.states[int(np.argmin(np.abs(r.t - 59.95))), 0]
    b_cm = float(np.hypot(*(s[:, 0:2].mean(axis=0) - [3.0, 0.0])))
    assert abs(ck["cm_error_m"] - b_cm) < 0.05
    log = mavutil.mavlink_connection(str(out / "radio.tlog"))
    model = FleetModel()
    seen = {1: [], 2: [], 3: []}
    while True:
        m = log.recv_match(type="WIND_COV")
        if m is None:
            break
        assert m.get_srcComponent() == mav.MAV_COMP_ID_AUTOPILOT1
        seen[m.get_srcSystem()].append((m.time_usec, m.wind_x))
        model.ingest(m, m._timestamp)
    for sysid, rows in seen.items():
        t = np.array([r[0] for r in rows]) / 1e6
        assert len(rows) == 60 and np.allclose(np.diff(t), 1.0), sysid
        assert abs(np.mean([r[1] for r in rows]) - 2.0) < 0.8  # the mean, with 1 m/s gusts around it
    assert summ["sitl"]["radio"]["wind_sent"] == 180
    assert "wind (sim)" in model.wind_summary(max(w.t_s for w in model.wind.values()))
