"""Messages from the radio and the ground-station link: neighbour broadcasts and commands.

``handle(companion, port, msg)`` dispatches one message and returns the replies, sent back
on the port it came from (docs/protocol.md):

* a frame with this vehicle's own sysid: an echo of its own, or another source claiming
  the sysid (:mod:`companion.duplicates`: a STATUSTEXT error); never handled further;
* other vehicles' LOCAL_POSITION_NED / ATTITUDE / HEARTBEAT -> the neighbour table;
  the leader's POSITION_TARGET_LOCAL_NED -> the followers' copy of the formation reference;
  their NAMED_VALUE_INT CFG_VER / CFG_ID, COMMAND_LONG MAV_CMD_USER_1..3, COMMAND_ACK and
  PARAM_VALUE -> the fleet agreement (:mod:`companion.agreement`);
* COMMAND_LONG / COMMAND_INT ARM_DISARM / NAV_TAKEOFF / NAV_LAND, and the connection
  sequence of :mod:`companion.gcs_protocol` -> COMMAND_ACK (UNSUPPORTED otherwise);
* MAVFTP, the mission protocol (downloads; uploads and clears refused), TIMESYNC ->
  :mod:`companion.gcs_protocol`;
* PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET -> PARAM_VALUE (+ STATUSTEXT if refused;
  a read of an index out of range, or of an unknown name with index -1, gets only a
  STATUSTEXT naming it, at most one a second per reason);
  a PARAM_SET of a fleet-wide parameter goes to the fleet agreement (a change for all);
* to the leader: SET_POSITION_TARGET_LOCAL_NED, MANUAL_CONTROL, RC_CHANNELS_OVERRIDE.

Non-finite values in a field that would be used drop the message (counted in
``companion.counters.nan_dropped``); a dropped COMMAND_LONG is answered DENIED, a dropped
SET_POSITION_TARGET_LOCAL_NED gets a STATUSTEXT naming the field (at most one a second per
reason: ``Companion.status_limited``). Finite
values no vehicle can have (a neighbour 10 km away or at 100 m/s, a target beyond
``MAX_RANGE_M``) are refused too (``counters.out_of_range``). A ground station's HEARTBEAT
(MAV_TYPE_GCS) is counted in ``companion.faults.gcs_heartbeats`` for the loss watch (faults.py).

The handlers see a companion through :class:`Vehicle`: its owned states (neighbour table,
reference, flight state, faults, counters) and a few queries.
"""

from __future__ import annotations

import logging
import math

from flightcore import scenario
from flightcore.errors import FormationError, GeofenceError
from mavio.link import MAV_COMP_ID_ONBOARD_COMPUTER, mavlink2 as mav

from . import agreement, gcs_protocol, messages, params
from .checks import plausible_attitude, plausible_position
from .model import FlightState as FS
from .model import GROUND_PORTS, Outgoing, Port
from .vehicle_api import Vehicle

log = logging.getLogger("companion")

FORCE_DISARM_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces a disarm in flight
AIRBORNE_ALT_M = 0.1
MAX_ALTITUDE_M = 1000.0
MAX_RANGE_M = 1000.0  # |x|, |y| of a SET_POSITION_TARGET_LOCAL_NED
MAX_YAW_RAD = 2 * math.pi
RC_CENTRE_US, RC_HALF_US = 1500, 500
INT16_MAX = 32767

_MASK_X = mav.POSITION_TARGET_TYPEMASK_X_IGNORE
_MASK_Y = mav.POSITION_TARGET_TYPEMASK_Y_IGNORE
_MASK_Z = mav.POSITION_TARGET_TYPEMASK_Z_IGNORE
_MASK_YAW = mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE


def _for_me(c: Vehicle, target_system: int, target_component: int | None = None) -> bool:
    if target_system not in (0, c.sysid):
        return False
    return target_component is None or target_component in (0, MAV_COMP_ID_ONBOARD_COMPUTER)


def _neighbour_companion(c: Vehicle, src: int, comp: int) -> bool:
    """Is (``src``, ``comp``) another vehicle's companion of this fleet?"""
    return src != c.sysid and comp == MAV_COMP_ID_ONBOARD_COMPUTER and 1 <= src <= c.neighbours.n


def handle(c: Vehicle, port: Port, msg) -> list[Outgoing]:
    t = msg.get_type()
    src = msg.get_srcSystem()
    if src == c.sysid:  # our own frame echoed back, or another source with our sysid
        c.counters.ignored += 1
        report = c.duplicates.check(msg, c.clock_s)
        return [] if report is None else c.status(mav.MAV_SEVERITY_ERROR, report)
    if _neighbour_companion(c, src, msg.get_srcComponent()):
        if t in _VEHICLE:
            _VEHICLE[t](c, src, msg)
            return []
        fleet = _FLEET.get(t)
        if fleet is not None:
            out = fleet(c, src, msg)
            if out is not None:
                return out
    fn = _GROUND.get(t)
    if fn is None:
        c.counters.ignored += 1
        return []
    return fn(c, port, msg)


# ------------------------------------------------------------------ other vehicles

def _stamp(c: Vehicle) -> float | None:
    """Receive stamp: the companion clock of the last completed step (None before the first).

    Frames drained at a step are stamped with the previous step's time, whether they were
    read between steps or at the step, so a lockstep run does not depend on arrival order.
    """
    return c.clock_s


def _on_position(c, src, m) -> None:
    t = _stamp(c)
    if t is None:
        c.counters.ignored += 1
        return
    _position(c, src, t, m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz)


def _position(c, src, t, time_boot_ms, x, y, z, vx, vy, vz) -> None:
    """Vehicle ``src``'s LOCAL_POSITION_NED, handled at companion time ``t``."""
    if not plausible_position(x, y, z, vx, vy, vz):  # (NaN and infinities fail it: count_implausible tells them apart)
        c.count_implausible((x, y, z, vx, vy, vz))
        return
    c.neighbours.on_position(src, x, y, z, vx, vy, vz, t)
    c.schedule.heard(src, int(time_boot_ms), int(round(t * 1000.0)))  # its slot's phase (ratecontrol.SlotSync)


def _on_attitude(c, src, m) -> None:
    t = _stamp(c)
    if t is None:
        c.counters.ignored += 1
        return
    _attitude(c, src, t, m.yaw, m.yawspeed)


def _attitude(c, src, t, yaw, rate) -> None:
    """Vehicle ``src``'s ATTITUDE yaw and yaw rate, handled at companion time ``t``."""
    if not plausible_attitude(yaw, rate):
        c.count_implausible((yaw, rate))
        return
    c.neighbours.on_attitude(src, yaw, rate, t)


# the broadcasts a companion hears most (every neighbour's, at the broadcast rate), as
# mavio.link.Link.set_direct hands them over: message id -> the fields' values in order
NEIGHBOUR_STATE_IDS = (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE)
_ATT_YAW, _ATT_YAWSPEED = (mav.MAVLink_attitude_message.fieldnames.index(f) for f in ("yaw", "yawspeed"))


# what the neighbours broadcast that a companion has no use for: their map positions and
# battery (for the ground station) and their link-health reports (NAMED_VALUE_INT other than
# the fleet agreement's CFG_VER / CFG_ID), about a sixth of what it hears
SCREENED_IDS = (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mav.MAVLINK_MSG_ID_SYS_STATUS,
                mav.MAVLINK_MSG_ID_NAMED_VALUE_INT)
_NAME_AT = 10 + 8  # a NAMED_VALUE_INT frame's name: after the header, time_boot_ms and value
_AGREEMENT_PREFIX = b"CFG_"


def wanted_from_radio(c: Vehicle, frame: bytes) -> bool:
    """Is this radio frame of :data:`SCREENED_IDS` worth its checks? Not one from a
    neighbour's companion that :func:`handle` would only count as ignored (a map position, a
    battery) or pass over (a link-health report): it is dropped unchecked, counted as
    :func:`handle` would count it. The rest (another source, this vehicle's own sysid, the
    fleet agreement's reports) is checked and handled as any frame."""
    if not _neighbour_companion(c, frame[5], frame[6]):
        return True
    if frame[7] == mav.MAVLINK_MSG_ID_NAMED_VALUE_INT and not frame[8] and not frame[9]:
        return frame[_NAME_AT:_NAME_AT + len(_AGREEMENT_PREFIX)] == _AGREEMENT_PREFIX
    c.counters.ignored += 1
    return False


def take_neighbour_state(c: Vehicle, msgid: int, src: int, comp: int, v) -> bool:
    """What :func:`handle` does with another vehicle's LOCAL_POSITION_NED or ATTITUDE,
    from its fields' values ``v`` (declared order), without a message object; False (not
    handled: give :func:`handle` the message) for anything else it would do: a frame with
    this vehicle's sysid, a source that is no vehicle of the fleet's companions, or one
    heard before the first step."""
    if not _neighbour_companion(c, src, comp):
        return False
    t = _stamp(c)
    if t is None:
        return False
    if msgid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        _position(c, src, t, *v)
    elif msgid == mav.MAVLINK_MSG_ID_ATTITUDE:
        _attitude(c, src, t, v[_ATT_YAW], v[_ATT_YAWSPEED])
    else:
        return False
    return True


def _on_heartbeat(c, src, m) -> None:
    armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    c.neighbours.on_heartbeat(src, armed and m.custom_mode == FS.FLYING)


def _on_target(c, src, m) -> None:
    """The leader's own target carries the formation reference (CM, altitude, heading) to
    the followers; it is taken only while the leader flies the formation, so a landing
    leader's descending target does not bring the followers down."""
    if src != c.acting_leader or not c.neighbours.participating(src):
        return
    if m.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
        c.counters.ignored += 1
        return
    if not all(math.isfinite(v) for v in (m.x, m.y, m.z, m.yaw)):
        c.counters.nan_dropped += 1
        return
    if not plausible_position(m.x, m.y, m.z, 0.0, 0.0, 0.0) or abs(m.yaw) > MAX_YAW_RAD:
        c.counters.out_of_range += 1
        return
    c.ref.leader_broadcast(src, m.x, m.y, m.z, m.yaw)


_VEHICLE = {"LOCAL_POSITION_NED": _on_position, "ATTITUDE": _on_attitude, "HEARTBEAT": _on_heartbeat,
            "POSITION_TARGET_LOCAL_NED": _on_target}


# ------------------------------------------------------------------ the fleet agreement (agreement.py)

def _name(m) -> str:
    return messages.text_field(m.name)


def _on_named_value(c, src, m):
    name = _name(m)
    if name in ("CFG_VER", "CFG_ID"):
        c.agreement.on_report(src, name, m.value, m.time_boot_ms, c.clock_s)
    return []  # other reports of other vehicles (link health) are the ground station's


def _on_fleet_command(c, src, m):
    if m.command not in agreement.COMMANDS:
        return None  # handled as any COMMAND_LONG
    return c.agreement.on_command(c, src, m)


def _on_fleet_ack(c, src, m):
    return c.agreement.on_ack(c, src, m)


def _on_fleet_param(c, src, m):
    c.agreement.on_param_value(src, m)
    return []


_FLEET = {"NAMED_VALUE_INT": _on_named_value, "COMMAND_LONG": _on_fleet_command, "COMMAND_ACK": _on_fleet_ack,
          "PARAM_VALUE": _on_fleet_param}


# ------------------------------------------------------------------ commands

def _command_long(c, port, m):
    if not _for_me(c, m.target_system, m.target_component):
        c.counters.ignored += 1
        return []
    c.counters.commands += 1
    out = []
    result, why, extra = mav.MAV_RESULT_UNSUPPORTED, None, []
    cmd = m.command
    if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
        result, why, notes = _arm_disarm(c, m)
        out += notes
    elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
        result, why = _takeoff(c, m)
    elif cmd == mav.MAV_CMD_NAV_LAND:
        result, why = _land(c)
    else:
        known = gcs_protocol.command(c, m)  # the connection sequence (REQUEST_MESSAGE, ...)
        if known is not None:
            result, why, extra = known
        else:  # only the ACK: ground stations probe many commands, the radio is shared
            log.debug("vehicle %d: command %d unsupported", c.sysid, cmd)
    if why:
        out += c.status(mav.MAV_SEVERITY_WARNING, why)
    out.append(Outgoing(port, messages.command_ack(cmd, result, m.get_srcSystem(), m.get_srcComponent())))
    return out + [Outgoing(port, x) for x in extra]


class _IntAsLong:
    """A COMMAND_INT read as the COMMAND_LONG it stands for (x, y, z -> param5..7)."""

    def __init__(self, m):
        self._m = m
        self.param5, self.param6, self.param7 = float(m.x), float(m.y), float(m.z)

    def __getattr__(self, name):
        return getattr(self._m, name)


def _command_int(c, port, m):
    """COMMAND_INT: the same commands and answers as COMMAND_LONG (every one gets its ACK)."""
    return _command_long(c, port, _IntAsLong(m))


def _airborne(c) -> bool:
    s = c.state
    return c.clock_s is not None and (s[2] > AIRBORNE_ALT_M or abs(s[8]) > 0.2)


def _arm_disarm(c, m):
    """ARM_DISARM: (result, why refused, STATUSTEXTs). A disarm while airborne is refused
    unless forced (param2 = FORCE_DISARM_MAGIC, the kill switch): then the motors stop at
    once, whatever the flight state, a CRITICAL STATUSTEXT says so (once), and every forced
    disarm is answered with a HEARTBEAT on the radio and GCS links besides the ACK."""
    if not (math.isfinite(m.param1) and math.isfinite(m.param2)):
        c.counters.nan_dropped += 1
        return mav.MAV_RESULT_DENIED, "ARM_DISARM refused: param1/param2 not finite", []
    if m.param1 == 1.0:
        if c.flight.state == FS.DISARMED:
            c.flight.set(FS.ARMED)
        return mav.MAV_RESULT_ACCEPTED, None, []
    if m.param1 == 0.0:
        forced = int(m.param2) == FORCE_DISARM_MAGIC
        airborne = c.flight.state in (FS.FLYING, FS.LANDING) and _airborne(c)
        if airborne and not forced:
            return (mav.MAV_RESULT_DENIED,
                    f"disarm refused: airborne; land first or force (param2={FORCE_DISARM_MAGIC})", [])
        was = c.flight.state
        c.flight.set(FS.DISARMED)
        if not forced:
            return mav.MAV_RESULT_ACCEPTED, None, []
        # a kill: the disarmed HEARTBEAT goes at once, with every copy (the console sends it
        # until a HEARTBEAT shows the vehicle disarmed: one lost on the radio costs a round, not 1 s)
        beat = [o for o in c.heartbeats() if o.port in GROUND_PORTS]
        if was == FS.DISARMED:  # said once
            return mav.MAV_RESULT_ACCEPTED, None, beat
        alt = f" at {float(c.state[2]):.2f} m" if c.clock_s is not None else ""
        return mav.MAV_RESULT_ACCEPTED, None, c.status(
            mav.MAV_SEVERITY_CRITICAL,
            f"forced disarm by {m.get_srcSystem()}/{m.get_srcComponent()}: motors off{alt} ({was.name})") + beat
    return mav.MAV_RESULT_DENIED, f"ARM_DISARM param1={m.param1:g} must be 1 (arm) or 0 (disarm)", []


def _takeoff(c, m):
    alt = m.param7
    if not math.isfinite(alt):
        c.counters.nan_dropped += 1
        return mav.MAV_RESULT_DENIED, "takeoff refused: param7 (altitude) not finite"
    if not (0.0 <= alt <= MAX_ALTITUDE_M):
        return (mav.MAV_RESULT_DENIED,
                f"takeoff refused: altitude {alt:g} m not in [0, {MAX_ALTITUDE_M:g}] (0: scenario)")
    if c.flight.state == FS.DISARMED:
        return mav.MAV_RESULT_DENIED, "takeoff refused: disarmed, arm first"
    if c.battery.critical and c.flight.state != FS.FLYING:
        return mav.MAV_RESULT_DENIED, f"takeoff refused: battery critical ({c.battery.remaining_pct}%)"
    if alt > 0.0:
        cur = c.reference()
        why = fence_refusal(c, cur.x, cur.y, alt)
        if why is not None:
            c.counters.fence_refused += 1
            return mav.MAV_RESULT_DENIED, f"takeoff refused: {why}"
        c.ref.set_alt(alt)
    c.flight.set(FS.FLYING)
    return mav.MAV_RESULT_ACCEPTED, None


def _land(c):
    if c.flight.state == FS.DISARMED:
        return mav.MAV_RESULT_DENIED, "land refused: disarmed (already on the ground)"
    if c.flight.state == FS.ARMED:
        c.flight.set(FS.DISARMED)
    elif c.flight.state == FS.FLYING:
        talt = c.own_target()[2]
        c.flight.begin_landing(min(talt, float(c.state[2])) if c.clock_s is not None else talt)
    return mav.MAV_RESULT_ACCEPTED, None


# ------------------------------------------------------------------ parameters

def _param_value(c, index: int):
    return params.value_message(c.setup, index)


def _param_request_list(c, port, m):
    if not _for_me(c, m.target_system, m.target_component):
        c.counters.ignored += 1
        return []
    if port == Port.RADIO and c.clock_s is not None:  # paced by the control steps
        c.param_stream.request_all(port)
        return []
    return [Outgoing(port, _param_value(c, k)) for k in range(params.count())]


def _param_request_read(c, port, m):
    if not _for_me(c, m.target_system, m.target_component):
        c.counters.ignored += 1
        return []
    # the parameter protocol: param_index -1 reads by name, any other index by index (the name ignored)
    n = params.count()
    if m.param_index != -1:
        if 0 <= m.param_index < n:
            return [Outgoing(port, _param_value(c, m.param_index))]
        c.counters.params_refused += 1
        return c.status_limited("param-read-index", mav.MAV_SEVERITY_WARNING,
                                f"PARAM_REQUEST_READ index {m.param_index} refused: not in 0..{n - 1}")
    name = messages.text_field(m.param_id)
    index = params.find(name)
    if index is None:
        c.counters.params_refused += 1
        return c.status_limited("param-read-name", mav.MAV_SEVERITY_WARNING,
                                f"PARAM_REQUEST_READ {name!r} refused: unknown parameter")
    return [Outgoing(port, _param_value(c, index))]


def _param_set(c, port, m):
    if not _for_me(c, m.target_system, m.target_component):
        c.counters.ignored += 1
        return []
    index = params.find(m.param_id)
    if index is None:
        c.counters.params_refused += 1
        return c.status_limited("param-set-name", mav.MAV_SEVERITY_WARNING,
                                f"PARAM_SET {m.param_id!r} refused: unknown parameter")
    if m.param_type != mav.MAV_PARAM_TYPE_REAL32:  # every parameter is a float (the PARAM_VALUEs say so)
        c.counters.params_refused += 1
        return [Outgoing(port, _param_value(c, index))] + c.status(
            mav.MAV_SEVERITY_WARNING, f"{params.PARAMS[index].name} refused: param_type {m.param_type} is not REAL32")
    if params.PARAMS[index].fleet:  # one change for the whole fleet, or none
        return c.agreement.on_param_set(c, port, m, index)
    try:
        new = params.apply(c.setup, index, m.param_value)
        c.install(new)
    except (params.ParamRefused, FormationError) as exc:
        c.counters.params_refused += 1
        if not math.isfinite(m.param_value):
            c.counters.nan_dropped += 1
        return [Outgoing(port, _param_value(c, index))] + c.status(
            mav.MAV_SEVERITY_WARNING, f"{params.PARAMS[index].name} refused: {exc}")
    name = params.PARAMS[index].name
    if name == "FORM_ALT":
        c.ref.set_alt(None)  # the new formation altitude takes effect
    log.info("vehicle %d: %s = %g", c.sysid, name, params.value(c.setup, index))
    return [Outgoing(port, _param_value(c, index))]


# ------------------------------------------------------------------ leader inputs

def fence_refusal(c, x: float, y: float, alt: float) -> str | None:
    """Why a CM reference (x, y) m at altitude ``alt`` m would take the CM or a slot about
    it out of the geofence (``[geofence]``, with its margin), or None (also with it off)."""
    try:
        scenario.check_geofence(c.setup.scenario.geofence, c.setup.mission.slots, [0.0], [x], [y], [alt])
    except GeofenceError as exc:
        return str(exc).replace("reference at t=0 s: ", "")
    return None


def _set_position_target(c, port, m):
    if not _for_me(c, m.target_system, m.target_component):
        c.counters.ignored += 1
        return []
    if not c.is_leader:
        c.counters.ignored += 1
        if m.target_system == 0:
            return []
        return c.status(mav.MAV_SEVERITY_WARNING,
                        f"vehicle {c.sysid} is not the leader ({c.leader_sysid}): target ignored")
    if m.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
        return c.status(mav.MAV_SEVERITY_WARNING,
                        f"SET_POSITION_TARGET frame {m.coordinate_frame} refused: only LOCAL_NED (1)")
    mask = m.type_mask
    used = {"x": not mask & _MASK_X, "y": not mask & _MASK_Y, "z": not mask & _MASK_Z, "yaw": not mask & _MASK_YAW}
    bad = [k for k, on in used.items() if on and not math.isfinite(getattr(m, k))]
    if bad:
        c.counters.nan_dropped += 1
        return c.status_limited(f"target-{bad[0]}-nonfinite", mav.MAV_SEVERITY_WARNING,
                                f"SET_POSITION_TARGET {bad[0]}={getattr(m, bad[0])} not finite: refused")
    far = [k for k in ("x", "y") if used[k] and abs(getattr(m, k)) > MAX_RANGE_M]
    if far or (used["yaw"] and abs(m.yaw) > MAX_YAW_RAD):
        c.counters.out_of_range += 1
        what = f"{far[0]}={getattr(m, far[0]):g} beyond {MAX_RANGE_M:g} m" if far else f"yaw={m.yaw:g} beyond 2 pi"
        return c.status(mav.MAV_SEVERITY_WARNING, f"SET_POSITION_TARGET {what}: refused")
    if used["z"] and not (0.0 < -m.z <= MAX_ALTITUDE_M):
        return c.status(mav.MAV_SEVERITY_WARNING,
                        f"SET_POSITION_TARGET z={m.z:g} refused: altitude -z must be in (0, {MAX_ALTITUDE_M:g}] m")
    cur = c.reference()
    why = fence_refusal(c, m.x if used["x"] else cur.x, m.y if used["y"] else cur.y,
                        -m.z if used["z"] else cur.alt)
    if why is not None:
        c.counters.fence_refused += 1
        return c.status(mav.MAV_SEVERITY_WARNING, f"SET_POSITION_TARGET refused: {why}")
    c.ref.set_target(cur, x=m.x if used["x"] else None, y=m.y if used["y"] else None,
                     alt=-m.z if used["z"] else None, yaw=m.yaw if used["yaw"] else None)
    log.info("vehicle %d: reference set to %s", c.sysid, c.reference())
    return c.target_messages()


def _heartbeat(c, port, m):
    """A ground station's HEARTBEAT (anything else that is not a vehicle is ignored)."""
    if m.type == mav.MAV_TYPE_GCS:
        c.faults.gcs_heartbeats += 1
    else:
        c.counters.ignored += 1
    return []


def _stick_input(c, r: float) -> None:
    c.ref.stick_input(r, c.clock_s if c.clock_s is not None else 0.0)


def _manual_control(c, port, m):
    if m.target != c.sysid or not c.is_leader or m.r == INT16_MAX:  # INT16_MAX: axis not used
        c.counters.ignored += 1
        return []
    _stick_input(c, float(m.r))
    return []


def _rc_override(c, port, m):
    if not _for_me(c, m.target_system, m.target_component) or not c.is_leader:
        c.counters.ignored += 1
        return []
    ch = m.chan4_raw
    if ch in (0, 65535):  # 0 / UINT16_MAX: channel released or not overridden
        _stick_input(c, 0.0)
        return []
    ch = max(RC_CENTRE_US - RC_HALF_US, min(RC_CENTRE_US + RC_HALF_US, ch))
    _stick_input(c, (ch - RC_CENTRE_US) * 1000.0 / RC_HALF_US)
    return []


_GROUND = {
    "COMMAND_LONG": _command_long,
    "PARAM_REQUEST_LIST": _param_request_list,
    "PARAM_REQUEST_READ": _param_request_read,
    "PARAM_SET": _param_set,
    "SET_POSITION_TARGET_LOCAL_NED": _set_position_target,
    "MANUAL_CONTROL": _manual_control,
    "RC_CHANNELS_OVERRIDE": _rc_override,
    "HEARTBEAT": _heartbeat,
    "COMMAND_INT": _command_int,
    **gcs_protocol.HANDLERS,
}
