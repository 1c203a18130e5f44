"""The companion state machine: messages and the state clock in, messages out.

:class:`Companion` owns no link and reads no clock. The runner (or a test) feeds it every
decoded message with the port it came from; it returns :class:`Outgoing` messages to send.
Its clock is the ``time_boot_ms`` of the autopilot's states (simulated time in SITL).

It is a pipeline over small states it owns, each with its own module and methods:
:class:`~companion.neighbours.NeighbourTable` (what was heard),
:class:`~companion.agreement.FleetAgreement` (the fleet's formation configuration),
:class:`~companion.reference.ReferenceState` (overrides, stick, the leader's target),
:class:`~companion.flight.FlightControl` (flight state, landing),
:class:`~companion.faults.FaultMonitor` (the law step's mode, ground-station watch) and
:class:`~companion.ratecontrol.BroadcastSchedule` (what is due when); the law is the
per-vehicle step of :mod:`flightcore.step`, the batch engine's too.

Each complete state (ATTITUDE, then LOCAL_POSITION_NED with the same ``time_boot_ms``)
runs one step: neighbour freshness events, the mode (acting leader, hold), the reference
(schedule, ground-station overrides, yaw stick), the law step, the radio broadcasts that
are due, then ``HIL_ACTUATOR_CONTROLS`` stamped with the state's time. Ground-station and
radio messages (commands, parameters, targets, sticks, neighbours) are handled in
:mod:`companion.ground`.
"""

from __future__ import annotations

import logging
import math
from typing import Callable

import numpy as np

from flightcore import frames, geodesy, law, step
from flightcore._compile import JIT_ENABLED
from flightcore.errors import ConfigError
from mavio.link import mavlink2 as mav

from . import ground, messages, params, ratecontrol
from .agreement import FleetAgreement
from .battery import BatteryWatch
from .fence import FenceWatch
from .checks import plausible_attitude, plausible_position
from .config import Setup
from .duplicates import DuplicateWatch
from .faults import SCHEDULE_MATCH_M, Event, FaultMonitor
from .flight import FlightControl
from .model import GROUND_PORTS, Counters, FlightState, LinkHealth, Outgoing, Port, Reference
from .neighbours import NeighbourTable
from .reference import ReferenceState

log = logging.getLogger("companion")

CLOCK_JUMP_BACK_MS = 1000  # a state this much older than the clock means the FC restarted
REFUSED_FAILSAFE_S = 2.0  # own states refused this long (their clock): failsafe (= --failsafe-timeout's default)
_ATT_FIELDS = ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")
_POS_FIELDS = ("x", "y", "z", "vx", "vy", "vz")


def _first_bad(names, vals, check) -> str:
    """The first value of a refused state that its check refuses, as ``roll=450 rad implausible``
    (each value checked alone, the others zero: both checks bound each value on its own)."""
    k = len(vals) // 2
    for i, (name, v) in enumerate(zip(names, vals)):
        alone = [0.0] * len(vals)
        alone[i] = v
        if not check(*alone):
            angles = check is plausible_attitude
            unit = ("rad" if i < k else "rad/s") if angles else ("m" if i < k else "m/s")
            return f"{name}={v:g} {unit} " + ("implausible" if math.isfinite(v) else "not finite")
    return "implausible"


STATUS_LIMIT_S = 1.0  # status_limited: one STATUSTEXT per reason per second (companion clock)


class Companion:
    """Vehicle ``sysid``'s companion flying ``setup`` (see the module docstring)."""

    def __init__(self, sysid: int, setup: Setup):
        if not (1 <= sysid <= setup.mission.n):
            raise ConfigError(f"--sysid {sysid} must be in 1..{setup.mission.n} (vehicles.count of the scenario)")
        self.sysid = sysid
        self.index = sysid - 1
        self.counters = Counters()
        self.neighbours = NeighbourTable(sysid, setup.config.neighbour_timeout_s, setup.mission.n)
        self.ref = ReferenceState()
        self.flight = FlightControl(sysid, setup.config.autostart,  # take-off: no wind estimate from the ground
                                    on_take_off=lambda: step.reset_integral(self.faults.mode))
        self.faults = FaultMonitor(sysid, setup.mission.leader + 1)
        self.schedule = ratecontrol.BroadcastSchedule(sysid, setup.mission.n, setup.config)
        self.param_stream = params.ParamStream()  # a parameter list paced on the radio
        self.agreement = FleetAgreement(sysid, setup)  # the fleet's formation configuration
        self.fence = FenceWatch()  # the geofence breach (flightcore.step.fence_push holds it inside)
        self.battery = BatteryWatch(sysid)  # the FC's SYS_STATUS / BATTERY_STATUS, the thresholds
        self.duplicates = DuplicateWatch(sysid)  # another source with this sysid (companion/duplicates.py)
        self.failsafe = False
        self._cfg_next: list[Outgoing] = []  # CFG_ID of the last CFG_VER, for the next state burst
        self._cfg_deferred = False  # a report came due while a CFG_ID waited: it goes with the next burst
        self._health_deferred = False  # the link-health report came due while a CFG_ID waited
        self._stalled = False  # note_stall(): the runner was not scheduled for a neighbour's timeout
        self._clock_ms: int | None = None
        self._att: tuple[int, tuple | None] | None = None  # pending ATTITUDE (time_boot_ms, values or None)
        self._att_why = ""  # what the last refused ATTITUDE had wrong
        self._refused_since_ms: int | None = None  # time of the first of the own states refused in a row
        self._state = np.zeros(12)
        self._u = np.zeros(4)
        self._err = np.zeros(4)
        self._own = np.zeros(4)
        self._nbr = np.zeros(4)
        self._ref = np.zeros(4)
        self._n_row = 0
        self._chunk_id = 0
        self.health = LinkHealth()  # what the links dropped, filled in by the runner
        self.health_source: Callable[[], None] | None = None  # refreshes ``health`` before a report (runner)
        self._health_sent: dict[str, int] = {}
        self._limited: dict[str, tuple[float, int]] = {}  # status_limited: reason -> (time sent, held back since)
        self._install(setup)

    @classmethod
    def from_scenario(cls, sysid: int, name_or_file: str = "paper-cyclic", overrides=()) -> "Companion":
        """App factory: the companion of vehicle ``sysid`` for a scenario and ``--set`` overrides."""
        return cls(sysid, Setup.load(name_or_file, overrides))

    # ------------------------------------------------------------ setup

    def _install(self, setup: Setup) -> None:
        m = setup.mission
        self.setup = setup
        self.mission = m
        self.leader_sysid = m.leader + 1
        self._p = m.law.packed()
        self._slots = m.slots
        self._hears = [j for j in m.graph.neighbours(self.index)]  # 0-based j's of row i
        self._watch_key: bool | None = None  # _neighbour_events' cache of the rows it watches
        self._schedule_last: tuple[float, Reference] | None = None  # schedule_at's last (t, answer)
        # the schedule's entries as References; law.reference_at over their indices picks one
        self._schedule_rows = [Reference(float(x), float(y), float(z), float(w))
                               for x, y, z, w in zip(m.ref_x, m.ref_y, m.ref_z, m.ref_yaw)]
        self._schedule_k = np.arange(len(self._schedule_rows), dtype=np.float64)
        self._indptr, self._indices, _ = m.csr()
        cfg = setup.config
        self._fp = step.fleet_params(m, cfg.neighbour_timeout_s, cfg.leader_failover)
        self.faults.reinstall(self.leader_sysid)
        self._rowbuf = np.zeros(3 * m.n, dtype=np.int64)
        self._n_row = 0
        self.neighbours.timeout_s = cfg.neighbour_timeout_s
        self.neighbours.resize(m.n)
        self.schedule.configure(m.n, cfg)
        o = setup.scenario.origin
        self.origin = geodesy.Origin(o.lat_deg, o.lon_deg, o.alt_m)  # for maps (GLOBAL_POSITION_INT)
        self.home = m.initial_states[self.index, 0:3].copy()  # where it started, paper frame, m

    def warm_up(self) -> None:
        """Load the compiled law (numba's cache) now rather than on the first state: one
        throw-away call of each law function the step uses, on scratch arrays. Nothing to
        load when the maths runs as plain Python (``QUADFORMATION_NO_JIT``)."""
        if not JIT_ENABLED:
            return
        nb = self.neighbours
        mode, table = self.faults.mode.copy(), nb.table.copy()
        step.update_mode(self.index, 0.0, np.zeros(12), nb.ids, table, 0, nb.n, mode, self._fp)
        step.control_step(self.index, 0.0, np.zeros(12), np.zeros(4), 0.0, 0, self._slots, self._indptr,
                          self._indices, nb.ids, table, 0, nb.n, mode, self._fp, self._p, np.zeros(4),
                          self._rowbuf.copy(), np.zeros(4), np.zeros(4), np.zeros(4))
        # the neighbour table's own queries (events, console)
        step.entry_fresh(table, 0, 0.0, 1.0), step.entry_live(table, 0, 0.0, 1.0), step.entry_heard(table, 0)
        step.dead_reckon(table, 0, 0.0, np.zeros(4))
        step.fresh_transitions(table, np.zeros(nb.n, dtype=bool), np.zeros(1, dtype=np.int64), 0.0, 1.0,
                               np.zeros(nb.n, dtype=np.int64))
        law.wrap_pi(0.0)
        self.schedule_at(0.0)

    def install(self, setup: Setup) -> None:
        """Fly a new Setup from the next step (parameter change)."""
        if not (1 <= self.sysid <= setup.mission.n):
            raise ConfigError(f"sysid {self.sysid} is not a vehicle of a {setup.mission.n}-vehicle scenario")
        self._install(setup)

    @property
    def config(self):
        return self.setup.config

    @property
    def acting_leader(self) -> int:
        """Sysid tracking the CM: the leader, or its stand-in on failover (flightcore.step)."""
        return self.faults.acting_leader

    @property
    def is_leader(self) -> bool:
        """True while this vehicle tracks the CM (the leader, or its stand-in on failover)."""
        return self.sysid == self.acting_leader

    @property
    def first_step_s(self) -> float | None:
        """Companion time of the first step since start or a clock reset, s."""
        return self.faults.first_step_s

    @property
    def hold_reason(self) -> str | None:
        """Why the vehicle holds its position (None: it does not)."""
        return self.faults.hold_reason

    @property
    def hold_point(self) -> tuple[float, float, float] | None:
        """(x, y, yaw) anchor of the hold, paper frame (None: no hold)."""
        return self.faults.hold_point

    @property
    def row(self) -> list[int]:
        """0-based vehicles of the last step's consensus row, lost vehicles contracted."""
        return [int(j) for j in self._rowbuf[:self._n_row]]

    @property
    def integral_state(self) -> np.ndarray:
        """The integral action's state (``flightcore.law``, IS_* layout; a copy)."""
        return self.faults.mode[step.MD_INT:step.MD_INT_T].copy()

    @property
    def cm_vehicles(self) -> int:
        """Vehicles in the last step's CM estimate (0 when not tracking the CM)."""
        return self.faults.cm_vehicles

    @property
    def hears(self) -> list[int]:
        """0-based indices of the vehicles in this vehicle's row of the graph."""
        return self._hears

    @property
    def armed(self) -> bool:
        return self.flight.armed

    @property
    def clock_s(self) -> float | None:
        return None if self._clock_ms is None else self._clock_ms / 1000.0

    @property
    def state(self) -> np.ndarray:
        """Last measured state (12,), paper frame."""
        return self._state.copy()

    @property
    def command(self) -> np.ndarray:
        """Last actuator command (4,): thrust (weights), tau_roll, tau_pitch, tau_yaw."""
        return self._u.copy()

    # ------------------------------------------------------------ reference

    def schedule_at(self, t_s: float) -> Reference:
        """The mission's reference schedule at ``t_s`` (companion time, s); a step asks for
        it at one time 2-5 times, so the last answer is kept (Reference is frozen)."""
        last = self._schedule_last
        if last is not None and last[0] == t_s:
            return last[1]
        # one lookup for the four values (reference_at of the entries' indices)
        ref = self._schedule_rows[int(law.reference_at(t_s, self.mission.ref_t, self._schedule_k))]
        self._schedule_last = (t_s, ref)
        return ref

    def reference(self) -> Reference:
        """The formation reference now: overrides > (followers) the leader's broadcast > schedule."""
        follow = None if self.is_leader else self.acting_leader
        return self.ref.resolve(self.schedule_at(self.clock_s or 0.0), follow, self._slots[self.mission.leader])

    def own_target(self) -> tuple[float, float, float, float]:
        """This vehicle's target: CM reference + its slot; (x, y, altitude up, yaw)."""
        ref = self.reference()
        s = self._slots[self.index]
        alt = self.flight.land_alt if self.flight.state == FlightState.LANDING else ref.alt + s[2]
        return ref.x + s[0], ref.y + s[1], alt, ref.yaw + s[3]

    # ------------------------------------------------------------ input

    def receive(self, port: Port, msg) -> list[Outgoing]:
        """Handle one decoded message from ``port``; returns what to send."""
        out = self._receive(port, msg)
        if out:
            self.duplicates.sent(out)  # an echo of these is not another source
        return out

    def _receive(self, port: Port, msg) -> list[Outgoing]:
        if port == Port.AUTOPILOT:
            t = msg.get_type()
            if t == "ATTITUDE":
                return self._on_attitude(msg)
            if t == "LOCAL_POSITION_NED":
                return self._on_local_position(msg)
            if t == "SYS_STATUS":
                self.battery.on_sys_status(msg)
                return []
            if t == "BATTERY_STATUS":
                self.battery.on_battery_status(msg)
                return []
            self.counters.ignored += 1
            return []
        if port == Port.RADIO and msg.get_type() == "RADIO_STATUS":
            events = ratecontrol.on_radio_status(self.schedule.rate, self.schedule.base_ms, self.sysid,
                                                 self.clock_s, msg)
            if events is None:
                self.counters.ignored += 1
                return []
            return self._events(events)
        return ground.handle(self, port, msg)

    def count_implausible(self, values) -> None:
        """Count values from the wire (an own state, a neighbour's broadcast) that failed their
        plausibility check for what they are: not finite, or finite but no vehicle's."""
        if all(math.isfinite(v) for v in values):
            self.counters.out_of_range += 1
        else:
            self.counters.nan_dropped += 1

    def _on_attitude(self, m) -> list[Outgoing]:
        vals = (m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed)
        ok = plausible_attitude(*vals)
        if not ok:
            self.count_implausible(vals)
            self._att_why = _first_bad(_ATT_FIELDS, vals, plausible_attitude)
        self._att = (m.time_boot_ms, vals if ok else None)
        return []

    def _refused(self, t_ms: int, why: str) -> list[Outgoing]:
        """An own state refused (``why`` names the value): the held command; once states have
        been refused for ``REFUSED_FAILSAFE_S`` the failsafe, as for a silent autopilot link
        (said once; a valid state ends it: "autopilot link restored"): no command answers the
        states any more, so the autopilot flies its own failsafe (the bridge's, docs/companion.md),
        and the HEARTBEATs (MAV_STATE_CRITICAL) go on at their rate."""
        since = self._refused_since_ms
        if since is None or t_ms < since:
            self._refused_since_ms = since = t_ms
        out: list[Outgoing] = []
        if not self.failsafe and t_ms - since >= REFUSED_FAILSAFE_S * 1000:
            self.failsafe = True
            out += self.status(mav.MAV_SEVERITY_CRITICAL,
                               f"autopilot states refused for {(t_ms - since) / 1000:.1f} s ({why}): failsafe")
            out += self.heartbeats()
        elif self.schedule.due("hb", t_ms):  # no step runs: its broadcasts do not
            out += self.heartbeats()
        if self.failsafe:
            return out
        return self._hold(t_ms) + out

    def _on_local_position(self, m) -> list[Outgoing]:
        att, self._att = self._att, None
        age_ms = None if att is None else m.time_boot_ms - att[0]
        if age_ms is None or not (0 <= age_ms <= self.config.state_pair_window_ms):
            self.counters.unpaired_states += 1
            return self._hold(m.time_boot_ms) if self._clock_ms is not None else []
        pos = (m.x, m.y, m.z, m.vx, m.vy, m.vz)
        ok = plausible_position(*pos)
        if not ok:
            self.count_implausible(pos)
            return self._refused(m.time_boot_ms, _first_bad(_POS_FIELDS, pos, plausible_position))
        if att is None or att[1] is None:
            return self._refused(m.time_boot_ms, self._att_why)
        self._refused_since_ms = None
        return self._step(m.time_boot_ms, pos, att[1])

    def _hold(self, t_ms: int) -> list[Outgoing]:
        """A dropped state is answered with the held command, so a lockstep bridge goes on."""
        return [Outgoing(Port.AUTOPILOT, messages.actuator(t_ms, self._u, self.armed, self.config.lockstep))]

    # ------------------------------------------------------------ step

    def _step(self, t_ms: int, pos, att) -> list[Outgoing]:
        out: list[Outgoing] = []
        prev = self._clock_ms
        if prev is not None and t_ms + CLOCK_JUMP_BACK_MS < prev:
            self.counters.clock_resets += 1
            self.neighbours.clear()
            self.schedule.clear()
            self.ref.forget_stick()
            self.faults.reset()
            self.agreement.reset()
            self._cfg_next, self._cfg_deferred = [], False  # a CFG_ID of the old clock pairs with nothing
            out += self.status(mav.MAV_SEVERITY_WARNING, f"autopilot clock went back {prev} -> {t_ms} ms: reset")
            prev = None
        dt = 0.0 if prev is None else max(0, t_ms - prev) / 1000.0
        self._clock_ms = t_ms
        t = t_ms / 1000.0
        if self.failsafe:
            self.failsafe = False
            self.schedule.announce()
            out += self.status(mav.MAV_SEVERITY_NOTICE, "autopilot link restored")
        s = self._state
        s[0:3] = frames.position_ned_to_paper(pos[0], pos[1], pos[2])
        s[6:9] = frames.velocity_ned_to_paper(pos[3], pos[4], pos[5])
        s[3:6] = att[0:3]
        s[9:12] = att[3:6]
        self.counters.steps += 1
        # the process was not run while the states stopped: what it read since waited in its
        # sockets (a neighbour frame read while it ran through a gap keeps its stamp)
        if self._stalled and prev is not None and dt > self.neighbours.timeout_s:
            self.neighbours.restamp(prev / 1000.0, t)
        self._stalled = False
        out += self._neighbour_events(t)
        out += self.agreement.step(self, t, t_ms)  # a change due now, the vote on the neighbours' ids
        out += self._update_mode(t)
        if self.is_leader:
            self.ref.integrate_stick(t, dt, self.config.stick_timeout_s, self.config.yaw_stick_rate_radps,
                                     self.schedule_at(t).yaw)
        self._control(t, dt)
        if self.flight.landed:
            self.flight.landed = False
            out += self.status(mav.MAV_SEVERITY_NOTICE, "landed: disarmed")
        if self.flight.changed:
            self.flight.changed = False
            self.schedule.announce()  # announce the change with the next HEARTBEAT
        out += self._due_broadcasts(t_ms)
        out.append(Outgoing(Port.AUTOPILOT, messages.actuator(t_ms, self._u, self.armed, self.config.lockstep)))
        return out

    def _neighbour_events(self, t: float) -> list[Outgoing]:
        leading = self.is_leader
        if self._watch_key != leading:  # who is watched changes with the acting leader (and the setup: None)
            watched = (range(1, self.mission.n + 1) if leading
                       else sorted({j + 1 for j in self._hears} | {self.leader_sysid}))
            self._watch_rows = self.neighbours.watch_rows(w for w in watched if w != self.sysid)
            self._watch_key = leading
        out = []
        for sysid, fresh, age in self.neighbours.refresh_rows(t, self._watch_rows):
            if fresh:
                out += self.status(mav.MAV_SEVERITY_INFO, f"neighbour {sysid} restored")
            else:
                out += self.status(mav.MAV_SEVERITY_WARNING,
                                   f"neighbour {sysid} lost: silent {age:.1f} s, out of the consensus")
        return out

    def _update_mode(self, t: float) -> list[Outgoing]:
        """The acting leader and the hold (FaultMonitor), and the ground-station landing."""
        events, took_over = self.faults.update(t, self._state, self.neighbours, self._fp)
        if took_over is not None:  # it followed vehicle took_over so far (a stand-in keeps that reference)
            sch = self.schedule_at(self.clock_s or 0.0)
            before = self.ref.resolve(sch, took_over, self._slots[self.mission.leader])
            if max(abs(before.x - sch.x), abs(before.y - sch.y), abs(before.alt - sch.alt)) > SCHEDULE_MATCH_M:
                self.ref.hold(before)  # off the schedule: hold the leader's last reference
        land = self.faults.gcs_land_due(t, self.config.gcs_loss_land_s, self.flight.state == FlightState.FLYING)
        b = self.setup.scenario.battery
        battery, critical = self.battery.update(b.low_pct, b.critical_pct, self.flight.state == FlightState.FLYING,
                                                self.flight.airborne)
        s = self._state
        breach, fence_land = self.fence.update(self.setup.scenario.geofence, float(s[0]), float(s[1]), float(s[2]),
                                               self.flight.state == FlightState.FLYING)
        fence_out = [] if breach is None else self.status(mav.MAV_SEVERITY_CRITICAL, breach)
        if land or critical or fence_land:
            self.flight.begin_landing(min(self.own_target()[2], float(self._state[2])))
        return self._events(events + land + battery) + fence_out

    def _control(self, t: float, dt: float) -> None:
        """The per-vehicle law step (:func:`flightcore.step.control_step`: the contracted
        consensus row, the CM estimate, eqs (38), (39), (41), (42), (58)-(60)) into ``self._u``,
        with the mode :func:`flightcore.step.update_mode` set this step."""
        u = self._u
        if self.flight.state in (FlightState.DISARMED, FlightState.ARMED):
            u[:] = 0.0
            return
        s, i = self._state, self.index
        ref = self.reference()
        flags = 0
        if self.flight.state == FlightState.LANDING:
            alt_ref = self.flight.landing_reference(dt, self.config.land_descent_rate_mps)
            flags = step.FLAG_LANDING
        else:
            alt_ref = ref.alt + self._slots[i, 2]
        r = self._ref
        r[0], r[1], r[2], r[3] = ref.x, ref.y, ref.alt, ref.yaw
        nb = self.neighbours
        self._n_row = step.control_step(i, t, s, r, alt_ref, flags, self._slots, self._indptr, self._indices,
                                        nb.ids, nb.table, 0, nb.n, self.faults.mode, self._fp, self._p, u,
                                        self._rowbuf, self._err, self._own, self._nbr)
        if self.flight.touched_down(s[law.Z], s[law.VZ]):
            u[:] = 0.0

    # ------------------------------------------------------------ output

    def _due_broadcasts(self, t_ms: int) -> list[Outgoing]:
        if not self._health_deferred and not self.param_stream and self.schedule.quiet(t_ms):
            return []  # most steps: nothing due (a report held back or a parameter to stream is)
        out = []
        due = self.schedule.due
        if due("hb", t_ms):
            out += self.heartbeats()
        bcast = due("bcast", t_ms)
        if bcast:
            for port in GROUND_PORTS:
                out.append(Outgoing(port, messages.local_position(t_ms, self._state)))
                out.append(Outgoing(port, messages.attitude(t_ms, self._state)))
        if due("target", t_ms):
            out += self.target_messages()
        # the link-health report (NAMED_VALUE_INT, like CFG_VER / CFG_ID) waits while a CFG_ID
        # does: that one carries its CFG_VER's earlier time, and a source's time_boot_ms never
        # goes back (a CFG_ID held through a gap in the states went out after a later report)
        health = due("health", t_ms) or self._health_deferred
        self._health_deferred = health and bool(self._cfg_next)
        if health and not self._health_deferred:
            if self.health_source is not None:
                self.health_source()
            out += self.health_messages(t_ms)
        if due("batt", t_ms) and self.battery.heard:  # the FC's battery, in its own slot
            msg = self.battery.sys_status()
            out += [Outgoing(p, msg) for p in GROUND_PORTS]
        if due("global", t_ms):  # a map's position, in its own slot (serial modems' buffers)
            glob = messages.global_position_int(t_ms, self._state, self.origin)
            out += [Outgoing(p, glob) for p in GROUND_PORTS]
        for port, k in self.param_stream.due():
            out.append(Outgoing(port, params.value_message(self.setup, k)))
        # The configuration id at 1 Hz, an announcement (start, change) with this vehicle's
        # next state burst: CFG_VER with one burst, CFG_ID (stamped with CFG_VER's time, as
        # the receivers pair them) with the next, each in the vehicle's own slot. A 192-byte
        # burst would outlast the slot at 57600 baud and interleave with the next vehicle's
        # in transparent-mode modems (docs/hardware.md, Interleaving and broadcast slots).
        # A report due while a CFG_ID waits (an announcement just before the 1 Hz one) goes
        # with the burst after that CFG_ID's: one report's frame per burst.
        cfg_due = due("cfg", t_ms)
        if self._cfg_next:
            if bcast:
                out += self._cfg_next
                self._cfg_next = []
            self._cfg_deferred = self._cfg_deferred or cfg_due
        elif cfg_due or (bcast and (self._cfg_deferred or self.agreement.announce)):
            self._cfg_deferred = False
            report = self.agreement.report(t_ms)
            ids = [messages.text_field(o.msg.name) == "CFG_ID" for o in report]
            out += [o for o, is_id in zip(report, ids) if not is_id]
            self._cfg_next = [o for o, is_id in zip(report, ids) if is_id]
        return out

    def health_messages(self, t_ms: int) -> list[Outgoing]:
        """NAMED_VALUE_INT drop counters (docs/protocol.md, Link health): SIG_DROP, BAD_FRM and
        VAL_DROP every time; the per-reason signing counters only when they changed."""
        h = self.health
        values = {"SIG_DROP": h.sig_drop, "BAD_FRM": h.bad_frames,
                  "VAL_DROP": self.counters.nan_dropped + self.counters.out_of_range}
        for name, v in h.by_reason.items():
            if self._health_sent.get(name) != v:
                values[name] = v
        out = []
        for name, v in values.items():
            self._health_sent[name] = v
            msg = messages.named_value_int(t_ms, name, v)
            out += [Outgoing(p, msg) for p in GROUND_PORTS]
        return out

    def target_messages(self) -> list[Outgoing]:
        x, y, alt, yaw = self.own_target()
        msg = messages.position_target(self._clock_ms or 0, x, y, alt, yaw)
        return [Outgoing(p, msg) for p in GROUND_PORTS]

    def system_status(self) -> int:
        if self.failsafe:
            return mav.MAV_STATE_CRITICAL
        if self._clock_ms is None:
            return mav.MAV_STATE_BOOT
        return mav.MAV_STATE_STANDBY if self.flight.state == FlightState.DISARMED else mav.MAV_STATE_ACTIVE

    def heartbeat_message(self, vehicle_side: bool = True):
        """This vehicle's HEARTBEAT as the radio and ground stations get it (``vehicle_side``)
        or as its autopilot does."""
        return messages.heartbeat(vehicle_side, self.flight.state, self.armed, self.system_status())

    def heartbeats(self) -> list[Outgoing]:
        """One HEARTBEAT per port."""
        out = [Outgoing(Port.AUTOPILOT, self.heartbeat_message(False))] + [
            Outgoing(p, self.heartbeat_message()) for p in GROUND_PORTS]
        self.duplicates.sent(out)
        return out

    def status(self, severity: int, text: str, ports=GROUND_PORTS, chunk_id: int | None = None) -> list[Outgoing]:
        """STATUSTEXT on ``ports`` (the radio and GCS links) and the log; a text of more than
        one chunk takes the next chunk id unless ``chunk_id`` is given."""
        log.log(logging.WARNING if severity <= mav.MAV_SEVERITY_WARNING else logging.INFO,
                "vehicle %d: %s", self.sysid, text)
        if chunk_id is None:
            self._chunk_id = chunk_id = self._chunk_id % 65535 + 1
        msgs = messages.statustext(severity, text, chunk_id)
        out = [Outgoing(p, m) for p in ports for m in msgs]
        self.duplicates.sent(out)
        return out

    def status_limited(self, reason: str, severity: int, text: str) -> list[Outgoing]:
        """:meth:`status`, at most once per ``STATUS_LIMIT_S`` of the companion clock per
        ``reason`` (a flood of one bad request is one STATUSTEXT a second, not one a frame);
        the texts held back are counted (``counters.status_suppressed``) and the next one
        sent says how many there were. Before the first state (no clock) every one is sent."""
        t = self.clock_s
        last = self._limited.get(reason)
        if t is not None and last is not None and 0.0 <= t - last[0] < STATUS_LIMIT_S:
            self._limited[reason] = (last[0], last[1] + 1)
            self.counters.status_suppressed += 1
            return []
        held = 0 if last is None else last[1]
        if t is not None:
            self._limited[reason] = (t, 0)
        return self.status(severity, text + (f" ({held} more like it not reported)" if held else ""))

    def _events(self, events: list[Event]) -> list[Outgoing]:
        out: list[Outgoing] = []
        for severity, text in events:
            out += self.status(severity, text)
        return out

    # ------------------------------------------------------------ the runner's watches

    def gcs_lost(self, silent_s: float) -> list[Outgoing]:
        """The runner heard no GCS HEARTBEAT for ``silent_s`` wall seconds (after hearing one):
        hold the reference, land later (FaultMonitor)."""
        events = self.faults.gcs_lost(silent_s, self.clock_s, self.config.gcs_loss_land_s,
                                      flying=self.flight.state in (FlightState.FLYING, FlightState.LANDING))
        if events:
            self.ref.hold(self.reference())
        return self._events(events)

    def note_stall(self) -> None:
        """The runner was not run for longer than a neighbour's timeout (SIGSTOP, a host
        stall): what it reads next waited in its sockets (NeighbourTable.restamp)."""
        self._stalled = True

    def gcs_restored(self) -> list[Outgoing]:
        return self._events(self.faults.gcs_restored(landing=self.flight.state == FlightState.LANDING))

    def autopilot_silent(self, silent_s: float) -> list[Outgoing]:
        """The runner saw no state for ``silent_s`` wall seconds (past the failsafe timeout).

        Before its first state the vehicle is not flying yet: the notice goes to the log and a
        directly attached ground station, not on the radio, where its BOOT HEARTBEATs already
        say it waits (a notice timed by the wall clock that raced a lockstep run's start went
        on the air at t = 0 in one run and not in the next: docs/sitl.md, Determinism)."""
        if self._clock_ms is None:  # one chunk, taking no chunk id: later texts' ids do not depend on it
            return self.status(mav.MAV_SEVERITY_NOTICE, f"waiting for the autopilot: no state for {silent_s:.1f} s",
                               ports=(Port.GCS,), chunk_id=0)
        self.failsafe = True
        return self.status(mav.MAV_SEVERITY_CRITICAL,
                           f"autopilot link silent {silent_s:.1f} s: failsafe, waiting") + self.heartbeats()
