"""Every message we send is inside its common.xml definition (mavio.conformance), checked on
a synthetic log with known faults and on the radio.tlog of a lockstep run with faults."""

from __future__ import annotations

import math

from mavio.conformance import check_tlog
from mavio.link import mavlink2
from mavio.tlog import TlogWriter

from test_sitl_e2e import _check_clean_exit, run_up


def test_the_checker_finds_each_kind_of_problem(tmp_path):
    path = tmp_path / "bad.tlog"
    w = TlogWriter(path)
    mav = mavlink2.MAVLink(None, srcSystem=2, srcComponent=191)

    def put(msg, seq=None):
        if seq is not None:
            mav.seq = seq
        w.write(bytes(msg.pack(mav)), 0.0)
        mav.seq = (mav.seq + 1) % 256

    put(mav.attitude_encode(100, 0.1, 0.2, 5.8, 0.0, 0.0, 0.0))  # yaw beyond pi
    put(mav.attitude_encode(90, 0.1, 2.0, 0.3, 0.0, 0.0, 0.0))  # time back; pitch beyond pi/2
    put(mav.local_position_ned_encode(200, math.nan, 0, 0, 0, 0, 0))  # not finite
    put(mav.heartbeat_encode(77, 0, 0, 0, 0))  # MAV_TYPE 77 does not exist
    put(mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, 0, 0, 0, 0), seq=2)  # seq repeats
    put(mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, 0, mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4))
    w.close()
    n, problems = check_tlog(path)
    text = "\n".join(problems)
    assert n == 6 and len(problems) == 6, text
    for part in ("ATTITUDE.yaw=5.8000 rad is outside [-pi, pi]", "ATTITUDE.time_boot_ms=90 went back",
                 "ATTITUDE.pitch=2.0000 rad is outside [-pi/2, pi/2]", "LOCAL_POSITION_NED.x=nan is not finite",
                 "HEARTBEAT.type=77 is not a value of MAV_TYPE", "sequence 2 after 3: not forward"):
        assert part in text, text


def test_a_lockstep_runs_radio_log_conforms(tmp_path):
    proc, _ = run_up(tmp_path, "--scenario", "fault-companion-lost", "--duration", "45",
                     "--companion-exit", "continue", "--set", "radio.loss=0.2")
    _check_clean_exit(tmp_path, proc)
    n, problems = check_tlog(tmp_path / "radio.tlog")
    assert n > 3000 and problems == [], problems[:20]
