"""The SITL bridge loop: every vehicle's flight controller, in lockstep or in real time.

:class:`Bridge` owns no sockets: it is given one MAVLink :class:`~mavio.link.Link` per
vehicle (sysid *i*, compid 1), an optional :class:`~sim_bridge.hub.RadioHub` and a
:class:`~sim_bridge.fleet.FleetSim`, and runs the protocol of docs/protocol.md:

tick *k* (t_k = k / control_rate_hz)
    1. the radio delivers every frame due by t_k (and RADIO_STATUS at 1 Hz): each
       vehicle's in one datagram right before its state of step 2, so its companion wakes
       once for both (:attr:`~sim_bridge.hub.RadioHub.hold_nodes`);
    2. each vehicle's FC sends ATTITUDE then LOCAL_POSITION_NED stamped t_k (NED);
       HEARTBEAT at 1 Hz;
    3. lockstep: wait until every live companion has answered HIL_ACTUATOR_CONTROLS with
       time_usec = t_k; a companion silent for ``failsafe_timeout_s`` (wall) is lost and
       its vehicle flies the failsafe; with ``gcs_lockstep``, wait too for the ground
       station's TIMESYNC answer when the radio delivered to it (:mod:`sim_bridge.hub`;
       silent for ``failsafe_timeout_s``: it leaves the lockstep); real time: take each vehicle's latest command,
       the failsafe if it is older than ``failsafe_timeout_s``, and score the control
       deadline: a state answered within one control period of being sent is on time;
    4. radio frames received during the tick go on the air at t_k (node order); in real
       time they go on the air as they arrive, and what the radio delivers by then waits
       for step 1 of the next tick (one datagram per node per tick, before its state);
    5. the physics advances one control period.

With wind (the SI model and a ``[wind]`` section; :class:`~sim_bridge.fleet.FleetSim` draws
the gusts), each vehicle's FC also reports the wind it flies in to the ground station at
1 Hz of simulated time, as WIND_COV from sysid *i*, compid 1, through the hosted radio's
ground-station node but not on the air (:meth:`~sim_bridge.hub.RadioHub.send_wind`).

Each vehicle's FC also reports its battery (:mod:`flightcore.battery`, drained by
:class:`~sim_bridge.fleet.FleetSim`) to its companion at 1 Hz of simulated time: SYS_STATUS
then BATTERY_STATUS (id 0), in the datagram of that tick's state, before ATTITUDE
(:func:`battery_messages`; docs/protocol.md).

The scenario's ``[[faults]]`` are the bridge's to play, as in the batch engine
(:mod:`sim_bridge.kernel`): ``companion-lost`` gets no states, is not waited for, flies the
failsafe and its radio node is silent; ``radio-silent`` only silences the node;
``motor-off`` zeroes the vehicle's inputs.

Every wait is a ``select`` with a timeout, so the loop never hangs.
"""

from __future__ import annotations

import gc
import math
import select
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

from flightcore.battery import CHARGE_CRITICAL, BatteryState
from flightcore.frames import attitude_to_mavlink, position_paper_to_ned, velocity_paper_to_ned
from mavio.link import Link, mavlink2
from mavio.loop import check_spin_window, settle_gc, spin_ready

from . import kernel
from .batch import fault_arrays
from .fleet import SETTLE_PERIODS, FleetSim, failsafe_input
from .hub import RadioHub

MAX_SELECT_S = 0.05  # the longest the loop sleeps before looking at its flags again
# what the flight-controller links decode as mavio.fastpath.LeanMessage: the answer of every tick
LEAN_MESSAGES = (mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS,)
MAX_ABS_CONTROL = 100.0  # |thrust| (weights) and |tau| (rad/s^2) beyond this are refused
LATE_SLIP_S = 1.0  # real time: a loop this far behind the clock restarts its schedule
GCS_SYNC_REPEAT_S = 0.5  # gcs_lockstep: an unanswered TIMESYNC request is sent again this often (wall s)
WIND_PERIOD_S = 1.0  # simulated seconds between WIND_COV reports
BATTERY_PERIOD_S = 1.0  # simulated seconds between SYS_STATUS + BATTERY_STATUS reports
UINT16_MAX, INT16_MAX = 65535, 32767
NO_ERROR_SENSORS = 0x7FFFFFFF  # SYS_STATUS health bits of every sensor (bit 31 is EXTENSION_USED, not a sensor)


def battery_messages(mav, b: BatteryState, k: int) -> tuple:
    """SYS_STATUS and BATTERY_STATUS (id 0) of vehicle index ``k``'s pack, encoded with
    ``mav`` (a pymavlink MAVLink): voltage mV, current cA, consumed mAh, energy hJ, remaining
    percent (rounded), time remaining s, charge state against ``[battery]``'s thresholds; the
    battery sensor is present and enabled, healthy unless the charge is critical; sensors not
    present are reported healthy (no error: MAVProxy would otherwise announce a fence breach)."""
    v = float(b.voltage_v[k])
    i = float(b.current_a[k])
    pct = int(round(float(b.remaining_pct[k])))
    state = int(b.charge_state()[k])
    mv = max(0, min(UINT16_MAX - 1, int(round(v * 1000.0))))
    ca = max(-1, min(INT16_MAX, int(round(i * 100.0))))
    sensor = mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
    health = (NO_ERROR_SENSORS & ~sensor) | (sensor if state < CHARGE_CRITICAL else 0)
    sys_status = mav.sys_status_encode(sensor, sensor, health, 0, mv, ca, pct, 0, 0, 0, 0, 0, 0)
    cells = b.cfg.cells
    cell_mv = max(0, min(UINT16_MAX - 1, int(round(v * 1000.0 / cells))))
    voltages = [cell_mv] * min(cells, 10) + [UINT16_MAX] * (10 - min(cells, 10))
    voltages_ext = [cell_mv] * max(0, min(cells - 10, 4)) + [0] * (4 - max(0, min(cells - 10, 4)))
    status = mav.battery_status_encode(
        0, mavlink2.MAV_BATTERY_FUNCTION_ALL, mavlink2.MAV_BATTERY_TYPE_LIPO, INT16_MAX, voltages, ca,
        int(round(float(b.consumed_mah[k]))), int(round(float(b.energy_j[k]) / 100.0)), pct,
        int(min(2**31 - 1, round(float(b.time_remaining_s()[k])))), state, voltages_ext, 0, 0)
    return sys_status, status


@dataclass(frozen=True)
class BridgeOptions:
    """lockstep: True for lockstep, False for real time; duration_s: simulated seconds;
    failsafe_timeout_s: wall seconds of silence before a companion is lost;
    startup_timeout_s: wall seconds to wait for first HEARTBEATs, and for each companion's
    first answer (its law may still be compiling); heartbeat_period_s: FC HEARTBEAT period;
    spin_s: lockstep: wall seconds to poll for the companions' answers before sleeping
    (:mod:`mavio.loop`; 0: always sleep); gcs_lockstep: lockstep: the ground station
    answers every tick at which the radio delivers to it (:mod:`sim_bridge.hub`);
    stagger_start_s: real time: vehicle i's flight controller boots (i-1) x this after the
    start (no state before; its ``time_boot_ms`` counts from its boot; motors off)."""

    lockstep: bool = True
    duration_s: float = 60.0
    failsafe_timeout_s: float = 2.0
    startup_timeout_s: float = 30.0
    heartbeat_period_s: float = 1.0
    spin_s: float = 0.0  # always sleep: polling cost CPU and gained no speed (docs/performance.md)
    gcs_lockstep: bool = False
    stagger_start_s: float = 0.0

    def __post_init__(self):
        for name in ("duration_s", "failsafe_timeout_s", "startup_timeout_s", "heartbeat_period_s"):
            v = getattr(self, name)
            if not v > 0:
                raise ValueError(f"{name}={v!r} must be a positive number of seconds")
        check_spin_window(self.spin_s)
        if not (math.isfinite(self.stagger_start_s) and self.stagger_start_s >= 0):
            raise ValueError(f"stagger_start_s={self.stagger_start_s!r} must be a number of seconds >= 0")
        if self.stagger_start_s > 0 and self.lockstep:
            raise ValueError(f"stagger_start_s={self.stagger_start_s!r} needs real time (lockstep=False)")


@dataclass
class VehicleFC:
    """Bridge-side state of one vehicle's flight controller link."""

    sysid: int
    link: Link
    heard: bool = False  # a HEARTBEAT from the companion arrived
    lost: bool = False
    answered_tick: int = -1  # lockstep: last tick answered
    answers: int = 0
    stale: int = 0  # answers for a tick other than the current one
    foreign: int = 0  # frames from another sysid on this link
    foreign_sysid: int | None = None  # the last such frame's sysid (a companion started with another --sysid)
    bad_controls: int = 0  # HIL_ACTUATOR_CONTROLS with non-finite or absurd controls: not an answer
    controls: np.ndarray = field(default_factory=lambda: np.zeros(4))
    last_answer_wall: float | None = None
    rejoined_wall: float = 0.0  # lockstep: a rejoined companion's wait restarts here
    armed: bool = False
    failsafe_ticks: int = 0
    events: list = field(default_factory=list)  # (t_s, "lost" | "rejoined")
    last_stamp_us: int = -1  # time_usec of the last actuator command
    on_time: int = 0  # real time: states answered within one control period of being sent
    missed: int = 0  # real time: states answered later than that, or never (deadline missed)
    awaiting: dict = field(default_factory=dict)  # real time: time_usec -> wall time the state was sent
    missed_by_s: dict = field(default_factory=dict)  # real time: second of the run -> deadlines missed in it
    boot_ms: int = 0  # the run's time (ms) at which its flight controller's clock started
    first_answer_t: float | None = None  # simulated time (s) of its first answer (a late companion's is > 0)


class Bridge:
    """Flight controllers of a fleet (see module docstring). ``log`` takes one-line messages.

    Clocks come from the constructor, as the companion's Runner takes its own: ``clock``
    (monotonic seconds) paces the schedule and the timeouts, ``unix_clock`` is what received
    frames are stamped on (the kernel's receive times) and anchors the radio's tlog. Only a
    ``select``'s own wait is measured on the real clock: it waits real time."""

    def __init__(self, fleet: FleetSim, links: Mapping[int, Link], hub: RadioHub | None,
                 options: BridgeOptions, clock: Callable[[], float] = time.monotonic,
                 log: Callable[[str], None] | None = None, unix_clock: Callable[[], float] = time.time):
        if sorted(links) != list(range(1, fleet.n + 1)):
            raise ValueError(f"links for sysids {sorted(links)}; expected 1..{fleet.n}")
        self.fleet = fleet
        self.fc = {i: VehicleFC(i, links[i]) for i in sorted(links)}
        for v in self.fc.values():  # the answers of every tick: no pymavlink objects (mavio.fastpath.LeanMessage)
            set_lean = getattr(v.link, "set_lean", None)
            if set_lean is not None:
                set_lean(LEAN_MESSAGES)
        self.hub = hub
        self.opt = options
        if hub is not None:  # wall-clock traffic stays off the simulated air (sim_bridge/hub.py)
            hub.lockstep = options.lockstep
            hub.gcs_lockstep = options.lockstep and options.gcs_lockstep
        self.gcs_left_at: float | None = None  # gcs_lockstep: simulated time the GCS left the lockstep
        self.clock = clock  # the schedule, timeouts and wall_s (monotonic)
        self.unix_clock = unix_clock  # what frames are stamped with: the tlog anchor, real-time deadlines
        self.log = log or (lambda msg: None)
        self.n_ticks = fleet.timing.ticks(options.duration_s)
        for i, v in self.fc.items():  # the simulated ms at which each flight controller boots (stagger_start_s)
            v.boot_ms = int(round((i - 1) * options.stagger_start_s * 1000.0))
        self.inputs = np.zeros((fleet.n, 4))
        self.stop_signal: int | None = None
        self.wall_s = 0.0
        self.cpu_s = 0.0  # CPU seconds (user + system) of this process during the last run
        self.slips = 0
        self.late_ticks = 0  # real time: ticks that started more than one control period late
        self.max_late_s = 0.0  # real time: the latest a tick started, wall s behind the schedule
        self._fds = [v.link.fileno() for v in self.fc.values()] + (hub.fds() if hub else [])
        self._poll = select.poll()  # readiness without a read attempt on every idle socket
        for fd in self._fds:
            self._poll.register(fd, select.POLLIN)
        # (descriptor, vehicle, whether its link may hold parsed frames after a read: not one
        # parsing whole datagrams, whose drain(reads=1) leaves nothing behind; at 20 vehicles a
        # look at each costs)
        self._link_fds = [(v.link.fileno(), v, not getattr(v.link, "whole_datagrams", False))
                          for v in self.fc.values()]
        self._buffering = [v for _, v, buffers in self._link_fds if buffers]
        self._next_hb_sim = 0.0
        self._next_wind_sim = 0.0
        self._next_battery_sim = 0.0
        self._next_hb_wall = 0.0
        self._rt_wall0 = 0.0
        self._running = False  # real time: radio frames go on the air as they arrive once running
        self.sample_sink: Callable[[float, np.ndarray], None] | None = None  # (t_s, states (N, 12))
        self._sunk = 0  # the fleet's samples given to sample_sink so far
        self._faults = fault_arrays(fleet.mission)
        self._faulty = [i for i in self.fc if self._faults[0][i] > self._faults[0][i - 1]]
        self.fault_bits: dict[int, int] = {}  # sysid -> kernel.FAULT_* bits active this tick
        if hub is None and any(f.kind != "motor-off" for f in fleet.mission.scenario.faults):
            raise ValueError("faults of kind companion-lost or radio-silent need the bridge's radio "
                             "(no --no-radio): an external radio cannot be silenced")

    # ------------------------------------------------------------ public
    def request_stop(self, signum: int) -> None:
        """Ask the loop to stop at its next look (safe from a signal handler)."""
        self.stop_signal = signum

    def wait_for_companions(self, timeout_s: float | None = None, settle_s: float = 0.2) -> list[int]:
        """Wait for every companion's first HEARTBEAT on its FC link and (with a hub) for a
        first frame on its radio link, so the hub knows where to deliver; then ``settle_s``
        more, so first-contact frames that race the start are not replayed as tick-0 traffic.
        Returns the sysids with no FC HEARTBEAT (a missing radio peer is only logged)."""
        limit = self.opt.startup_timeout_s if timeout_s is None else timeout_s
        end = self.clock() + limit
        settle_end = None
        while self.stop_signal is None:
            self._service(0.0)
            missing = [i for i, v in self.fc.items() if not v.heard]
            no_radio = [i for i in self.fc if self.hub is not None and i in self.hub.endpoints
                        and self.hub.endpoints[i].peer is None]
            now = self.clock()
            if not missing and not no_radio and settle_end is None:
                settle_end = now + settle_s
            if settle_end is not None and now >= settle_end:
                return []
            if now >= end:
                if not missing and no_radio:
                    self.log(f"no radio traffic yet from companion(s) {', '.join(map(str, no_radio))}; "
                             "their radio deliveries start when they first send")
                    return []
                return missing
            if now >= self._next_hb_wall:
                self._send_heartbeats()
                self._next_hb_wall = now + self.opt.heartbeat_period_s
            self._select(min(end - now, MAX_SELECT_S))
        return [i for i, v in self.fc.items() if not v.heard]

    def run(self) -> str:
        """Fly until the duration ends ("duration") or a stop is requested ("signal")."""
        if self.hub is not None:
            self.hub.read()
            self.hub.drop_pending()  # traffic from before the start is not replayed
            self.hub.time_anchor_s = self.unix_clock()  # tlog stamps: sim time from the wall-clock start
            self.hub.hold_nodes = frozenset(self.fc)  # each vehicle's radio datagram goes with its state
        settle_gc()  # no full collection of the start-up objects mid-run (mavio.loop)
        wall0 = self.clock()
        cpu0 = time.process_time()
        self._next_hb_wall = wall0
        self._rt_wall0 = wall0
        self._running = True
        try:
            while self.fleet.tick < self.n_ticks and self.stop_signal is None:
                self._tick()
        finally:
            self._running = False
            self._bookkeeping()
            gc.unfreeze()  # what settle_gc froze is collectable again (in-process runs, tests)
            self.wall_s = self.clock() - wall0
            self.cpu_s = time.process_time() - cpu0
            if self.hub is not None:
                self.hub.release_all()
                self.hub.hold_nodes = frozenset()
                self.hub.flush()
        return "duration" if self.fleet.tick >= self.n_ticks else "signal"

    @property
    def sim_speed(self) -> float:
        """Simulated seconds per wall second of the last run."""
        return self.fleet.t_s / self.wall_s if self.wall_s > 0 else float("inf")

    # ------------------------------------------------------------ one tick
    def _tick(self) -> None:
        f = self.fleet
        k = f.tick
        t = f.t_s
        if not self.opt.lockstep:
            due = self._rt_wall0 + t
            self._sleep_until(due)
            if self.clock() - due > LATE_SLIP_S:
                # restarted before anything is read: what arrived during the stall goes on the
                # air at this tick's time, not at the stall's wall time (which would run the
                # radio ahead of the simulated clock by the stall and silence it as long again)
                self._rt_wall0 = self.clock() - t
                self.slips += 1
                self.log(f"real time: the loop fell more than {LATE_SLIP_S} s behind at t={t:.2f} s; "
                         "restarting the schedule")
            self._service(0.0)  # answers already waiting are scored by their arrival, not missed
            self._score_deadlines()
            late = self.clock() - due
            self.max_late_s = max(self.max_late_s, late)
            if late > f.tick_s:
                self.late_ticks += 1
        self._service(0.0)
        self._update_faults(t)
        if self.hub is not None:
            self.hub.submit(self._radio_time(t))
            xyz = f.states[:, 0:3].tolist()
            for i in self.fc:
                self.hub.set_position(i, xyz[i - 1])
            self._maybe_wind(t)
            self.hub.deliver(self._radio_time(t))
        meas = f.measured()
        ms = int(round(t * 1000.0))
        battery = self._battery_due(t)
        for i, v in self.fc.items():
            if self._cut_off(i) or ms < v.boot_ms:  # lost by a fault, or not booted yet
                continue
            own_ms = ms - v.boot_ms  # its flight controller's time_boot_ms
            if self.hub is not None:
                self.hub.release(i)  # its neighbours' frames due by now, right before its state
            if not self.opt.lockstep:  # before the send: the answer may come before it returns
                v.awaiting[own_ms * 1000] = self.unix_clock()
            self._send_state(v, meas[i - 1], own_ms, battery)
        if self.hub is not None:
            self.hub.release_all()  # the nodes that got no state this tick (lost, not booted)
        self._maybe_heartbeat(t)
        self._bookkeeping()  # while the companions compute
        if self.opt.lockstep:
            self._await_answers(k)
            if self.hub is not None:
                # what the companions sent before their answers (one readiness check, not a
                # failed read on every idle radio socket)
                self.hub.read(self._readable())
                self.hub.submit(t)
        self._choose_inputs(k, t)
        if self.hub is not None:
            self.hub.maybe_flush()
        f.advance(self.inputs)  # (samples on the way: given to sample_sink while the companions compute)

    def _bookkeeping(self) -> None:
        """What no message of the tick waits for, done once its states are sent: the battery
        drain of the periods flown since the last (every ``SETTLE_PERIODS``; a battery report
        reads it settled) and the trajectory samples the last period took."""
        f = self.fleet
        f.settle(at_least=SETTLE_PERIODS)
        while self.sample_sink is not None and self._sunk < f.samples_taken:
            self.sample_sink(*f.sample(self._sunk))
            self._sunk += 1

    def _cut_off(self, sysid: int) -> bool:
        """The vehicle's companion is lost by a [[faults]] entry now."""
        return bool(self.fault_bits.get(sysid, 0) & kernel.FAULT_COMPANION_LOST)

    def _update_faults(self, t: float) -> None:
        """The [[faults]] active at ``t``; log and record each change; silence radio nodes."""
        if not self._faulty:
            return
        fptr, t0, t1, kind = self._faults
        names = {b: k for k, b in kernel.FAULT_KINDS.items()}
        for i in self._faulty:
            bits = int(kernel.fault_flags(i - 1, t, fptr, t0, t1, kind))
            old = self.fault_bits.get(i, 0)
            if bits != old:
                for b, name in names.items():
                    if (bits ^ old) & b:
                        what = "starts" if bits & b else "ends"
                        self.fc[i].events.append((round(t, 6), f"fault {name} {what}"))
                        self.log(f"vehicle {i}: fault {name} {what} at t={t:.2f} s")
                self.fault_bits[i] = bits
        if self.hub is not None:
            self.hub.muted = {i for i, b in self.fault_bits.items()
                              if b & (kernel.FAULT_COMPANION_LOST | kernel.FAULT_RADIO_SILENT)}

    def _score_deadlines(self) -> None:
        """Real time: a state still unanswered one control period after it was sent missed
        its deadline (answers are scored as they arrive, in :meth:`_handle`). Deadline
        times are UNIX seconds: the answers carry their kernel receive time
        (:meth:`mavio.link.Link.enable_rx_timestamps`), so a bridge that reads late does
        not count its own delay against the companion."""
        limit = self.unix_clock() - self.fleet.tick_s
        for v in self.fc.values():
            if v.awaiting and min(v.awaiting.values()) < limit:
                for stamp in [s for s, sent in v.awaiting.items() if sent < limit]:
                    del v.awaiting[stamp]
                    if v.answers and not v.lost:
                        _missed(v, stamp)

    def _score_answer(self, v: VehicleFC, stamp_us: int, arrived_s: float) -> None:
        """Real time: the control deadline of one state is met when its answer arrives
        within one control period of the state being sent (start-up and lost spells
        are not scored)."""
        sent = v.awaiting.pop(stamp_us, None)
        if sent is None or not v.answers or v.lost:
            return
        if arrived_s - sent <= self.fleet.tick_s:
            v.on_time += 1
        else:
            _missed(v, stamp_us)

    def _radio_time(self, t: float) -> float:
        """Real time: the medium runs on the wall clock, never behind itself."""
        if self.hub is None:
            return t
        return max(t, self.hub.medium.now_s)

    def _await_answers(self, k: int) -> None:
        """Lockstep: service the links until every live companion has answered tick k (and,
        with gcs_lockstep, the ground station its TIMESYNC request, sent again every
        GCS_SYNC_REPEAT_S while unanswered)."""
        start = self.clock()
        next_sync_repeat = start + GCS_SYNC_REPEAT_S
        hub = self.hub
        while self.stop_signal is None:
            pending = [v for v in self.fc.values()
                       if not v.lost and v.answered_tick != k and not self._cut_off(v.sysid)]
            gcs = hub is not None and hub.gcs_lockstep and hub.gcs_awaiting is not None
            if not pending and not gcs:
                return
            now = self.clock()
            wake = now + MAX_SELECT_S
            for v in pending:
                limit = self.opt.failsafe_timeout_s if v.answers else self.opt.startup_timeout_s
                since = max(start, v.rejoined_wall)
                if now - since >= limit:
                    self._declare_lost(v, self.fleet.t_s, now - since)
                else:
                    wake = min(wake, since + limit)
            if gcs and hub is not None:
                limit = self.opt.failsafe_timeout_s if hub.counters.gcs_answers else self.opt.startup_timeout_s
                if now >= next_sync_repeat:
                    hub.repeat_gcs_sync()
                    next_sync_repeat = now + GCS_SYNC_REPEAT_S
                wake = min(wake, next_sync_repeat)
                if now - start >= limit:
                    hub.gcs_lockstep, hub.gcs_awaiting = False, None
                    self.gcs_left_at = self.fleet.t_s
                    self.log(f"ground station: no TIMESYNC answer for {now - start:.2f} s at "
                             f"t={self.fleet.t_s:.2f} s; it leaves the lockstep (its frames go on the air "
                             "as they arrive)")
                    gcs = False
                else:
                    wake = min(wake, start + limit)
            if all(v.lost or v.answered_tick == k for v in pending) and not gcs:
                return
            self._select(max(0.0, wake - now), spin_s=self.opt.spin_s)
            self._service(0.0)
            if self.hub is not None:
                self.hub.maybe_flush()

    def _choose_inputs(self, k: int, t: float) -> None:
        now = self.clock()
        for i, v in self.fc.items():
            row = self.inputs[i - 1]
            bits = self.fault_bits.get(i, 0)
            if bits & kernel.FAULT_COMPANION_LOST:
                failsafe_input(self.fleet.states[i - 1], row)
                v.failsafe_ticks += 1
                continue
            if bits & kernel.FAULT_MOTOR_OFF or t * 1000.0 < v.boot_ms - 0.5:  # motors off, or not booted
                row[:] = 0.0
                continue
            if self.opt.lockstep:
                ok = not v.lost and v.answered_tick == k
            else:
                last = v.last_answer_wall
                fresh = last is not None and now - last <= self.opt.failsafe_timeout_s
                if not fresh and v.answers and not v.lost:
                    self._declare_lost(v, t, now - (last if last is not None else now))
                elif fresh and v.lost:
                    self._rejoin(v, t)
                ok = fresh
            if ok:
                row[:] = v.controls
            else:
                failsafe_input(self.fleet.states[i - 1], row)
                v.failsafe_ticks += 1

    def _declare_lost(self, v: VehicleFC, t: float, silent_s: float) -> None:
        v.lost = True
        v.events.append((round(t, 6), "lost"))
        self.log(f"vehicle {v.sysid}: companion silent for {silent_s:.2f} s at t={t:.2f} s; "
                 "failsafe (level, thrust 0.9 weights)")

    def _rejoin(self, v: VehicleFC, t: float) -> None:
        v.lost = False
        v.rejoined_wall = self.clock()
        v.events.append((round(t, 6), "rejoined"))
        self.log(f"vehicle {v.sysid}: companion answered again at t={t:.2f} s; rejoined")

    # ------------------------------------------------------------ links
    def _readable(self) -> set:
        """The link and radio descriptors readable now (one poll, no read attempt)."""
        return {fd for fd, _ in self._poll.poll(0)}

    def _select(self, timeout_s: float, spin_s: float = 0.0) -> None:
        """Wait until a link or radio socket is readable, at most ``timeout_s``; poll for
        the first ``spin_s`` of it instead of sleeping (:func:`mavio.loop.spin_ready`)."""
        for v in self._buffering:  # frames pymavlink already holds need no wait
            if v.link.pending():
                return
        if spin_s > 0 and timeout_s > 0:
            t0 = time.monotonic()
            if spin_ready(self._fds, min(timeout_s, spin_s)):
                return
            timeout_s -= time.monotonic() - t0
        try:
            select.select(self._fds, [], [], max(0.0, min(timeout_s, MAX_SELECT_S)))
        except InterruptedError:  # pragma: no cover - PEP 475 retries; a signal sets a flag
            pass

    def _sleep_until(self, deadline: float) -> None:
        while self.stop_signal is None:
            now = self.clock()
            if now >= deadline:
                return
            self._select(deadline - now)
            self._service(0.0)

    def _service(self, timeout_s: float) -> None:
        """Read every link and radio socket with data waiting (waiting at most ``timeout_s``)."""
        if timeout_s > 0:
            self._select(timeout_s)
        ready = self._readable()
        for fd, v, buffers in self._link_fds:
            if fd in ready or (buffers and v.link.pending()):
                for msg in v.link.drain(reads=1):  # a further datagram: the next pass's poll
                    self._handle(v, msg)
        if self.hub is not None and self.hub.read(ready) and self._running and not self.opt.lockstep:
            # real time: on the air as they arrive; delivered at the next tick, before its
            # states (as in lockstep): a companion wakes once per period for both, not once
            # per neighbour's burst (it stamps what it hears with its last step's time anyway);
            # never past the tick being waited for (after a stall the wall clock is ahead of
            # it until the schedule restarts: the medium would run ahead, silent as long again)
            self.hub.submit(self._radio_time(min(self.clock() - self._rt_wall0, self.fleet.t_s)))

    def _handle(self, v: VehicleFC, msg) -> None:
        if msg.get_srcSystem() != v.sysid:
            v.foreign += 1
            v.foreign_sysid = msg.get_srcSystem()
            return
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            v.heard = True
        elif kind == "HIL_ACTUATOR_CONTROLS":
            controls = msg.controls[0:4]
            c0, c1, c2, c3 = controls
            # (NaN and infinities fail the bound too)
            if not (abs(c0) <= MAX_ABS_CONTROL and abs(c1) <= MAX_ABS_CONTROL and abs(c2) <= MAX_ABS_CONTROL
                    and abs(c3) <= MAX_ABS_CONTROL):
                v.bad_controls += 1  # refused: the vehicle keeps waiting / flies the failsafe
                return
            v.controls[:] = controls
            v.armed = bool(msg.mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            v.last_answer_wall = self.clock()
            v.last_stamp_us = int(msg.time_usec)
            if not self.opt.lockstep:
                self._score_answer(v, v.last_stamp_us, getattr(msg, "_timestamp", None) or self.unix_clock())
            if not v.answers:
                v.first_answer_t = round(self.fleet.t_s, 6)
                if self._running and not self.opt.lockstep and self.fleet.t_s * 1000.0 > v.boot_ms + 1000.0:
                    self.log(f"vehicle {v.sysid}: first answer from its companion at t={self.fleet.t_s:.2f} s "
                             "(it started after the clock); it flew the failsafe until now")
            v.answers += 1
            if self.opt.lockstep:
                k = self.fleet.tick
                if msg.time_usec == int(round(self.fleet.t_s * 1000.0)) * 1000:
                    v.answered_tick = k
                else:
                    v.stale += 1
                if v.lost:
                    self._rejoin(v, self.fleet.t_s)

    def _battery_due(self, t: float) -> bool:
        """The 1 Hz SYS_STATUS + BATTERY_STATUS go out at this tick (simulated time)."""
        if t + 1e-9 < self._next_battery_sim:
            return False
        while self._next_battery_sim <= t + 1e-9:
            self._next_battery_sim += BATTERY_PERIOD_S
        return True

    def _send_state(self, v: VehicleFC, s: np.ndarray, time_boot_ms: int, battery: bool = False) -> None:
        """ATTITUDE + LOCAL_POSITION_NED of state ``s`` (paper frame) in one write, after the
        battery reports when they are due (the companion's step that follows has them)."""
        r = s.tolist()
        # ATTITUDE: angles and rates are shared by the paper and NED frames (flightcore.frames);
        # its angles in common.xml's ranges, a flipped vehicle's too (the same rotation)
        x, y, z_ned = position_paper_to_ned(r[0], r[1], r[2])
        vx, vy, vz_ned = velocity_paper_to_ned(r[6], r[7], r[8])
        att = (time_boot_ms, *attitude_to_mavlink(r[3], r[4], r[5]), r[9], r[10], r[11])
        state = ((mavlink2.MAVLink_attitude_message, att),
                 (mavlink2.MAVLink_local_position_ned_message, (time_boot_ms, x, y, z_ned, vx, vy, vz_ned)))
        if not battery:
            v.link.send_fields(state)
            return
        with v.link.batch():  # serial: one write for all
            for msg in battery_messages(v.link.mav, self.fleet.battery, v.sysid - 1):
                v.link.send(msg)
            v.link.send_fields(state)

    def _maybe_wind(self, t: float) -> None:
        """WIND_COV of every vehicle to the ground station, once per simulated second."""
        f = self.fleet
        if self.hub is None or not f.have_wind or t + 1e-9 < self._next_wind_sim:
            return
        while self._next_wind_sim <= t + 1e-9:
            self._next_wind_sim += WIND_PERIOD_S
        std = float(f.mission.scenario.wind.gust_std_mps)
        w = f.wind
        self.hub.send_wind(self._radio_time(t), {
            i: (float(w[i - 1, 0]), float(w[i - 1, 1]), float(-w[i - 1, 2]), std, std, float(f.states[i - 1, 2]))
            for i in self.fc})

    def _maybe_heartbeat(self, t: float) -> None:
        now = self.clock()
        if t + 1e-9 >= self._next_hb_sim or now >= self._next_hb_wall:
            self._send_heartbeats()
            while self._next_hb_sim <= t + 1e-9:
                self._next_hb_sim += self.opt.heartbeat_period_s
            self._next_hb_wall = now + self.opt.heartbeat_period_s

    def announce_end(self) -> None:
        """One HEARTBEAT in MAV_STATE_POWEROFF on every FC link: the run is over, so the
        companions do not take the links' silence (or a serial hang-up) that follows for a
        lost autopilot (companion/runner.py)."""
        for v in self.fc.values():
            try:
                v.link.send(v.link.mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC,
                                                        mavlink2.MAV_MODE_FLAG_HIL_ENABLED, 0,
                                                        mavlink2.MAV_STATE_POWEROFF))
            except OSError:
                pass

    def _send_heartbeats(self) -> None:
        for v in self.fc.values():
            base = mavlink2.MAV_MODE_FLAG_HIL_ENABLED
            if v.armed:
                base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
            state = (mavlink2.MAV_STATE_CRITICAL if v.lost else
                     mavlink2.MAV_STATE_ACTIVE if v.armed else mavlink2.MAV_STATE_STANDBY)
            v.link.send(v.link.mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR,
                                                    mavlink2.MAV_AUTOPILOT_GENERIC, base, 0, state))

    # ------------------------------------------------------------ report
    def report(self) -> dict:
        """Per-vehicle link statistics, events and battery for summary.json."""
        b = self.fleet.battery
        return {str(i): {"answers": v.answers, "first_answer_t": v.first_answer_t,
                         "stale_answers": v.stale, "foreign_frames": v.foreign,
                         "failsafe_ticks": v.failsafe_ticks, "lost_at_end": v.lost,
                         "deadline_on_time": v.on_time, "deadline_missed": v.missed,
                         "deadline_missed_by_s": [[k, n] for k, n in sorted(v.missed_by_s.items())],
                         "events": [{"t": t, "event": e} for t, e in v.events],
                         "link_received": v.link.counters.received, "link_sent": v.link.counters.sent,
                         "bad_frames": v.link.counters.bad_frames, "bad_controls": v.bad_controls,
                         "drops": dict(getattr(v.link.counters, "drops", {})),
                         "signing": _signing_counters(v.link),
                         "battery": {"remaining_pct": round(float(b.remaining_pct[i - 1]), 3),
                                     "consumed_mah": round(float(b.consumed_mah[i - 1]), 2),
                                     "voltage_v": round(float(b.voltage_v[i - 1]), 3)}}
                for i, v in self.fc.items()}


def _missed(v: VehicleFC, stamp_us: int) -> None:
    """A missed deadline of ``v``'s state stamped ``stamp_us`` (its own clock), counted in
    the run's second it was flown at."""
    v.missed += 1
    k = (stamp_us // 1000 + v.boot_ms) // 1000
    v.missed_by_s[k] = v.missed_by_s.get(k, 0) + 1


def silence_reason(v: VehicleFC) -> str:
    """Why no HEARTBEAT of ``v``'s companion was heard, from what its FC link did receive: the
    datagrams never arrived (a wrong address, a firewall, no companion), or they arrived and
    were dropped (another signing key, none, another --sysid, not MAVLink 2)."""
    signer = getattr(v.link, "signer", None)
    sc = signer.counters if signer is not None else None
    why = []
    if sc is not None and sc.bad_signature:
        why.append(f"{sc.bad_signature} frame(s) signed with another key (copy this bridge's key file to the "
                   "companion: --key)")
    if sc is not None and sc.unsigned:
        why.append(f"{sc.unsigned} unsigned frame(s) (a companion started without --key; this bridge signs)")
    if sc is not None and (sc.replay or sc.future):
        why.append(f"{sc.replay + sc.future} frame(s) with a signing timestamp out of range (is that "
                   "machine's clock set? signing timestamps are wall clock)")
    if v.foreign:
        why.append(f"{v.foreign} frame(s) from sysid {v.foreign_sysid} (a companion started with "
                   f"--sysid {v.foreign_sysid} sends to vehicle {v.sysid}'s port)")
    bad = v.link.counters.bad_frames
    if bad:
        why.append(f"{bad} malformed frame(s) (not MAVLink 2?)")
    if why:
        return f"vehicle {v.sysid}: dropped " + ", ".join(why)
    if v.link.counters.received:
        return f"vehicle {v.sysid}: {v.link.counters.received} frame(s), none a HEARTBEAT"
    return (f"vehicle {v.sysid}: nothing received (no companion sends there: check its --autopilot address "
            "and that the port is open to it)")


def _signing_counters(link) -> dict | None:
    """What a link's signer dropped, by reason (None: the link does not sign)."""
    signer = getattr(link, "signer", None)
    return signer.counters.as_dict() if signer is not None else None
