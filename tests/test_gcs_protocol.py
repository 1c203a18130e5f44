"""A ground station's connection sequence against one companion (QGroundControl / MAVSDK /
MAVProxy order): every request is answered in the same call that receives it, addressed
to the asker, with what docs/protocol.md promises."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from companion import gcs_protocol
from companion.model import Port
from mavio.codec import FrameCodec
from mavio.link import mavlink2 as mav

from test_companion_vehicle import Bench, _state

GCS = (255, 190)


def _of(out, kind):
    return [o.msg for o in out if o.msg.get_type() == kind]


@pytest.fixture
def bench():
    b = Bench(sysid=1)
    b.state(_state(3.0, 2.0, 1.0))
    return b


def _cmd(command, *params, target=(1, 191)):
    p = list(params) + [0.0] * (7 - len(params))
    return mav.MAVLink_command_long_message(target[0], target[1], command, 0, *p)


def test_request_message_autopilot_version_with_honest_capabilities(bench):
    out = bench.ground(_cmd(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION), Port.GCS)
    ack, = _of(out, "COMMAND_ACK")
    assert (ack.command, ack.result) == (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_RESULT_ACCEPTED)
    assert (ack.target_system, ack.target_component) == GCS
    v, = _of(out, "AUTOPILOT_VERSION")
    assert v.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert v.capabilities & mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    assert v.capabilities & mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    assert not v.capabilities & mav.MAV_PROTOCOL_CAPABILITY_FTP  # no files are served
    assert v.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE  # the [geofence] download
    assert v.uid == 1 and (v.flight_sw_version >> 16) & 0xFF == gcs_protocol.VERSION[1]
    out = bench.ground(_cmd(mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1.0), Port.GCS)
    assert _of(out, "AUTOPILOT_VERSION") and _of(out, "COMMAND_ACK")[0].result == mav.MAV_RESULT_ACCEPTED


@pytest.mark.parametrize("msg_id, kind", [(mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, "EXTENDED_SYS_STATE"),
                                          (mav.MAVLINK_MSG_ID_SYSTEM_TIME, "SYSTEM_TIME")])
def test_request_message_state_and_time(bench, msg_id, kind):
    out = bench.ground(_cmd(mav.MAV_CMD_REQUEST_MESSAGE, msg_id), Port.GCS)
    assert _of(out, "COMMAND_ACK")[0].result == mav.MAV_RESULT_ACCEPTED
    m, = _of(out, kind)
    if kind == "EXTENDED_SYS_STATE":
        assert m.landed_state == mav.MAV_LANDED_STATE_IN_AIR  # autostart: flying
    else:
        assert m.time_boot_ms == 0 and m.time_unix_usec == 0  # the first state was at t = 0


def test_unsupported_and_denied_commands_are_acknowledged(bench):
    for command, params, result in ((mav.MAV_CMD_REQUEST_MESSAGE, (300.0,), mav.MAV_RESULT_UNSUPPORTED),
                                    (mav.MAV_CMD_DO_SET_SERVO, (1.0, 1500.0), mav.MAV_RESULT_UNSUPPORTED),
                                    (mav.MAV_CMD_SET_MESSAGE_INTERVAL, (30.0, 250000.0), mav.MAV_RESULT_DENIED)):
        out = bench.ground(_cmd(command, *params), Port.GCS)
        ack, = _of(out, "COMMAND_ACK")
        assert (ack.command, ack.result) == (command, result)
    assert any("BCAST_RATE" in m.text for m in _of(out, "STATUSTEXT"))


def test_command_int_is_answered_like_command_long(bench):
    m = mav.MAVLink_command_int_message(1, 191, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_REQUEST_MESSAGE, 0, 0,
                                        float(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION), 0, 0, 0, 0, 0, 0.0)
    out = bench.ground(m, Port.GCS)
    assert _of(out, "COMMAND_ACK")[0].result == mav.MAV_RESULT_ACCEPTED and _of(out, "AUTOPILOT_VERSION")


@pytest.mark.parametrize("kind", [mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_FENCE,
                                  mav.MAV_MISSION_TYPE_RALLY])
def test_mission_lists_are_empty(bench, kind):
    out = bench.ground(mav.MAVLink_mission_request_list_message(1, 191, kind), Port.GCS)
    c, = _of(out, "MISSION_COUNT")
    assert (c.count, c.mission_type, c.target_system, c.target_component) == (0, kind, *GCS)


@pytest.mark.parametrize("kind, result, words", [
    (mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_DENIED, "fence upload refused: the fence is the fleet's [geofence]"),
    (mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_UNSUPPORTED, "mission upload refused"),
    (mav.MAV_MISSION_TYPE_RALLY, mav.MAV_MISSION_UNSUPPORTED, "rally upload refused")])
def test_uploads_and_clears_are_refused_at_once_with_the_reason(bench, kind, result, words):
    """A ground station's upload (MISSION_COUNT, then items it was never asked for) and a
    MISSION_CLEAR_ALL get MISSION_ACK with the refusal in the same call and a STATUSTEXT
    saying why, instead of its retries and timeout; nothing the vehicle serves changes."""
    item = mav.MAVLink_mission_item_int_message(1, 191, 0, mav.MAV_FRAME_GLOBAL,
                                                mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 1, 3.0, 0, 0,
                                                0, 473977420, 85455940, 0, kind)
    clear = mav.MAVLink_mission_clear_all_message(0, 0, kind)
    for msg in (mav.MAVLink_mission_count_message(1, 191, 3, kind), item, clear):
        out = bench.ground(msg, Port.GCS)
        ack, = _of(out, "MISSION_ACK")
        if kind != mav.MAV_MISSION_TYPE_FENCE and msg.get_type() == "MISSION_CLEAR_ALL":
            assert ack.type == mav.MAV_MISSION_ACCEPTED and not _of(out, "STATUSTEXT")  # the list is empty
            continue
        assert (ack.type, ack.mission_type, ack.target_system, ack.target_component) == (result, kind, *GCS)
        texts = [t.text for t in _of(out, "STATUSTEXT")]
        want = words.replace("upload", "clear") if msg.get_type() == "MISSION_CLEAR_ALL" else words
        assert texts and texts[0].startswith(want[:50]), texts
    c, = _of(bench.ground(mav.MAVLink_mission_request_list_message(1, 191, kind), Port.GCS), "MISSION_COUNT")
    assert c.count == 0
    assert bench.ground(mav.MAVLink_mission_count_message(7, 191, 3, kind), Port.GCS) == []  # another vehicle's
    # vehicle 2's answers to a ground station's download, heard on the shared radio: not for us
    for theirs in (mav.MAVLink_mission_count_message(255, 190, 4, kind), mav.MAVLink_mission_item_int_message(
            255, 190, 0, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 1, 4.0, 0, 0, 0,
            473977420, 85455940, 0, kind), mav.MAVLink_mission_ack_message(255, 190, 0, kind)):
        assert bench.c.receive(Port.RADIO, FrameCodec(2, 191).relay(theirs)) == []


def test_an_empty_upload_clears_the_empty_lists_and_clearing_all_is_refused_for_the_fence(bench):
    for kind in (mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_RALLY):
        ack, = _of(bench.ground(mav.MAVLink_mission_count_message(1, 191, 0, kind), Port.GCS), "MISSION_ACK")
        assert (ack.type, ack.mission_type) == (mav.MAV_MISSION_ACCEPTED, kind)
    out = bench.ground(mav.MAVLink_mission_clear_all_message(1, 191, mav.MAV_MISSION_TYPE_ALL), Port.GCS)
    ack, = _of(out, "MISSION_ACK")
    assert (ack.type, ack.mission_type) == (mav.MAV_MISSION_DENIED, mav.MAV_MISSION_TYPE_ALL)
    assert _of(out, "STATUSTEXT")[0].text.startswith("fence clear refused")


def test_timesync_answers_with_the_vehicle_clock(bench):
    for _ in range(25):
        bench.state(_state(3.0, 2.0, 1.0))
    out = bench.ground(mav.MAVLink_timesync_message(0, 123456789), Port.GCS)
    r, = _of(out, "TIMESYNC")
    assert r.ts1 == 123456789 and r.tc1 == int(round(bench.c.clock_s * 1e9)) == 250_000_000  # 26 states, 10 ms apart
    assert bench.ground(mav.MAVLink_timesync_message(5, 1), Port.GCS) == []  # a reply, not a request


def _ftp(opcode, seq=7, session=0, data=b""):
    payload = gcs_protocol.FTP_HEADER.pack(seq, session, opcode, len(data), 0, 0, 0, 0) + data
    return mav.MAVLink_file_transfer_protocol_message(0, 1, 191, list(payload.ljust(251, b"\0")))


def test_mavftp_open_is_refused_at_once_so_param_fetch_falls_back(bench):
    out = bench.ground(_ftp(gcs_protocol.FTP_OPEN_FILE_RO, data=b"@PARAM/param.pck\0"), Port.GCS)
    r, = _of(out, "FILE_TRANSFER_PROTOCOL")
    seq, session, opcode, size, req, _, _, _ = struct.unpack_from("<HBBBBBBI", bytes(r.payload))
    assert (seq, opcode, size, req) == (8, gcs_protocol.FTP_NAK, 1, gcs_protocol.FTP_OPEN_FILE_RO)
    assert r.payload[12] == gcs_protocol.FTP_ERR_FILE_NOT_FOUND
    assert (r.target_system, r.target_component) == GCS
    out = bench.ground(_ftp(gcs_protocol.FTP_TERMINATE_SESSION, seq=9), Port.GCS)
    assert _of(out, "FILE_TRANSFER_PROTOCOL")[0].payload[3] == gcs_protocol.FTP_ACK  # opcode after seq, session
    out = bench.ground(_ftp(gcs_protocol.FTP_OPEN_FILE_RO), Port.GCS)
    assert _of(out, "FILE_TRANSFER_PROTOCOL")  # the radio port too: the same answer
    other = mav.MAVLink_file_transfer_protocol_message(0, 2, 191, list(bytes(251)))
    assert bench.ground(other, Port.GCS) == [] and np.isfinite(bench.c.command).all()


@pytest.mark.parametrize("kind", [mav.MAV_MISSION_TYPE_ALL, 3, 7, 200])
def test_a_mission_type_that_names_no_list_is_unsupported_and_every_answer_stays_in_common_xml(bench, kind):
    """MAV_MISSION_TYPE_ALL outside MISSION_CLEAR_ALL, or a number that is no
    MAV_MISSION_TYPE: MISSION_ACK UNSUPPORTED with a STATUSTEXT naming it, never a
    MISSION_COUNT or a refusal meant for another list; the ACK's mission_type is a value of
    the enum (the request's, or ALL)."""
    valid = {mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY,
             mav.MAV_MISSION_TYPE_ALL}
    for msg, what in ((mav.MAVLink_mission_request_list_message(1, 191, kind), "download refused"),
                      (mav.MAVLink_mission_request_int_message(1, 191, 0, kind), "item request refused"),
                      (mav.MAVLink_mission_count_message(1, 191, 3, kind), "upload refused")):
        out = bench.ground(msg, Port.GCS)
        assert not _of(out, "MISSION_COUNT") and not _of(out, "MISSION_ITEM_INT")
        ack, = _of(out, "MISSION_ACK")
        assert ack.type == mav.MAV_MISSION_UNSUPPORTED and (ack.target_system, ack.target_component) == GCS
        assert ack.mission_type == (kind if kind in valid else mav.MAV_MISSION_TYPE_ALL)
        texts = {t.text for t in _of(out, "STATUSTEXT")}
        assert len(texts) == 1, texts
        text, = texts
        assert text.startswith(what)
        assert text.endswith("type ALL is for clears only" if kind == 255 else f"mission_type {kind} is no list")
    if kind != mav.MAV_MISSION_TYPE_ALL:  # a clear of a list that does not exist
        ack, = _of(bench.ground(mav.MAVLink_mission_clear_all_message(1, 191, kind), Port.GCS), "MISSION_ACK")
        assert (ack.type, ack.mission_type) == (mav.MAV_MISSION_UNSUPPORTED, mav.MAV_MISSION_TYPE_ALL)


def test_mission_set_current_is_answered_with_mission_current_of_no_mission(bench):
    out = bench.ground(mav.MAVLink_mission_set_current_message(1, 191, 3), Port.GCS)
    cur, = _of(out, "MISSION_CURRENT")
    assert (cur.seq, cur.total, cur.mission_state) == (0, 0, mav.MISSION_STATE_NO_MISSION)
    assert _of(out, "STATUSTEXT")[0].text == "set current item 3 refused: no mission is stored"
    assert bench.ground(mav.MAVLink_mission_set_current_message(2, 191, 3), Port.GCS) == []  # another vehicle's


def test_an_unknown_mavftp_opcode_is_nakked_and_a_reply_is_not_answered(bench):
    out = bench.ground(_ftp(200, seq=3), Port.GCS)
    r, = _of(out, "FILE_TRANSFER_PROTOCOL")
    seq, _, opcode, size, req = struct.unpack_from("<HBBBB", bytes(r.payload))
    assert (seq, opcode, size, req, r.payload[12]) == (4, gcs_protocol.FTP_NAK, 1, 200,
                                                       gcs_protocol.FTP_ERR_UNKNOWN_COMMAND)
    for reply in (gcs_protocol.FTP_ACK, gcs_protocol.FTP_NAK):
        assert bench.ground(_ftp(reply), Port.GCS) == []


def test_request_message_with_a_non_finite_message_id_is_denied(bench):
    out = bench.ground(_cmd(mav.MAV_CMD_REQUEST_MESSAGE, float("nan")), Port.GCS)
    ack, = _of(out, "COMMAND_ACK")
    assert ack.result == mav.MAV_RESULT_DENIED
    assert "param1" in _of(out, "STATUSTEXT")[0].text


@pytest.mark.parametrize("msg_id, kind", [(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, "LOCAL_POSITION_NED"),
                                          (mav.MAVLINK_MSG_ID_ATTITUDE, "ATTITUDE"),
                                          (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, "GLOBAL_POSITION_INT"),
                                          (mav.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, "POSITION_TARGET_LOCAL_NED")])
def test_request_message_of_a_streamed_message_sends_it_once_more(bench, msg_id, kind):
    out = bench.ground(_cmd(mav.MAV_CMD_REQUEST_MESSAGE, float(msg_id)), Port.GCS)
    assert _of(out, "COMMAND_ACK")[0].result == mav.MAV_RESULT_ACCEPTED
    m, = _of(out, kind)
    if kind == "LOCAL_POSITION_NED":  # the state of the bench: (3, 2, 1) m paper frame, z up -> NED
        assert (m.x, m.y, m.z) == pytest.approx((3.0, 2.0, -1.0))
    if kind == "ATTITUDE":
        assert -np.pi <= m.yaw <= np.pi


def test_request_message_of_sys_status_waits_for_the_autopilots_battery(bench):
    out = bench.ground(_cmd(mav.MAV_CMD_REQUEST_MESSAGE, float(mav.MAVLINK_MSG_ID_SYS_STATUS)), Port.GCS)
    assert _of(out, "COMMAND_ACK")[0].result == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert not _of(out, "SYS_STATUS")


def test_request_message_of_a_state_before_the_first_state_is_temporarily_rejected():
    b = Bench(sysid=1)  # no state from the autopilot yet
    out = b.ground(_cmd(mav.MAV_CMD_REQUEST_MESSAGE, float(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED)), Port.GCS)
    assert _of(out, "COMMAND_ACK")[0].result == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert not _of(out, "LOCAL_POSITION_NED")


def test_request_message_of_heartbeat_sends_the_vehicles_heartbeat(bench):
    out = bench.ground(_cmd(mav.MAV_CMD_REQUEST_MESSAGE, float(mav.MAVLINK_MSG_ID_HEARTBEAT)), Port.GCS)
    assert _of(out, "COMMAND_ACK")[0].result == mav.MAV_RESULT_ACCEPTED
    hb, = _of(out, "HEARTBEAT")
    assert (hb.type, hb.autopilot) == (mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_GENERIC)
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mav.MAV_STATE_ACTIVE  # autostart
    b = Bench(sysid=1)  # before the autopilot's first state: still a HEARTBEAT, booting
    hb, = _of(b.ground(_cmd(mav.MAV_CMD_REQUEST_MESSAGE, 0.0), Port.GCS), "HEARTBEAT")
    assert hb.system_status == mav.MAV_STATE_BOOT


def _texts_of(out):
    """The STATUSTEXTs as the ground-station link got them (the radio gets each too)."""
    return [o.msg.text for o in out if o.msg.get_type() == "STATUSTEXT" and o.port == Port.GCS]


def test_mission_requests_for_another_component_are_not_answered(bench):
    # addressed to the flight controller (component 1) of vehicle 1: not the companion's to answer
    fence = mav.MAV_MISSION_TYPE_FENCE
    for comp in (mav.MAV_COMP_ID_AUTOPILOT1, 42):
        for msg in (mav.MAVLink_mission_request_list_message(1, comp, fence),
                    mav.MAVLink_mission_request_int_message(1, comp, 0, fence),
                    mav.MAVLink_mission_count_message(1, comp, 3, fence),
                    mav.MAVLink_mission_clear_all_message(1, comp, fence),
                    mav.MAVLink_mission_set_current_message(1, comp, 3)):
            before = bench.c.counters.ignored
            assert bench.ground(msg, Port.GCS) == [], (msg.get_type(), comp)
            assert bench.c.counters.ignored == before + 1
    for comp in (191, 0):  # ours, or broadcast: answered
        out = bench.ground(mav.MAVLink_mission_request_list_message(1, comp, fence), Port.GCS)
        assert len(_of(out, "MISSION_COUNT")) == 1
        assert len(_of(bench.ground(mav.MAVLink_mission_set_current_message(1, comp, 3), Port.GCS),
                       "MISSION_CURRENT")) == 1
    # TIMESYNC has no target fields in this pymavlink's common dialect (tc1, ts1 only): answered
    assert mav.MAVLink_timesync_message.fieldnames == ["tc1", "ts1"]
    assert len(_of(bench.ground(mav.MAVLink_timesync_message(0, 1), Port.GCS), "TIMESYNC")) == 1


def test_request_message_with_a_fractional_message_id_is_denied_naming_it(bench):
    out = bench.ground(_cmd(mav.MAV_CMD_REQUEST_MESSAGE, 148.9), Port.GCS)
    ack, = _of(out, "COMMAND_ACK")
    assert ack.result == mav.MAV_RESULT_DENIED and not _of(out, "AUTOPILOT_VERSION")
    assert "".join(_texts_of(out)) == "REQUEST_MESSAGE refused: param1=148.9 is no message id (not a whole number)"
    ack, = _of(bench.ground(_cmd(mav.MAV_CMD_REQUEST_MESSAGE, 148.0), Port.GCS), "COMMAND_ACK")
    assert ack.result == mav.MAV_RESULT_ACCEPTED


def test_param_request_read_by_index_ignores_the_name_and_refuses_an_index_out_of_range(bench):
    from companion import params

    n = params.count()
    k = params.find("BCAST_RATE")
    out = bench.ground(mav.MAVLink_param_request_read_message(1, 191, b"FORM_ALT", k), Port.GCS)
    v, = _of(out, "PARAM_VALUE")
    assert v.param_id == "BCAST_RATE" and v.param_index == k  # the index, not the name
    out = bench.ground(mav.MAVLink_param_request_read_message(1, 191, b"FORM_ALT", n), Port.GCS)
    assert not _of(out, "PARAM_VALUE")
    assert "".join(_texts_of(out)) == f"PARAM_REQUEST_READ index {n} refused: not in 0..{n - 1}"
    out = bench.ground(mav.MAVLink_param_request_read_message(1, 191, b"FORM_ALT", -2), Port.GCS)
    assert not _of(out, "PARAM_VALUE") and not _texts_of(out)  # the same reason within 1 s: counted
    assert bench.c.counters.status_suppressed == 1
    out = bench.ground(mav.MAVLink_param_request_read_message(1, 191, b"FORM_ALT", -1), Port.GCS)
    assert _of(out, "PARAM_VALUE")[0].param_id == "FORM_ALT"  # -1: by name
    out = bench.ground(mav.MAVLink_param_request_read_message(1, 191, b"NO_SUCH", -1), Port.GCS)
    assert not _of(out, "PARAM_VALUE")
    assert "".join(_texts_of(out)) == "PARAM_REQUEST_READ 'NO_SUCH' refused: unknown parameter"
    for _ in range(100):  # one second later the index refusal is said again, with the count
        bench.state(_state(3.0, 2.0, 1.0))
    out = bench.ground(mav.MAVLink_param_request_read_message(1, 191, b"", 500), Port.GCS)
    assert "".join(_texts_of(out)) == (f"PARAM_REQUEST_READ index 500 refused: not in 0..{n - 1} "
                                       "(1 more like it not reported)")
