"""The companion state machine: messages and the state clock in, messages out.

:class:`Companion` owns no link and reads no clock. The runner (or a test) feeds it every
decoded message with the port it came from; it returns :class:`Outgoing` messages to send.
Its clock is the ``time_boot_ms`` of the autopilot's states (simulated time in SITL).

Each complete state (ATTITUDE, then LOCAL_POSITION_NED with the same ``time_boot_ms``)
runs one step: neighbour freshness events, reference update (schedule, ground-station
overrides, yaw stick), the law (:func:`flightcore.law.vehicle_law` over the consensus error
of the live neighbours, :func:`flightcore.law.accumulate_pair_error`), the radio broadcasts
that are due, then ``HIL_ACTUATOR_CONTROLS`` stamped with the state's time. Ground-station
messages (commands, parameters, targets, sticks) are handled in :mod:`companion.ground`.
"""

from __future__ import annotations

import logging

import numpy as np

from flightcore import frames, law, step
from flightcore.errors import ConfigError
from mavio.link import mavlink2 as mav

from . import faults, ground, messages, ratecontrol
from .checks import plausible_attitude, plausible_position
from .config import Setup
from .model import GROUND_PORTS, Counters, FlightState, LinkHealth, Outgoing, Port, Reference
from .neighbours import NeighbourTable

log = logging.getLogger("companion")

CLOCK_JUMP_BACK_MS = 1000  # a state this much older than the clock means the FC restarted
LAND_FLOOR_M = -0.3  # the landing altitude reference ramps down to this (below the ground)
ON_GROUND_ALT_M = 0.05
ON_GROUND_SPEED_MPS = 0.1


class Companion:
    """Vehicle ``sysid``'s companion flying ``setup`` (see the module docstring)."""

    def __init__(self, sysid: int, setup: Setup):
        if not (1 <= sysid <= setup.mission.n):
            raise ConfigError(f"--sysid {sysid} must be in 1..{setup.mission.n} (vehicles.count of the scenario)")
        self.sysid = sysid
        self.index = sysid - 1
        self.counters = Counters()
        self.neighbours = NeighbourTable(sysid, setup.config.neighbour_timeout_s, setup.mission.n)
        self.flight = FlightState.FLYING if setup.config.autostart else FlightState.DISARMED
        self.failsafe = False
        self._clock_ms: int | None = None
        self._att = None  # pending ATTITUDE (time_boot_ms, values or None if non-finite)
        self._state = np.zeros(12)
        self._u = np.zeros(4)
        self._err = np.zeros(4)
        self._own = np.zeros(4)
        self._nbr = np.zeros(4)
        self._ref = np.zeros(4)
        self._n_row = 0
        self._next: dict[str, int | None] = {}
        self._chunk_id = 0
        # ground-station overrides of the reference (None: follow the schedule)
        self.ovr_x: float | None = None
        self.ovr_y: float | None = None
        self.ovr_alt: float | None = None
        self.ovr_yaw: float | None = None
        self.stick = 0.0  # yaw stick in [-1, 1]
        self.stick_t: float | None = None  # companion time of the last stick input, s
        self.leader_target: tuple[int, float, float, float, float] | None = None  # (sysid, NED x, y, z, yaw)
        self.land_alt = 0.0
        self._landed_now = False
        # faults (companion/faults.py); the acting leader and the hold live in self.mode
        self.gcs_heartbeats = 0  # GCS HEARTBEATs heard (the runner watches it on the wall clock)
        self.gcs_lost_t: float | None = None  # companion time the GCS was declared lost
        self.gcs_landed = False
        self.health = LinkHealth()  # what the links dropped, filled in by the runner
        self.health_source = None  # called to refresh ``health`` before it is reported (runner)
        self.bcast_rate = ratecontrol.BroadcastRate()  # RADIO_STATUS.txbuf slowdown (ratecontrol.py)
        self._health_sent: dict[str, int] = {}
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
        self._indptr, self._indices, _ = m.csr()
        cfg = setup.config
        self._fp = step.fleet_params(m, cfg.neighbour_timeout_s, cfg.leader_failover)
        old = getattr(self, "mode", None)
        self.mode = step.new_mode(m.leader)  # acting leader, hold, first step (flightcore.step)
        if old is not None:  # a parameter change keeps the flight's clock and hold
            self.mode[step.MD_FIRST_T:] = old[step.MD_FIRST_T:]
            self.mode[step.MD_HOLD:step.MD_FIRST_T] = old[step.MD_HOLD:step.MD_FIRST_T]
        self._rowbuf = np.zeros(3 * m.n, dtype=np.int64)
        self._n_row = 0
        self.neighbours.timeout_s = cfg.neighbour_timeout_s
        self.neighbours.resize(m.n)
        self._period_ms = {name: max(1, int(round(1000.0 / rate))) for name, rate in
                           (("bcast", cfg.broadcast_rate_hz), ("hb", cfg.heartbeat_rate_hz),
                            ("target", cfg.target_rate_hz), ("health", cfg.health_rate_hz))}

    def warm_up(self) -> None:
        """Load the compiled law (numba's cache) now rather than on the first state: one
        throw-away call of each law function the step uses, on scratch arrays."""
        nb = self.neighbours
        mode, table = self.mode.copy(), nb.table.copy()
        step.update_mode(self.index, 0.0, np.zeros(12), nb.ids, table, 0, nb.n, mode, self._fp)
        step.control_step(self.index, 0.0, np.zeros(12), np.zeros(4), 0.0, 0, self._slots, self._indptr,
                          self._indices, nb.ids, table, 0, nb.n, mode, self._fp, self._p, np.zeros(4),
                          self._rowbuf.copy(), np.zeros(4), np.zeros(4), np.zeros(4))
        # the neighbour table's own queries (events, console)
        step.entry_fresh(table, 0, 0.0, 1.0), step.entry_live(table, 0, 0.0, 1.0), step.entry_heard(table, 0)
        step.dead_reckon(table, 0, 0.0, np.zeros(4))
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
        return int(self.mode[step.MD_ACTING]) + 1

    @property
    def is_leader(self) -> bool:
        """True while this vehicle tracks the CM (the leader, or its stand-in on failover)."""
        return self.sysid == self.acting_leader

    @property
    def first_step_s(self) -> float | None:
        """Companion time of the first step since start or a clock reset, s."""
        t = float(self.mode[step.MD_FIRST_T])
        return None if t != t else t

    @property
    def hold_reason(self) -> str | None:
        """Why the vehicle holds its position (None: it does not)."""
        return faults.hold_text(self, int(self.mode[step.MD_HOLD]))

    @property
    def hold_point(self) -> tuple[float, float, float] | None:
        """(x, y, yaw) anchor of the hold, paper frame (None: no hold)."""
        if int(self.mode[step.MD_HOLD]) == step.HOLD_NONE:
            return None
        return tuple(float(v) for v in self.mode[step.MD_HOLD_X:step.MD_HOLD_YAW + 1])

    @property
    def row(self) -> list[int]:
        """0-based vehicles of the last step's consensus row, lost vehicles contracted."""
        return [int(j) for j in self._rowbuf[:self._n_row]]

    @property
    def integral_state(self) -> np.ndarray:
        """The integral action's state (``flightcore.law``, IS_* layout; a copy)."""
        return self.mode[step.MD_INT:step.MD_INT_T].copy()

    @property
    def cm_vehicles(self) -> int:
        """Vehicles in the last step's CM estimate (0 when not tracking the CM)."""
        return int(self.mode[step.MD_NCM])

    @property
    def hears(self) -> list[int]:
        """0-based indices of the vehicles in this vehicle's row of the graph."""
        return self._hears

    @property
    def armed(self) -> bool:
        return self.flight != FlightState.DISARMED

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
        m = self.mission
        return Reference(float(law.reference_at(t_s, m.ref_t, m.ref_x)), float(law.reference_at(t_s, m.ref_t, m.ref_y)),
                         float(law.reference_at(t_s, m.ref_t, m.ref_z)), float(law.reference_at(t_s, m.ref_t, m.ref_yaw)))

    def reference(self) -> Reference:
        """The formation reference now: overrides > (followers) the leader's broadcast > schedule."""
        ref = self.schedule_at(self.clock_s or 0.0)
        lt = self.leader_target  # followers: the leader's last target while it flew the formation
        if not self.is_leader and lt is not None and lt[0] == self.acting_leader:
            s = self._slots[self.mission.leader]
            lx, ly, lz = frames.position_ned_to_paper(lt[1], lt[2], lt[3])
            return Reference(lx - s[0], ly - s[1], lz - s[2], lt[4] - s[3])
        return Reference(ref.x if self.ovr_x is None else self.ovr_x,
                         ref.y if self.ovr_y is None else self.ovr_y,
                         ref.alt if self.ovr_alt is None else self.ovr_alt,
                         ref.yaw if self.ovr_yaw is None else self.ovr_yaw)

    def own_target(self) -> tuple[float, float, float, float]:
        """This vehicle's target: CM reference + its slot; (x, y, altitude up, yaw)."""
        ref = self.reference()
        s = self._slots[self.index]
        alt = self.land_alt if self.flight == FlightState.LANDING else ref.alt + s[2]
        return ref.x + s[0], ref.y + s[1], alt, ref.yaw + s[3]

    # ------------------------------------------------------------ input

    def receive(self, port: Port, msg) -> list[Outgoing]:
        """Handle one decoded message from ``port``; returns what to send."""
        if port == Port.AUTOPILOT:
            t = msg.get_type()
            if t == "ATTITUDE":
                return self._on_attitude(msg)
            if t == "LOCAL_POSITION_NED":
                return self._on_local_position(msg)
            self.counters.ignored += 1
            return []
        if port == Port.RADIO and msg.get_type() == "RADIO_STATUS":
            return ratecontrol.on_radio_status(self, msg)
        return ground.handle(self, port, msg)

    def _on_attitude(self, m) -> list[Outgoing]:
        vals = (m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed)
        if not plausible_attitude(*vals):
            self.counters.nan_dropped += 1
            vals = None
        self._att = (m.time_boot_ms, vals)
        return []

    def _on_local_position(self, m) -> list[Outgoing]:
        att, self._att = self._att, None
        age_ms = None if att is None else m.time_boot_ms - att[0]
        if age_ms is None or not (0 <= age_ms <= self.config.state_pair_window_ms):
            self.counters.unpaired_states += 1
            return self._hold(m.time_boot_ms) if self._clock_ms is not None else []
        pos = (m.x, m.y, m.z, m.vx, m.vy, m.vz)
        ok = plausible_position(*pos)
        if not ok:
            self.counters.nan_dropped += 1
        if not ok or att[1] is None:
            return self._hold(m.time_boot_ms)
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
            self._next.clear()
            self.stick_t = None
            self.mode[:] = step.new_mode(self.mission.leader)
            out += self.status(mav.MAV_SEVERITY_WARNING, f"autopilot clock went back {prev} -> {t_ms} ms: reset")
            prev = None
        dt = 0.0 if prev is None else max(0, t_ms - prev) / 1000.0
        self._clock_ms = t_ms
        t = t_ms / 1000.0
        if self.failsafe:
            self.failsafe = False
            self._next["hb"] = None
            out += self.status(mav.MAV_SEVERITY_NOTICE, "autopilot link restored")
        s = self._state
        s[0:3] = frames.position_ned_to_paper(pos[0], pos[1], pos[2])
        s[6:9] = frames.velocity_ned_to_paper(pos[3], pos[4], pos[5])
        s[3:6] = att[0:3]
        s[9:12] = att[3:6]
        self.counters.steps += 1
        out += self._neighbour_events(t)
        out += faults.step(self, t)
        self._integrate_stick(t, dt)
        self._control(t, dt)
        if self._landed_now:
            self._landed_now = False
            out += self.status(mav.MAV_SEVERITY_NOTICE, "landed: disarmed")
        out += self._due_broadcasts(t_ms)
        out.append(Outgoing(Port.AUTOPILOT, messages.actuator(t_ms, self._u, self.armed, self.config.lockstep)))
        return out

    def _neighbour_events(self, t: float) -> list[Outgoing]:
        watched = (range(1, self.mission.n + 1) if self.is_leader
                   else sorted({j + 1 for j in self._hears} | {self.leader_sysid}))
        out = []
        for sysid, fresh, age in self.neighbours.refresh(t, [w for w in watched if w != self.sysid]):
            if fresh:
                out += self.status(mav.MAV_SEVERITY_INFO, f"neighbour {sysid} restored")
            else:
                out += self.status(mav.MAV_SEVERITY_WARNING,
                                   f"neighbour {sysid} lost: silent {age:.1f} s, out of the consensus")
        return out

    def _integrate_stick(self, t: float, dt: float) -> None:
        if not self.is_leader or self.stick_t is None or self.stick == 0.0:
            return
        if t - self.stick_t > self.config.stick_timeout_s:
            self.stick = 0.0
            return
        if self.ovr_yaw is None:
            self.ovr_yaw = self.schedule_at(t).yaw
        self.ovr_yaw += self.stick * self.config.yaw_stick_rate_radps * dt

    def _control(self, t: float, dt: float) -> None:
        """The per-vehicle law step (:func:`flightcore.step.control_step`: the contracted
        consensus row, the CM estimate, eqs (38), (39), (41), (42), (58)-(60)) into ``self._u``,
        with the mode :func:`flightcore.step.update_mode` set this step."""
        u = self._u
        if self.flight in (FlightState.DISARMED, FlightState.ARMED):
            u[:] = 0.0
            return
        s, i = self._state, self.index
        ref = self.reference()
        flags = 0
        if self.flight == FlightState.LANDING:
            self.land_alt = max(LAND_FLOOR_M, self.land_alt - self.config.land_descent_rate_mps * dt)
            alt_ref = self.land_alt
            flags = step.FLAG_LANDING
        else:
            alt_ref = ref.alt + self._slots[i, 2]
        r = self._ref
        r[0], r[1], r[2], r[3] = ref.x, ref.y, ref.alt, ref.yaw
        nb = self.neighbours
        self._n_row = step.control_step(i, t, s, r, alt_ref, flags, self._slots, self._indptr, self._indices,
                                        nb.ids, nb.table, 0, nb.n, self.mode, self._fp, self._p, u,
                                        self._rowbuf, self._err, self._own, self._nbr)
        if (self.flight == FlightState.LANDING and self.land_alt <= 0.0 and s[law.Z] < ON_GROUND_ALT_M
                and abs(s[law.VZ]) < ON_GROUND_SPEED_MPS):
            self.set_flight(FlightState.DISARMED)
            u[:] = 0.0
            self._landed_now = True

    # ------------------------------------------------------------ output

    def _due(self, name: str, t_ms: int) -> bool:
        nxt = self._next.get(name)
        if nxt is None and self.config.broadcast_slots:  # first time: wait for this vehicle's slot
            off = ratecontrol.slot_offset_ms(name, self.sysid, self.mission.n, self._period_ms["bcast"])
            if off:
                self._next[name] = t_ms + off
                return False
        if nxt is not None and t_ms < nxt:
            return False
        period = self._period_ms[name]
        if name == "bcast":
            period = self.bcast_rate.interval_ms(period)
        self._next[name] = nxt + period if nxt is not None and nxt + period > t_ms else t_ms + period
        return True

    def _due_broadcasts(self, t_ms: int) -> list[Outgoing]:
        out = []
        if self._due("hb", t_ms):
            out += self.heartbeats()
        if self._due("bcast", t_ms):
            for port in GROUND_PORTS:
                out.append(Outgoing(port, messages.local_position(t_ms, self._state)))
                out.append(Outgoing(port, messages.attitude(t_ms, self._state)))
        if self._due("target", t_ms):
            out += self.target_messages()
        if self._due("health", t_ms):
            if self.health_source is not None:
                self.health_source()
            out += self.health_messages(t_ms)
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
        return mav.MAV_STATE_STANDBY if self.flight == FlightState.DISARMED else mav.MAV_STATE_ACTIVE

    def heartbeats(self) -> list[Outgoing]:
        """One HEARTBEAT per port."""
        st = self.system_status()
        return [Outgoing(Port.AUTOPILOT, messages.heartbeat(False, self.flight, self.armed, st))] + [
            Outgoing(p, messages.heartbeat(True, self.flight, self.armed, st)) for p in GROUND_PORTS]

    def status(self, severity: int, text: str) -> list[Outgoing]:
        """STATUSTEXT on the radio and GCS links (and the log)."""
        log.log(logging.WARNING if severity <= mav.MAV_SEVERITY_WARNING else logging.INFO,
                "vehicle %d: %s", self.sysid, text)
        self._chunk_id = self._chunk_id % 65535 + 1
        msgs = messages.statustext(severity, text, self._chunk_id)
        return [Outgoing(p, m) for p in GROUND_PORTS for m in msgs]

    def set_flight(self, new: FlightState) -> None:
        if new != self.flight:
            log.info("vehicle %d: %s -> %s", self.sysid, self.flight.name, new.name)
            if new == FlightState.FLYING and self.flight in (FlightState.DISARMED, FlightState.ARMED):
                step.reset_integral(self.mode)  # take-off: no wind estimate from the ground
            self.flight = new
            self._next["hb"] = None  # announce the change with the next step

    # ------------------------------------------------------------ no states

    def autopilot_silent(self, silent_s: float) -> list[Outgoing]:
        """The runner saw no state for ``silent_s`` wall seconds (past the failsafe timeout)."""
        if self._clock_ms is None:
            return self.status(mav.MAV_SEVERITY_NOTICE, f"waiting for the autopilot: no state for {silent_s:.1f} s")
        self.failsafe = True
        return self.status(mav.MAV_SEVERITY_CRITICAL,
                           f"autopilot link silent {silent_s:.1f} s: failsafe, waiting") + self.heartbeats()

