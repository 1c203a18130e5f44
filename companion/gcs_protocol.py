"""What a ground station asks a vehicle when it connects (QGroundControl, MAVSDK, MAVProxy).

The services here answer the discovery part of MAVLink (docs/protocol.md, Ground-station
connection), so a ground station nobody here wrote finds out at once what this vehicle
does and does not do, instead of waiting for timeouts:

* ``FILE_TRANSFER_PROTOCOL`` (MAVFTP): no file system is served. Every request but the
  session resets (and the ACK / NAK replies, which are ignored) is answered with a NAK
  (``ERR_FileNotFound`` for opens and listings, ``ERR_UnknownCommand`` otherwise), so
  MAVProxy's ``param fetch`` falls back to PARAM_REQUEST_LIST on the first reply rather
  than after two timeouts.
* ``MAV_CMD_REQUEST_MESSAGE`` / ``MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES``: AUTOPILOT_VERSION
  (honest capability bits), HEARTBEAT, EXTENDED_SYS_STATE (the landed state), SYSTEM_TIME,
  GPS_GLOBAL_ORIGIN and HOME_POSITION (through the scenario's ``[origin]``), and once more
  what it streams: LOCAL_POSITION_NED, ATTITUDE, GLOBAL_POSITION_INT,
  POSITION_TARGET_LOCAL_NED, SYS_STATUS (TEMPORARILY_REJECTED before there is one); other
  messages (PROTOCOL_VERSION is not in this pymavlink's common dialect) are UNSUPPORTED.
* ``MAV_CMD_SET_MESSAGE_INTERVAL``: DENIED with the reason: the streams follow the
  formation's own rates (``BCAST_RATE``), which the radio's channel budget constrains.
* ``MISSION_REQUEST_LIST`` for the mission and rally lists: MISSION_COUNT 0; for the fence
  (``MAV_MISSION_TYPE_FENCE``) the ``[geofence]`` polygon, served item by item on
  ``MISSION_REQUEST_INT`` as ``MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION`` (docs/protocol.md).
  Uploads and clears (``MISSION_COUNT``, ``MISSION_CLEAR_ALL``, unrequested items) get an
  immediate ``MISSION_ACK`` refusal and a STATUSTEXT saying why; a mission_type that names no
  list (``MAV_MISSION_TYPE_ALL`` outside a clear, or no MAV_MISSION_TYPE at all) gets
  ``MAV_MISSION_UNSUPPORTED``. ``MISSION_SET_CURRENT`` gets MISSION_CURRENT (no mission).
* ``TIMESYNC`` requests: answered with this vehicle's clock (the autopilot's time, ns).

Handlers take the companion through :class:`companion.vehicle_api.Vehicle` and return the
replies, addressed to the asking system and component. A request is answered only when it
is addressed to this companion (:func:`for_us`: target_system ours or 0, target_component
191 or 0): one for the flight controller (component 1) is not ours to answer.
"""

from __future__ import annotations

import math
import struct

from flightcore import geodesy
from mavio.link import MAV_COMP_ID_ONBOARD_COMPUTER, mavlink2 as mav

from . import messages
from .model import FlightState, Outgoing
from .vehicle_api import Vehicle

VERSION = (0, 1, 0)  # flight_sw_version of AUTOPILOT_VERSION: the package's major, minor, patch

# MAVFTP (https://mavlink.io/en/services/ftp.html): header of FILE_TRANSFER_PROTOCOL.payload
FTP_HEADER = struct.Struct("<HBBBBBBI")  # seq, session, opcode, size, req_opcode, burst_complete, padding, offset
FTP_TERMINATE_SESSION, FTP_RESET_SESSIONS, FTP_LIST_DIRECTORY, FTP_OPEN_FILE_RO = 1, 2, 3, 4
FTP_LIST_DIRECTORY_WITH_TIME = 16
FTP_ACK, FTP_NAK = 128, 129
FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_NOT_FOUND = 7, 10

CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE)

LANDED = {FlightState.DISARMED: mav.MAV_LANDED_STATE_ON_GROUND, FlightState.ARMED: mav.MAV_LANDED_STATE_ON_GROUND,
          FlightState.FLYING: mav.MAV_LANDED_STATE_IN_AIR, FlightState.LANDING: mav.MAV_LANDED_STATE_LANDING}


def for_us(c: Vehicle, m) -> bool:
    """Is ``m`` addressed to this companion: target_system ours or 0 (broadcast) and
    target_component 191 (MAV_COMP_ID_ONBOARD_COMPUTER) or 0, the rule of the COMMAND
    handlers (companion.ground); a message without target fields (TIMESYNC in this
    pymavlink's common dialect) is for everyone."""
    return (getattr(m, "target_system", 0) in (0, c.sysid)
            and getattr(m, "target_component", 0) in (0, MAV_COMP_ID_ONBOARD_COMPUTER))


def _reply(port, msg) -> list[Outgoing]:
    return [Outgoing(port, msg)]


def file_transfer(c: Vehicle, port, m) -> list[Outgoing]:
    """A MAVFTP request: NAK (no files are served), ACK for the session resets."""
    if not for_us(c, m):
        c.counters.ignored += 1
        return []
    payload = bytes(m.payload)
    if len(payload) < FTP_HEADER.size:
        c.counters.ignored += 1
        return []
    seq, session, opcode = FTP_HEADER.unpack_from(payload)[:3]
    if opcode in (FTP_ACK, FTP_NAK):  # a reply, not a request
        c.counters.ignored += 1
        return []
    if opcode in (FTP_TERMINATE_SESSION, FTP_RESET_SESSIONS):
        reply, data = FTP_ACK, b""
    elif opcode in (FTP_OPEN_FILE_RO, FTP_LIST_DIRECTORY, FTP_LIST_DIRECTORY_WITH_TIME):
        reply, data = FTP_NAK, bytes([FTP_ERR_FILE_NOT_FOUND])
    else:
        reply, data = FTP_NAK, bytes([FTP_ERR_UNKNOWN_COMMAND])
    out = FTP_HEADER.pack((seq + 1) % 65536, session, reply, len(data), opcode, 0, 0, 0) + data
    msg = mav.MAVLink_file_transfer_protocol_message(0, m.get_srcSystem(), m.get_srcComponent(),
                                                     list(out.ljust(251, b"\0")))
    return _reply(port, msg)


def autopilot_version(c: Vehicle):
    major, minor, patch = VERSION
    sw = (major << 24) | (minor << 16) | (patch << 8) | mav.FIRMWARE_VERSION_TYPE_DEV
    return mav.MAVLink_autopilot_version_message(CAPABILITIES, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                 0, 0, c.sysid, [0] * 18)


def extended_sys_state(c: Vehicle):
    return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_UNDEFINED, LANDED[c.flight.state])


def _clock_ms(c: Vehicle) -> int:
    """The autopilot's clock, ms (0 before its first state)."""
    t = c.clock_s
    return int(round(t * 1000.0)) if t is not None else 0


def system_time(c: Vehicle):
    """SYSTEM_TIME: the autopilot's clock; no UNIX time (a simulated or unsynchronised vehicle: 0)."""
    return mav.MAVLink_system_time_message(0, _clock_ms(c))


def gps_global_origin(c: Vehicle):
    return messages.gps_global_origin(c.origin)


def home_position(c: Vehicle):
    return messages.home_position(c.home, c.origin)


def local_position_ned(c: Vehicle):
    return messages.local_position(_clock_ms(c), c.state)


def attitude(c: Vehicle):
    return messages.attitude(_clock_ms(c), c.state)


def global_position_int(c: Vehicle):
    return messages.global_position_int(_clock_ms(c), c.state, c.origin)


def position_target_local_ned(c: Vehicle):
    return messages.position_target(_clock_ms(c), *c.own_target())


def sys_status(c: Vehicle):
    return c.battery.sys_status() if c.battery.heard else None


# what the vehicle streams anyway, sent once more on request; None from a builder: nothing to
# send yet (no state, no battery heard): TEMPORARILY_REJECTED
STREAMED = {mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position_ned, mav.MAVLINK_MSG_ID_ATTITUDE: attitude,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position_int,
            mav.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: position_target_local_ned,
            mav.MAVLINK_MSG_ID_SYS_STATUS: sys_status}

def heartbeat(c: Vehicle):
    return c.heartbeat_message()


REQUESTABLE = {mav.MAVLINK_MSG_ID_HEARTBEAT: heartbeat, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version,
               mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: gps_global_origin,
               mav.MAVLINK_MSG_ID_HOME_POSITION: home_position,
               mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
               mav.MAVLINK_MSG_ID_SYSTEM_TIME: system_time}


def command(c: Vehicle, m) -> tuple[int, str | None, list] | None:
    """The connection-sequence commands: (MAV_RESULT, reason or None, messages to send
    after the ACK), or None for a command this module does not know."""
    cmd = m.command
    if cmd == mav.MAV_CMD_REQUEST_MESSAGE:
        if not math.isfinite(m.param1):
            return mav.MAV_RESULT_DENIED, "REQUEST_MESSAGE refused: param1 (message id) not finite", []
        if m.param1 != int(m.param1):  # a message id is a whole number: 148.9 is no request for 148
            return (mav.MAV_RESULT_DENIED,
                    f"REQUEST_MESSAGE refused: param1={m.param1:g} is no message id (not a whole number)", [])
        msg_id = int(m.param1)
        build = REQUESTABLE.get(msg_id)
        if build is not None:
            return mav.MAV_RESULT_ACCEPTED, None, [build(c)]
        stream = STREAMED.get(msg_id)
        if stream is None:
            return mav.MAV_RESULT_UNSUPPORTED, None, []
        msg = stream(c) if c.clock_s is not None else None
        if msg is None:
            return mav.MAV_RESULT_TEMPORARILY_REJECTED, "REQUEST_MESSAGE: nothing to send yet", []
        return mav.MAV_RESULT_ACCEPTED, None, [msg]
    if cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        return mav.MAV_RESULT_ACCEPTED, None, [autopilot_version(c)]
    if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
        return (mav.MAV_RESULT_DENIED,
                "stream rates follow the BCAST_RATE parameter", [])
    return None


def fence_points(c: Vehicle) -> list[tuple[float, float]]:
    """The geofence's inclusion polygon as (latitude, longitude) degrees through the
    scenario's ``[origin]`` (x north, y east), or [] when the fence is off."""
    fence = c.setup.scenario.geofence
    if not fence.on:
        return []
    out = []
    for x, y in fence.vertices():
        lat, lon, _ = geodesy.ned_to_geodetic(x, y, 0.0, c.origin)
        out.append((lat, lon))
    return out


LISTS = (mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY)


def _unsupported_list(c: Vehicle, port, m, kind: int, what: str) -> list[Outgoing]:
    """MISSION_ACK MAV_MISSION_UNSUPPORTED for a request naming no list this vehicle has
    (``MAV_MISSION_TYPE_ALL`` outside MISSION_CLEAR_ALL, or a number that is no
    MAV_MISSION_TYPE), and a STATUSTEXT naming it. The ACK's mission_type is the
    request's when that is a value of the enum, else MAV_MISSION_TYPE_ALL: what we send
    stays inside common.xml whatever a ground station asks."""
    if kind == mav.MAV_MISSION_TYPE_ALL:
        why = f"{what} refused: type ALL is for clears only"  # (one STATUSTEXT: <= 50 characters)
    else:
        why = f"{what} refused: mission_type {kind} is no list"
    echo = kind if kind in LISTS else mav.MAV_MISSION_TYPE_ALL
    ack = mav.MAVLink_mission_ack_message(m.get_srcSystem(), m.get_srcComponent(), mav.MAV_MISSION_UNSUPPORTED, echo)
    return _reply(port, ack) + c.status(mav.MAV_SEVERITY_WARNING, why)


def mission_request_list(c: Vehicle, port, m) -> list[Outgoing]:
    """No mission or rally points are stored: MISSION_COUNT 0 of those types; for the
    fence, the count of its polygon's vertices (0 with the fence off); any other
    mission_type: MISSION_ACK UNSUPPORTED (:func:`_unsupported_list`)."""
    if not for_us(c, m):
        c.counters.ignored += 1
        return []
    kind = getattr(m, "mission_type", mav.MAV_MISSION_TYPE_MISSION)
    if kind not in LISTS:
        return _unsupported_list(c, port, m, kind, "download")
    n = len(fence_points(c)) if kind == mav.MAV_MISSION_TYPE_FENCE else 0
    return _reply(port, mav.MAVLink_mission_count_message(m.get_srcSystem(), m.get_srcComponent(), n, kind))


def mission_request(c: Vehicle, port, m) -> list[Outgoing]:
    """MISSION_REQUEST_INT (or the float MISSION_REQUEST) of a fence item: the vertex
    ``seq`` as MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, param1 the vertex count, frame
    MAV_FRAME_GLOBAL, x/y latitude/longitude (degE7 in MISSION_ITEM_INT); a request for
    an item that does not exist (any mission or rally item, or past the fence's) gets
    MISSION_ACK MAV_MISSION_INVALID_SEQUENCE."""
    if not for_us(c, m):
        c.counters.ignored += 1
        return []
    kind = getattr(m, "mission_type", mav.MAV_MISSION_TYPE_MISSION)
    if kind not in LISTS:
        return _unsupported_list(c, port, m, kind, "item request")
    pts = fence_points(c) if kind == mav.MAV_MISSION_TYPE_FENCE else []
    sysid, compid = m.get_srcSystem(), m.get_srcComponent()
    if not 0 <= m.seq < len(pts):
        return _reply(port, mav.MAVLink_mission_ack_message(sysid, compid, mav.MAV_MISSION_INVALID_SEQUENCE, kind))
    lat, lon = pts[m.seq]
    cmd, frame = mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, mav.MAV_FRAME_GLOBAL
    if m.get_type() == "MISSION_REQUEST_INT":
        item = mav.MAVLink_mission_item_int_message(sysid, compid, m.seq, frame, cmd, 0, 1, float(len(pts)),
                                                    0.0, 0.0, 0.0, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                    0.0, kind)
    else:
        item = mav.MAVLink_mission_item_message(sysid, compid, m.seq, frame, cmd, 0, 1, float(len(pts)),
                                                0.0, 0.0, 0.0, lat, lon, 0.0, kind)
    return _reply(port, item)


_UPLOAD_REFUSALS = {
    mav.MAV_MISSION_TYPE_FENCE: (mav.MAV_MISSION_DENIED,
                                 "fence upload refused: the fence is the fleet's [geofence] (scenario), "
                                 "FENCE_* parameters for its limits"),
    mav.MAV_MISSION_TYPE_MISSION: (mav.MAV_MISSION_UNSUPPORTED,
                                   "mission upload refused: no mission is stored; CM waypoints go to the "
                                   "leader as SET_POSITION_TARGET_LOCAL_NED"),
    mav.MAV_MISSION_TYPE_RALLY: (mav.MAV_MISSION_UNSUPPORTED, "rally upload refused: no rally points are stored"),
}


def mission_upload(c: Vehicle, port, m) -> list[Outgoing]:
    """MISSION_COUNT (an upload), MISSION_CLEAR_ALL, or a MISSION_ITEM(_INT) nobody asked
    for: nothing is stored from a ground station, so the answer is MISSION_ACK at once
    (DENIED for the fence, which the fleet's configuration owns; UNSUPPORTED for mission
    and rally items) and a STATUSTEXT with the reason, instead of the ground station's
    retries and timeout. Clearing the (empty) mission or rally list, or uploading 0 items
    to it, is ACCEPTED; MISSION_CLEAR_ALL of MAV_MISSION_TYPE_ALL would clear the fence too
    and is DENIED; any other mission_type (ALL outside a clear, or no MAV_MISSION_TYPE) is
    UNSUPPORTED (:func:`_unsupported_list`)."""
    if not for_us(c, m):
        c.counters.ignored += 1
        return []
    kind = getattr(m, "mission_type", mav.MAV_MISSION_TYPE_MISSION)
    msg_type = m.get_type()
    clear = msg_type == "MISSION_CLEAR_ALL"
    if kind not in LISTS and not (clear and kind == mav.MAV_MISSION_TYPE_ALL):
        return _unsupported_list(c, port, m, kind, "clear" if clear else "upload")
    sysid, compid = m.get_srcSystem(), m.get_srcComponent()
    if kind in (mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_RALLY) and (
            msg_type == "MISSION_CLEAR_ALL" or (msg_type == "MISSION_COUNT" and m.count == 0)):
        return _reply(port, mav.MAVLink_mission_ack_message(sysid, compid, mav.MAV_MISSION_ACCEPTED, kind))
    if kind == mav.MAV_MISSION_TYPE_ALL:  # a clear of every list, the fence's included
        result, why = mav.MAV_MISSION_DENIED, ("fence clear refused: MAV_MISSION_TYPE_ALL would clear the "
                                               "fence too, which is the fleet's [geofence] (scenario)")
    else:
        result, why = _UPLOAD_REFUSALS[kind]
        if clear:
            why = why.replace("upload refused", "clear refused")
    ack = mav.MAVLink_mission_ack_message(sysid, compid, result, kind)
    return _reply(port, ack) + c.status(mav.MAV_SEVERITY_WARNING, why)


def mission_set_current(c: Vehicle, port, m) -> list[Outgoing]:
    """MISSION_SET_CURRENT: no mission is stored, so the answer is MISSION_CURRENT with
    seq 0 of 0 items and MISSION_STATE_NO_MISSION (what the message's sender waits for),
    and a STATUSTEXT saying why nothing changed."""
    if not for_us(c, m):
        c.counters.ignored += 1
        return []
    current = mav.MAVLink_mission_current_message(0, 0, mav.MISSION_STATE_NO_MISSION, 0)
    return _reply(port, current) + c.status(mav.MAV_SEVERITY_WARNING,
                                            f"set current item {m.seq} refused: no mission is stored")


def mission_ack(c: Vehicle, port, m) -> list[Outgoing]:
    """The ground station's MISSION_ACK at the end of a download: nothing to answer."""
    return []


def timesync(c: Vehicle, port, m) -> list[Outgoing]:
    """A TIMESYNC request (tc1 = 0) gets this vehicle's clock in ns and the request's ts1."""
    if m.tc1 != 0 or not for_us(c, m):  # a reply to someone; or (newer dialects) another's request
        c.counters.ignored += 1
        return []
    t = c.clock_s
    now_ns = int(round(t * 1e9)) if t is not None else 0
    return _reply(port, mav.MAVLink_timesync_message(now_ns, m.ts1))


HANDLERS = {"FILE_TRANSFER_PROTOCOL": file_transfer, "MISSION_REQUEST_LIST": mission_request_list,
            "MISSION_REQUEST_INT": mission_request, "MISSION_REQUEST": mission_request, "MISSION_ACK": mission_ack,
            "MISSION_COUNT": mission_upload, "MISSION_CLEAR_ALL": mission_upload, "MISSION_ITEM_INT": mission_upload,
            "MISSION_ITEM": mission_upload, "MISSION_SET_CURRENT": mission_set_current, "TIMESYNC": timesync}
