"""Every message we send is inside its common.xml definition (mavio.conformance), checked on
a synthetic log with known faults and on the radio.tlog of a lockstep run with faults."""

from __future__ import annotations

import math

from mavio import conformance
from mavio.conformance import MAX_PROBLEMS, check_tlog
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
    check = check_tlog(path)
    n, problems = check.messages, check.problems.listed
    text = "\n".join(problems)
    assert n == 6 and len(problems) == 6 and check.problems.total == 6, text
    for part in ("ATTITUDE.yaw=5.8000 rad is outside [-pi, pi]", "ATTITUDE.time_boot_ms=90 went back",
                 "ATTITUDE.pitch=2.0000 rad is outside [-pi/2, pi/2]", "LOCAL_POSITION_NED.x=nan is not finite",
                 "HEARTBEAT.type=77 is not a value of MAV_TYPE", "sequence 2 after 3: not forward"):
        assert part in text, text


def test_the_checker_reads_to_the_end_counts_every_problem_and_says_how_many_are_not_listed(tmp_path, capsys):
    """Past MAX_PROBLEMS the checker goes on: every record is read and every problem counted;
    the summary says how many were not listed, and the exit status is 1."""
    path = tmp_path / "many.tlog"
    w = TlogWriter(path)
    mav = mavlink2.MAVLink(None, srcSystem=2, srcComponent=191)
    for k in range(MAX_PROBLEMS + 50):  # one problem each: yaw beyond pi
        w.write(bytes(mav.attitude_encode(k, 0.0, 0.0, 4.0, 0.0, 0.0, 0.0).pack(mav)), 0.0)
        mav.seq = (mav.seq + 1) % 256
    for k in range(100):  # then clean records
        w.write(bytes(mav.attitude_encode(1000 + k, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0).pack(mav)), 0.0)
        mav.seq = (mav.seq + 1) % 256
    w.write(bytes(mav.heartbeat_encode(77, 0, 0, 0, 0).pack(mav)), 0.0)  # the last record: a problem too
    w.close()
    check = check_tlog(path)
    assert check.messages == MAX_PROBLEMS + 151 and check.bad_data == 0
    assert check.problems.total == MAX_PROBLEMS + 51 and len(check.problems.listed) == MAX_PROBLEMS
    assert check.problems.unlisted == 51
    assert conformance.main([str(path)]) == 1
    out = capsys.readouterr().out.splitlines()
    assert len(out) == MAX_PROBLEMS + 1
    assert out[-1] == f"{path}: 351 messages, 251 problem(s): the first 200 listed, 51 more not shown"
    clean = tmp_path / "clean.tlog"
    w = TlogWriter(clean)
    w.write(bytes(mav.attitude_encode(5, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0).pack(mav)), 0.0)
    w.close()
    assert conformance.main([str(clean)]) == 0
    assert capsys.readouterr().out == f"{clean}: 1 messages, 0 problem(s)\n"


def test_a_command_ack_echoes_any_command_id_but_other_enum_fields_are_checked(tmp_path):
    """COMMAND_ACK.command is the id of the command it answers (an unknown one is answered
    UNSUPPORTED with its own id): not held to MAV_CMD. Its result is, and so is a request's
    command."""
    path = tmp_path / "ack.tlog"
    w = TlogWriter(path)
    mav = mavlink2.MAVLink(None, srcSystem=2, srcComponent=191)
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    w.write(bytes(gcs.command_long_encode(2, 191, 12345, 0, 0, 0, 0, 0, 0, 0, 0).pack(gcs)), 0.0)
    w.write(bytes(mav.command_ack_encode(12345, mavlink2.MAV_RESULT_UNSUPPORTED).pack(mav)), 0.0)
    mav.seq += 1
    w.write(bytes(mav.command_ack_encode(mavlink2.MAV_CMD_NAV_LAND, 99).pack(mav)), 0.0)
    mav.seq += 1
    w.write(bytes(mav.mission_ack_encode(255, 190, mavlink2.MAV_MISSION_UNSUPPORTED, 77).pack(mav)), 0.0)
    w.close()
    check = check_tlog(path)
    assert check.messages == 4
    assert check.problems.listed == ["message 1 from 255:190 COMMAND_LONG.command=12345 is not a value of MAV_CMD",
                                     "message 3 from 2:191 COMMAND_ACK.result=99 is not a value of MAV_RESULT"]


def test_a_lockstep_runs_radio_log_conforms(tmp_path):
    proc, _ = run_up(tmp_path, "--scenario", "fault-companion-lost", "--duration", "45",
                     "--companion-exit", "continue", "--set", "radio.loss=0.2")
    _check_clean_exit(tmp_path, proc)
    check = check_tlog(tmp_path / "radio.tlog")
    assert check.messages > 3000 and check.problems.total == 0, check.problems.listed[:20]
