"""FleetModel: what the console knows about every vehicle, fed with (receive time, message).

No UI and no link here: :meth:`FleetModel.ingest` takes a decoded pymavlink message and the
time it was received (seconds on the caller's clock: wall time live, tlog time in a replay)
and updates plain dataclasses the widgets read. Positions are shown in the paper's frame
(x north, y east, z up = altitude): every NED value is converted with
:mod:`flightcore.frames` on the way in.

Per vehicle (sysid 1..250): role from the leader's sysid, armed / flight mode from
HEARTBEAT (``custom_mode`` is the companion's flight state, docs/protocol.md), failsafe from
HEARTBEAT ``system_status`` CRITICAL / EMERGENCY, position from LOCAL_POSITION_NED, heading
and tilt from ATTITUDE, the active target (slot + CM reference) from
POSITION_TARGET_LOCAL_NED, link quality from sequence-number gaps, parameter echoes from
PARAM_VALUE, the formation configuration id from NAMED_VALUE_INT CFG_VER + CFG_ID (a vehicle
whose hash is not the majority's for ``CONFIG_GRACE_S`` is *odd*: the fleet table marks it and
the event log says when the fleet splits and agrees again; docs/protocol.md, Fleet
configuration; the grace applies only while the hash is that of a change overheard, a PROPOSE
or COMMIT: a vehicle restarted with other settings is odd at its first report). SYS_STATUS (the battery
the vehicle relays from its flight controller: percent, volts, amps, and whether it counts as
low or critical against the vehicle's ``BATT_LOW_PCT`` / ``BATT_CRIT_PCT``, as its
PARAM_VALUEs give them, else the defaults; :meth:`FleetModel.battery_level`). STATUSTEXT
(chunks reassembled) and COMMAND_ACK go to the event log; the
radio's RADIO_STATUS (sysid 51) is kept as is, and so is the wind the simulator applies to
each vehicle (WIND_COV from its simulated flight controller, compid 1, docs/protocol.md),
which neither counts as hearing the vehicle nor enters its link statistics. Coordination
and CM error are sampled on the
fleet's simulated clock (``time_boot_ms``) for the plots.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from flightcore import fleetconfig, frames, metrics
from flightcore.battery import BatteryConfig, level
from mavio.link import GCS_SYSID, RADIO_SYSID, mavlink2 as mav

from .linkstats import LinkStats, SourceWatch

MODE_NAMES = {0: "DISARMED", 1: "ARMED", 2: "FLYING", 3: "LANDING"}  # companion FlightState
FAILSAFE_STATES = (mav.MAV_STATE_CRITICAL, mav.MAV_STATE_EMERGENCY)
COMMAND_NAMES = {mav.MAV_CMD_COMPONENT_ARM_DISARM: "ARM_DISARM", mav.MAV_CMD_NAV_TAKEOFF: "TAKEOFF",
                 mav.MAV_CMD_NAV_LAND: "LAND"}
SEVERITY_NAMES = {k: v.name.replace("MAV_SEVERITY_", "") for k, v in mav.enums["MAV_SEVERITY"].items()}
STATUSTEXT_CHARS = 50
MAX_VEHICLE_SYSID = 250
SIM_CLOCK_RESET_S = 5.0  # a simulated clock jumping back this much starts a new run
CONFIG_GRACE_S = 2.0  # fleet seconds a vehicle may differ while a change it or the majority flies is on its way
CONFIG_STALE_S = 3.5  # a configuration id heard longer ago than this does not count
BATTERY_DEFAULTS = BatteryConfig()  # thresholds of a vehicle whose parameters were not read
CONFIG_COMMANDS = {31010: "proposes", 31011: "commits", 31012: "aborts"}  # MAV_CMD_USER_1..3 (companion/agreement.py)


def _result_name(result: int) -> str:
    e = mav.enums["MAV_RESULT"].get(result)
    return e.name.replace("MAV_RESULT_", "") if e else str(result)


@dataclass
class Vehicle:
    """One vehicle as last heard. Positions (x, y, alt) in metres, paper frame; angles rad."""

    sysid: int
    role: str = "follower"
    armed: bool | None = None
    mode: str = "?"
    system_status: int | None = None
    position: tuple[float, float, float] | None = None
    velocity: tuple[float, float, float] | None = None
    heading: float | None = None
    tilt: float | None = None
    attitude: tuple[float, float, float, float, float, float] | None = None  # roll, pitch, yaw, their rates
    target: tuple[float, float, float, float] | None = None  # x, y, alt, yaw
    first_heard_s: float = 0.0
    last_heard_s: float = 0.0
    heartbeat_s: float | None = None  # receive time of its last HEARTBEAT
    beats: deque = field(default_factory=lambda: deque(maxlen=16))  # (receive time, armed) of its last HEARTBEATs
    duplicate: str | None = None  # two sources claim this sysid: what tells them apart (linkstats.SourceWatch)
    time_boot_s: float | None = None
    params: dict = field(default_factory=dict)
    counters: dict = field(default_factory=dict)  # NAMED_VALUE_INT drop counters (docs/protocol.md)
    config: tuple[int, int] | None = None  # (version, hash) of its formation configuration
    config_heard_s: float | None = None  # receive time of its last id
    config_since_t: float | None = None  # fleet time (time_boot_ms) it first reported this hash
    config_t: float | None = None  # fleet time of its last id
    odd: bool = False  # its configuration is not the fleet's majority one
    battery_pct: int | None = None  # SYS_STATUS.battery_remaining (None: unknown)
    battery_v: float | None = None  # SYS_STATUS.voltage_battery, V
    battery_a: float | None = None  # SYS_STATUS.current_battery, A
    battery_unhealthy: bool = False  # the battery sensor present and not healthy (the vehicle says critical)

    @property
    def config_text(self) -> str:
        return "-" if self.config is None else fleetconfig.id_text(*self.config)

    @property
    def drops(self) -> int | None:
        """Frames and values this vehicle refused (signing + malformed + bad values), or None."""
        keys = ("SIG_DROP", "BAD_FRM", "VAL_DROP")
        if not any(k in self.counters for k in keys):
            return None
        return sum(int(self.counters.get(k, 0)) for k in keys)

    @property
    def failsafe(self) -> bool:
        return self.system_status in FAILSAFE_STATES


@dataclass(frozen=True)
class Event:
    """One line of the event log. ``kind``: status, ack, param, gcs, info."""

    t_s: float
    sysid: int
    kind: str
    severity: int
    text: str


@dataclass
class ParamRequest:
    """A PARAM_SET the console sent and what became of it."""

    sysid: int
    name: str
    value: float
    sent_s: float
    status: str = "pending"  # pending, accepted, refused
    echo: float | None = None
    reason: str = ""
    fleet: bool = False  # one PARAM_SET to target_system 0: a fleet-wide change (companion/agreement.py)
    retry: bool = False  # a fleet-wide change the companions aborted for a silence: send it again


@dataclass(frozen=True)
class WindReport:
    """WIND_COV of one vehicle: the wind the simulator applies to it, m/s, paper frame
    (x north, y east, z up), its gusts' standard deviation, and when it was received."""

    x: float
    y: float
    z: float
    gust_std: float
    t_s: float

    @property
    def speed(self) -> float:
        """Horizontal speed, m/s."""
        return math.hypot(self.x, self.y)

    @property
    def from_deg(self) -> float:
        """Where it blows from, degrees clockwise from north (0 = from the north)."""
        return math.degrees(math.atan2(-self.y, -self.x)) % 360.0


@dataclass
class RadioInfo:
    """The ground station's own radio as reported in RADIO_STATUS (docs/radio.md)."""

    rssi: int = 255
    remrssi: int = 255
    txbuf: int = 100
    rxerrors: int = 0
    t_s: float | None = None


class Series:
    """Bounded, aligned time series for the plots: t (sim s), errors (m), headings (rad)."""

    def __init__(self, maxlen: int):
        self.maxlen = maxlen
        self.t: deque = deque(maxlen=maxlen)
        self.coordination_m: deque = deque(maxlen=maxlen)
        self.cm_error_m: deque = deque(maxlen=maxlen)
        self.heading: dict[int, deque] = {}

    def append(self, t: float, coord: float, cm: float, headings: dict[int, float]) -> None:
        self.t.append(t)
        self.coordination_m.append(coord)
        self.cm_error_m.append(cm)
        for sysid, yaw in headings.items():
            d = self.heading.get(sysid)
            if d is None:  # a newcomer's history starts with NaN for the samples before it
                d = self.heading[sysid] = deque([math.nan] * (len(self.t) - 1), maxlen=self.maxlen)
            d.append(yaw)
        for sysid, d in self.heading.items():
            if sysid not in headings:
                d.append(math.nan)

    def __len__(self) -> int:
        return len(self.t)


class FleetModel:
    """Everything the console shows, updated message by message.

    ``leader_sysid``: the scenario's leader (a LEADER_SYSID echo updates it).
    ``slots_xy``: (N, 2) scenario slots used for the coordination error until targets arrive.
    ``sample_period_s``: simulated seconds between plot samples; ``history`` samples are kept.
    """

    def __init__(self, leader_sysid: int = 1, slots_xy: np.ndarray | None = None,
                 sample_period_s: float = 0.2, history: int = 600, max_events: int = 500):
        self.leader_sysid = leader_sysid
        self.slots_xy = None if slots_xy is None else np.asarray(slots_xy, dtype=float)
        self.fence_xy: list[tuple[float, float]] | None = None  # the [geofence] polygon (m) when on, for the map
        self.sample_period_s = sample_period_s
        self.history = history
        self.max_events = max_events
        self.clear()

    def clear(self) -> None:
        """Forget everything heard (a replay seeking backwards starts again from here)."""
        self.vehicles: dict[int, Vehicle] = {}
        self.links = LinkStats()
        self.sources: dict[tuple[int, int], SourceWatch] = {}  # (sysid, compid) -> one sender or two?
        self.events: deque[Event] = deque(maxlen=self.max_events)
        self.params: dict[tuple[int, str], ParamRequest] = {}
        self.acks: dict[tuple[int, int], tuple[int, float]] = {}  # (sysid, command) -> (result, t)
        self.radio = RadioInfo()
        self.wind: dict[int, WindReport] = {}  # sysid -> the simulator's last WIND_COV
        self.series = Series(self.history)
        self.sim_time_s: float | None = None
        self.messages = 0
        self.last_rx_s: float | None = None
        self._next_sample_s: float | None = None
        self._chunks: dict[tuple[int, int], list[str]] = {}
        self._cfg_ver: dict[int, tuple[int, int]] = {}
        self.param_names: dict[int, str] = {}  # param_index -> name, from the PARAM_VALUEs heard
        self.changes: dict[int, tuple[int, float]] = {}  # hash -> (param_index, value) of a change overheard
        self._cfg_seen: set = set()
        self.config_majority: int | None = None  # the hash most live vehicles fly
        self._majority_since = 0.0  # fleet time config_majority became what it is
        self.config_split = False
        self.revision = 0  # bumped by every ingested message: widgets redraw only on change
        self.events_total = 0  # events ever appended (the log shows those it has not yet)
        self.epoch = getattr(self, "epoch", -1) + 1  # bumped by clear()
        self.t0_s: float | None = None  # receive time of the first message

    # ------------------------------------------------------------------ queries
    def sorted_vehicles(self) -> list[Vehicle]:
        return [self.vehicles[k] for k in sorted(self.vehicles)]

    def age_s(self, sysid: int, now_s: float) -> float:
        return max(0.0, now_s - self.vehicles[sysid].last_heard_s)

    def is_stale(self, sysid: int, now_s: float, limit_s: float = 2.0) -> bool:
        return self.age_s(sysid, now_s) > limit_s

    def link_quality(self, sysid: int) -> float | None:
        return self.links.quality(sysid)

    def wind_summary(self, now_s: float, limit_s: float = 3.0) -> str | None:
        """One line on the wind the simulator applies (reports at most ``limit_s`` old): the
        mean over the vehicles, where it blows from, and the spread of the vehicles'
        speeds; None without recent reports."""
        ws = [w for w in self.wind.values() if now_s - w.t_s <= limit_s]
        if not ws:
            return None
        mx, my = float(np.mean([w.x for w in ws])), float(np.mean([w.y for w in ws]))
        mean = WindReport(mx, my, float(np.mean([w.z for w in ws])), ws[0].gust_std, now_s)
        sp = [w.speed for w in ws]
        text = f"wind (sim) {mean.speed:.1f} m/s from {mean.from_deg:03.0f}\N{DEGREE SIGN}"
        if len(ws) > 1:
            text += f", vehicles {min(sp):.1f}-{max(sp):.1f}"
        if abs(mean.z) >= 0.05:
            text += f", vertical {mean.z:+.1f}"
        return text + f", gusts {mean.gust_std:.1f} (1-sd)"

    def leader(self) -> Vehicle | None:
        return self.vehicles.get(self.leader_sysid)

    def cm_reference(self) -> tuple[float, float] | None:
        """Mean of the vehicles' targets (their slots are centred on the CM reference)."""
        tg = [v.target for v in self.vehicles.values() if v.target is not None]
        if not tg:
            return None
        return float(np.mean([t[0] for t in tg])), float(np.mean([t[1] for t in tg]))

    def centre_of_mass(self) -> tuple[float, float] | None:
        ps = [v.position for v in self.vehicles.values() if v.position is not None]
        if not ps:
            return None
        return float(np.mean([p[0] for p in ps])), float(np.mean([p[1] for p in ps]))

    def states(self, n: int) -> np.ndarray | None:
        """(n, 12) paper-frame states of vehicles 1..n as last heard (layout of
        :mod:`flightcore.law`; body rates taken as Euler rates, attitude 0 until an ATTITUDE),
        or None unless every one of them has reported its position and velocity."""
        out = np.zeros((n, 12))
        for i in range(n):
            v = self.vehicles.get(i + 1)
            if v is None or v.position is None or v.velocity is None:
                return None
            out[i, 0:3], out[i, 6:9] = v.position, v.velocity
            if v.attitude is not None:
                out[i, 3:6], out[i, 9:12] = v.attitude[0:3], v.attitude[3:6]
        return out if np.all(np.isfinite(out)) else None

    def errors(self) -> tuple[float, float]:
        """(coordination error m, CM error m) now; NaN where unknown."""
        vs = [v for v in self.sorted_vehicles() if v.position is not None]
        if len(vs) < 1:
            return math.nan, math.nan
        pos = np.array([v.position[:2] for v in vs if v.position is not None])
        targets = [v.target[:2] for v in vs if v.target is not None]
        if len(targets) == len(vs):
            slots = np.array(targets)
            cm_err = float(np.hypot(*(pos.mean(axis=0) - slots.mean(axis=0))))
        elif self.slots_xy is not None and all(v.sysid <= len(self.slots_xy) for v in vs):
            slots = self.slots_xy[[v.sysid - 1 for v in vs]]
            cm_err = math.nan
        else:
            return math.nan, math.nan
        coord = float(metrics.coordination_error(pos, slots)) if len(vs) > 1 else 0.0
        return coord, cm_err

    # ------------------------------------------------------------------ commands sent
    def expect_param(self, sysid: int, name: str, value: float, t_s: float, fleet: bool = False) -> None:
        self.params[(sysid, name)] = ParamRequest(sysid, name, float(value), t_s, fleet=fleet)

    def log(self, t_s: float, text: str, sysid: int = GCS_SYSID, kind: str = "gcs",
            severity: int = mav.MAV_SEVERITY_INFO) -> None:
        if self.t0_s is None:
            self.t0_s = t_s
        self._event(Event(t_s, sysid, kind, severity, text))

    def _event(self, ev: Event) -> None:
        self.events.append(ev)
        self.events_total += 1
        self.revision += 1

    def new_events(self, seen_total: int) -> list[Event]:
        """Events appended after the first ``seen_total`` (at most the ones still kept)."""
        k = min(len(self.events), self.events_total - seen_total)
        return list(self.events)[len(self.events) - k:] if k > 0 else []

    def battery_level(self, v: Vehicle) -> int:
        """0 ok (or unknown), 1 low, 2 critical: ``v``'s charge against its own thresholds
        (its PARAM_VALUEs of BATT_LOW_PCT / BATT_CRIT_PCT, else the defaults); critical too
        when its SYS_STATUS says the battery is unhealthy."""
        if v.battery_unhealthy:
            return 2
        if v.battery_pct is None:
            return 0
        low = v.params.get("BATT_LOW_PCT", BATTERY_DEFAULTS.low_pct)
        crit = v.params.get("BATT_CRIT_PCT", BATTERY_DEFAULTS.critical_pct)
        return level(float(v.battery_pct), low, crit)

    # ------------------------------------------------------------------ ingest
    def ingest_many(self, items) -> None:
        for t_s, msg in items:
            self.ingest(msg, t_s)

    def ingest(self, msg, t_s: float) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        self.messages += 1
        self.revision += 1
        self.last_rx_s = t_s
        if self.t0_s is None:
            self.t0_s = t_s
        if sysid == RADIO_SYSID and kind == "RADIO_STATUS":
            self.radio = RadioInfo(msg.rssi, msg.remrssi, msg.txbuf, msg.rxerrors, t_s)
            return
        if sysid == RADIO_SYSID and kind == "STATUSTEXT":  # the radio's own (a duplicate sysid, its tlog): no vehicle
            self._statustext(sysid, msg, t_s)
            return
        if kind == "WIND_COV" and 1 <= sysid <= MAX_VEHICLE_SYSID:  # the simulator, not the vehicle
            vals = (msg.wind_x, msg.wind_y, msg.wind_z, msg.var_horiz)
            if all(math.isfinite(x) and abs(x) < 1000 for x in vals):
                self.wind[sysid] = WindReport(msg.wind_x, msg.wind_y, -msg.wind_z, msg.var_horiz, t_s)
            return
        if sysid == GCS_SYSID:  # our own commands, seen when replaying a console tlog
            if kind not in ("HEARTBEAT", "MANUAL_CONTROL"):
                self.log(t_s, f"sent {_describe_sent(msg)}")
            return
        if not 1 <= sysid <= MAX_VEHICLE_SYSID:
            return
        self.links.on_frame(sysid, compid, msg.get_seq())
        v = self.vehicles.get(sysid)
        if v is None:
            v = self.vehicles[sysid] = Vehicle(sysid, role=self._role(sysid), first_heard_s=t_s)
        v.last_heard_s = t_s
        self._watch_source(v, compid, msg, kind, t_s)
        handler = _HANDLERS.get(kind)
        if handler is not None:
            handler(self, v, msg, t_s)

    def _watch_source(self, v: Vehicle, compid: int, msg, kind: str, t_s: float) -> None:
        """Two senders with one (sysid, compid) (linkstats.SourceWatch): mark the vehicle
        and log what tells them apart, once when it starts and once when it ends."""
        w = self.sources.get((v.sysid, compid))
        if w is None:
            w = self.sources[(v.sysid, compid)] = SourceWatch()
        was = w.duplicate
        stream = w.on_frame(msg.get_seq(), t_s, msg.get_msgbuf())
        tb = getattr(msg, "time_boot_ms", None)
        if tb is not None:
            w.on_clock(stream, msg.get_msgId(), int(tb), t_s)
        elif kind == "HEARTBEAT":
            armed = "ARMED" if msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED else "safe"
            stream.mode = f"{armed}/{MODE_NAMES.get(msg.custom_mode, str(msg.custom_mode))} " \
                          f"{_state_name(msg.system_status)}"
        if w.duplicate and not was:
            v.duplicate = f"compid {compid}: {w.evidence()}"
            self.log(t_s, f"vehicle {v.sysid}: DUPLICATE SYSID, two sources send as {v.sysid}/{compid}: "
                          f"{w.evidence()}", v.sysid, "duplicate", mav.MAV_SEVERITY_ERROR)
        elif was and not w.duplicate:
            v.duplicate = None
            self.log(t_s, f"vehicle {v.sysid}: one source again on {v.sysid}/{compid}", v.sysid, "duplicate",
                     mav.MAV_SEVERITY_NOTICE)
        elif w.duplicate:
            v.duplicate = f"compid {compid}: {w.evidence()}"

    def _role(self, sysid: int) -> str:
        return "leader" if sysid == self.leader_sysid else "follower"

    def set_leader(self, sysid: int) -> None:
        self.leader_sysid = sysid
        for v in self.vehicles.values():
            v.role = self._role(v.sysid)

    def _clock(self, v: Vehicle, time_boot_ms: int, t_s: float) -> None:
        tb = time_boot_ms / 1000.0
        v.time_boot_s = tb
        if v.sysid != self.leader_sysid and self.leader_sysid in self.vehicles:
            return  # the leader's clock drives the plots once it is heard
        if self.sim_time_s is not None and tb < self.sim_time_s - SIM_CLOCK_RESET_S:
            self.series = Series(self.history)  # a new run: the clock went back
            self._next_sample_s = None
        if self.sim_time_s is None or tb > self.sim_time_s or tb < self.sim_time_s - SIM_CLOCK_RESET_S:
            self.sim_time_s = tb
        if self._next_sample_s is None:
            self._next_sample_s = tb
        if tb >= self._next_sample_s:
            self._sample(tb)
            self._next_sample_s = tb + self.sample_period_s

    def _sample(self, t: float) -> None:
        coord, cm = self.errors()
        headings = {s: (v.heading if v.heading is not None else math.nan) for s, v in self.vehicles.items()}
        self.series.append(t, coord, cm, headings)

    # ------------------------------------------------------------------ per message
    def _on_heartbeat(self, v, m, t_s):
        v.heartbeat_s = t_s
        v.beats.append((t_s, bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)))
        v.armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        v.mode = MODE_NAMES.get(m.custom_mode, str(m.custom_mode))
        was = v.failsafe
        v.system_status = m.system_status
        if v.failsafe and not was:
            self.log(t_s, f"vehicle {v.sysid} in FAILSAFE ({_state_name(m.system_status)})", v.sysid,
                     "info", mav.MAV_SEVERITY_CRITICAL)
        elif was and not v.failsafe:
            self.log(t_s, f"vehicle {v.sysid} left failsafe ({_state_name(m.system_status)})", v.sysid, "info")

    def _on_sys_status(self, v, m, t_s):
        bit = mav.MAV_SYS_STATUS_SENSOR_BATTERY
        v.battery_pct = int(m.battery_remaining) if 0 <= m.battery_remaining <= 100 else None
        v.battery_v = m.voltage_battery / 1000.0 if m.voltage_battery != 65535 else None
        v.battery_a = m.current_battery / 100.0 if m.current_battery >= 0 else None
        v.battery_unhealthy = bool(m.onboard_control_sensors_present & bit) and not (
            m.onboard_control_sensors_health & bit)

    def _on_local_position(self, v, m, t_s):
        v.position = frames.position_ned_to_paper(m.x, m.y, m.z)
        v.velocity = frames.velocity_ned_to_paper(m.vx, m.vy, m.vz)
        self._clock(v, m.time_boot_ms, t_s)

    def _on_attitude(self, v, m, t_s):
        v.heading = m.yaw
        v.tilt = math.acos(max(-1.0, min(1.0, math.cos(m.roll) * math.cos(m.pitch))))
        v.attitude = (m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed)
        self._clock(v, m.time_boot_ms, t_s)

    def _on_target(self, v, m, t_s):
        x, y, alt = frames.position_ned_to_paper(m.x, m.y, m.z)
        v.target = (x, y, alt, m.yaw)

    def _statustext(self, sysid: int, m, t_s: float) -> str | None:
        """The text of a STATUSTEXT once complete (chunks joined), logged; None while chunks follow."""
        text = m.text if isinstance(m.text, str) else m.text.decode("ascii", "replace")
        text = text.rstrip("\x00")
        chunk_id = getattr(m, "id", 0) or 0
        if chunk_id:
            parts = self._chunks.setdefault((sysid, chunk_id), [])
            parts.append(text)
            if len(text) >= STATUSTEXT_CHARS:
                return None  # more chunks follow
            text = "".join(self._chunks.pop((sysid, chunk_id)))
        self._event(Event(t_s, sysid, "status", m.severity, text))
        return text

    def _on_statustext(self, v, m, t_s):
        text = self._statustext(v.sysid, m, t_s)
        if text is None:
            return
        for (sysid, name), req in self.params.items():
            if not text.startswith(f"{name} refused") or req.status != "pending":
                continue
            if req.fleet:  # the coordinator speaks for the fleet
                if fleetconfig.NO_ANSWER in text or fleetconfig.BUSY in text:  # the console sends it again
                    req.retry, req.reason = True, text
                else:
                    req.status, req.reason = "refused", text
            elif sysid == v.sysid:
                req.status, req.reason = "refused", text

    def _on_ack(self, v, m, t_s):
        if m.target_system != GCS_SYSID and 1 <= m.target_system <= MAX_VEHICLE_SYSID:
            return  # between vehicles (the fleet agreement's), not an answer to the console
        name = COMMAND_NAMES.get(m.command, str(m.command))
        self.acks[(v.sysid, m.command)] = (m.result, t_s)
        sev = mav.MAV_SEVERITY_INFO if m.result == mav.MAV_RESULT_ACCEPTED else mav.MAV_SEVERITY_WARNING
        self._event(Event(t_s, v.sysid, "ack", sev, f"{name}: {_result_name(m.result)}"))

    def _on_param_value(self, v, m, t_s):
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")
        name = name.rstrip("\x00")
        v.params[name] = float(m.param_value)
        self.param_names[m.param_index] = name
        if name == "LEADER_SYSID" and v.sysid == self.leader_sysid and int(m.param_value) != self.leader_sysid:
            self.set_leader(int(m.param_value))
        req = self.params.get((v.sysid, name))
        if req is not None and req.status != "accepted":
            req.echo = float(m.param_value)
            if abs(req.echo - req.value) <= 1e-6 * max(1.0, abs(req.value)):
                req.status, req.reason, req.retry = "accepted", "", False
            elif req.fleet:
                pass  # the value before the change (a fetch, an echo): the change is still under way
            else:
                req.status = "refused"
                req.reason = req.reason or f"{name} echoed {req.echo:g}, not {req.value:g}"

    def _on_named_value_int(self, v, m, t_s):
        """Drop counters the companion reports at 1 Hz (running totals); log an increase. The
        configuration id (CFG_VER, then CFG_ID of the same time_boot_ms)."""
        name = m.name.decode("ascii", "replace") if isinstance(m.name, (bytes, bytearray)) else str(m.name)
        name = name.rstrip("\x00")
        if name == "CFG_VER":
            self._cfg_ver[v.sysid] = (m.time_boot_ms, int(m.value))
            return
        if name == "CFG_ID":
            ver = self._cfg_ver.get(v.sysid)
            if ver is not None and ver[0] == m.time_boot_ms:
                self._on_config(v, (ver[1], int(m.value)), t_s, m.time_boot_ms)
            return
        old = v.counters.get(name)
        v.counters[name] = int(m.value)
        if old is not None and m.value > old and name in ("SIG_DROP", "BAD_FRM", "VAL_DROP"):
            self.log(t_s, f"vehicle {v.sysid} dropped {m.value - old} more frame(s)/value(s): {name} = {m.value}",
                     v.sysid, "counters", mav.MAV_SEVERITY_WARNING)


    def _on_config(self, v, cfg, t_s, t_boot_ms):
        fleet_t = t_boot_ms / 1000.0
        if v.config is None or v.config[1] != cfg[1]:
            v.config_since_t = fleet_t
        v.config, v.config_heard_s, v.config_t = cfg, t_s, fleet_t
        change = self.changes.get(cfg[1])
        name = None if change is None else self.param_names.get(change[0])
        req = None if name is None else self.params.get((v.sysid, name))
        unanswered = req is not None and (req.status == "pending" or (req.status, req.reason) == ("refused", "no echo"))
        if req is not None and req.fleet and unanswered and \
                abs(change[1] - req.value) <= 1e-6 * max(1.0, abs(req.value)):
            # it flies the change: its echo was lost, or came after the console stopped asking
            req.status, req.reason, req.retry = "accepted", "", False
        self.update_config(t_s)


    def update_config(self, t_s: float) -> None:
        """The majority hash among the vehicles heard within CONFIG_STALE_S, the odd ones, and
        an event when the fleet splits or agrees again."""
        live: dict[int, tuple[tuple[int, int], float]] = {}  # sysid -> (config id, fleet time of it)
        for v in self.vehicles.values():
            if v.config is not None and v.config_t is not None \
                    and t_s - (v.config_heard_s or -math.inf) <= CONFIG_STALE_S:
                live[v.sysid] = (v.config, v.config_t)
        counts: dict[int, int] = {}
        for cfg, _ in live.values():
            counts[cfg[1]] = counts.get(cfg[1], 0) + 1
        major = [h for h, k in counts.items() if 2 * k > len(live)]
        m = major[0] if major else None
        now = max((ct for _, ct in live.values()), default=0.0)  # the fleet's clock, as its ids are stamped
        if m != self.config_majority:
            self.config_majority, self._majority_since = m, now
        since = now if self._majority_since is None else self._majority_since

        def on_its_way(v: Vehicle, digest: int) -> bool:
            """Differing for now because a change overheard is being applied (by it, or by the majority)."""
            if m in self.changes and now - since < CONFIG_GRACE_S:
                return True
            return digest in self.changes and now - (v.config_since_t or now) < CONFIG_GRACE_S

        for v in self.vehicles.values():
            heard = live.get(v.sysid)
            v.odd = heard is not None and heard[0][1] != m and not on_its_way(v, heard[0][1])
        split = any(v.odd for v in self.vehicles.values())
        if split != self.config_split:
            self.config_split = split
            if split:
                groups: dict[str, list[str]] = {}
                for sysid in sorted(live):
                    groups.setdefault(self.vehicles[sysid].config_text, []).append(str(sysid))
                text = "; ".join(f"{', '.join(ids)} {cfg}" for cfg, ids in groups.items())
                self.log(t_s, f"fleet configuration split: {text}", kind="config", severity=mav.MAV_SEVERITY_WARNING)
            else:
                agreed = "-" if m is None or not live else fleetconfig.id_text(next(iter(live.values()))[0][0], m)
                self.log(t_s, f"fleet configuration agreed: {agreed}", kind="config",
                         severity=mav.MAV_SEVERITY_NOTICE)


    def _on_command_long(self, v, m, t_s):
        """A vehicle's PROPOSE / COMMIT / ABORT of a fleet-wide change: one event per change and kind."""
        what = CONFIG_COMMANDS.get(m.command)
        h = fleetconfig.join_hash(m.param4, m.param5)
        if what is None or h is None:
            return
        key = (v.sysid, m.command, int(m.param3), h)
        if what != "aborts":
            self.changes[h] = (int(m.param1), float(m.param2))
        if key in self._cfg_seen:
            return
        self._cfg_seen.add(key)
        change = f"{self.param_names.get(int(m.param1), f'parameter {int(m.param1)}')}={m.param2:g}"
        when = f" at t={((int(m.param6) << 16) | int(m.param7)) / 1000:.2f} s" if what == "commits" else ""
        self.log(t_s, f"vehicle {v.sysid} {what} {fleetconfig.id_text(int(m.param3), h)} ({change}){when}", v.sysid,
                 "config", mav.MAV_SEVERITY_INFO)


def _state_name(state: int) -> str:
    e = mav.enums["MAV_STATE"].get(state)
    return e.name.replace("MAV_STATE_", "") if e else str(state)


def _describe_sent(m) -> str:
    kind = m.get_type()
    if kind == "COMMAND_LONG":
        return f"{COMMAND_NAMES.get(m.command, m.command)} -> {m.target_system} (p1={m.param1:g})"
    if kind == "PARAM_SET":
        pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")
        return f"PARAM_SET {pid.rstrip(chr(0))}={m.param_value:g} -> {m.target_system}"
    if kind == "SET_POSITION_TARGET_LOCAL_NED":
        return f"target -> {m.target_system} (x={m.x:g}, y={m.y:g}, z={m.z:g}, yaw={m.yaw:.3f}, mask={m.type_mask})"
    return kind



_HANDLERS = {
    "HEARTBEAT": FleetModel._on_heartbeat,
    "NAMED_VALUE_INT": FleetModel._on_named_value_int,
    "COMMAND_LONG": FleetModel._on_command_long,
    "LOCAL_POSITION_NED": FleetModel._on_local_position,
    "ATTITUDE": FleetModel._on_attitude,
    "POSITION_TARGET_LOCAL_NED": FleetModel._on_target,
    "STATUSTEXT": FleetModel._on_statustext,
    "SYS_STATUS": FleetModel._on_sys_status,
    "COMMAND_ACK": FleetModel._on_ack,
    "PARAM_VALUE": FleetModel._on_param_value,
}
