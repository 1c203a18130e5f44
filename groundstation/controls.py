"""Controls: what the operator's keys and entries do, without any UI.

It owns the yaw stick and turns requests into the messages of :mod:`groundstation.commands`,
sent through a sender (``send(msg) -> bool``: the :class:`~groundstation.worker.LinkWorker`)
and noted in the :class:`~groundstation.fleet.FleetModel`'s event log. The Textual app calls
it from key bindings and widget messages, and :meth:`Controls.tick` every 50 ms; tests call
it directly.

A formation change is a sequence of fleet-wide changes, one parameter at a time: each is
one PARAM_SET to target_system 0 (the fleet-wide form: the leader coordinates it and the
companions apply it together or not at all, companion/agreement.py), done when every vehicle
has echoed the new value; the next one is sent then. A change not done within
``FLEET_RETRY_S`` is sent again (so is one the companions aborted because a vehicle did not
answer), at most ``FLEET_ATTEMPTS`` times in all; a refusal stops the sequence.

Bursts (the parameter requests at first contact are eight per vehicle) go through an outbox
drained at ``OUTBOX_PER_TICK`` frames per tick: the radio's transmit queue holds 16 frames
(docs/radio.md), so a burst sent at once would be cut. A COMMAND_LONG without its
COMMAND_ACK after ``COMMAND_RETRY_S`` is sent again (with ``confirmation`` counting the
retransmissions, as the MAVLink command protocol asks).

The kill switch (:meth:`Controls.kill`) is a forced disarm, COMMAND_LONG ARM_DISARM with
param1 = 0 and param2 = 21196 (the companions disarm at once, in the air too): it cancels
every command still being retried to its vehicles (a TAKEOFF resent after a kill would fly
again), is sent at once, around the outbox, to each vehicle's sysid and, for the whole
fleet, to target_system 0 as well (a kill of some vehicles sends each two copies instead),
and again every ``KILL_REPEAT_S`` to each vehicle whose HEARTBEAT has not shown it disarmed
since, for at most ``KILL_TIMEOUT_S``. The outbox waits while a kill is under way, so the
radio's queue carries the kill first. Every outcome is logged: each vehicle's disarmed
HEARTBEAT and how long after the first send it came, the vehicles that never showed one.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

from mavio.link import mavlink2 as mav

from . import commands
from .fleet import FleetModel
from .formation import (PARAM_KEYS, FormationContext, FormationSettings, LiveState, Plan, Verdict, check, plan,
                        simulate, with_preview)

STICK_STEP = 0.25  # latch step of [ and ], fraction of full deflection
STICK_PERIOD_S = 0.1  # MANUAL_CONTROL at 10 Hz while the stick is off centre
STICK_RELEASE_FRAMES = 3  # r = 0 frames sent after centring
SPRING_HOLD_S = 0.6  # { and } deflect fully until this long after the last (auto-repeated) press
DEFAULT_STICK_RATE_RADPS = 0.5  # YAW_STICK_RATE until the leader echoes its own
REQUESTED_PARAMS = tuple(PARAM_KEYS) + ("YAW_STICK_RATE", "LEADER_SYSID")
OUTBOX_PER_TICK = 3  # frames per 50 ms tick: 60 frames/s, well inside the radio's budget
OUTBOX_PER_TICK_LOW_TXBUF = 1  # when the radio reports txbuf below 50 %
REQUEST_RETRY_S = 5.0
COMMAND_RETRY_S = 1.5
COMMAND_ATTEMPTS = 3
FLEET_RETRY_S = 2.0  # a retry of a change under way is harmless (the same hash: no new proposal)
FLEET_ATTEMPTS = 10
FORCE_DISARM_MAGIC = commands.FORCE_DISARM_MAGIC
KILL_REPEAT_S = 0.15  # a kill is sent again this often to every vehicle not yet seen disarmed
KILL_TIMEOUT_S = 3.0  # ... for this long after the first send
KILL_PER_ROUND = 8  # direct copies per round (with the target-0 one): inside the radio's 16-frame queue


@dataclass
class FleetSet:
    """One fleet-wide PARAM_SET (target_system 0) under way: done when ``ids`` all echoed it."""

    name: str
    value: float
    ids: list
    sent_s: float
    attempts: int = 1


@dataclass
class PendingCommand:
    msg: Any  # a pymavlink COMMAND_LONG
    sent_s: float
    attempts: int = 1


class Kill:
    """A forced disarm under way (module docstring). It runs where the frames are: the
    :class:`~groundstation.worker.LinkWorker`'s thread feeds it every HEARTBEAT as it is
    received (:meth:`observe`) and sends what :meth:`due` returns, so neither the repeats nor
    the timing wait for the UI; without a worker, :meth:`Controls.tick` does both.

    ``pending`` sysid -> copies sent so far; ``done`` sysid -> seconds from the first send to
    the receipt of its first disarmed HEARTBEAT; ``timed_out`` the vehicles never seen so."""

    def __init__(self, ids: list[int], fleet: bool, started_s: float):
        self.ids = list(ids)
        self.fleet = fleet  # the whole fleet: a target_system 0 copy each round too
        self.started_s = started_s
        self.next_s = started_s
        self.pending: dict[int, int] = {i: 0 for i in ids}
        self.copies: dict[int, int] = {}  # sysid -> copies sent before it showed disarmed
        self.done: dict[int, float] = {}
        self.timed_out: list[int] = []
        self.rounds = 0
        self.turn = 0  # where the next round's direct copies start (fleets beyond KILL_PER_ROUND)
        self.lock = threading.Lock()

    @property
    def finished(self) -> bool:
        return not self.pending

    def add(self, ids: list[int], fleet: bool, now_s: float) -> None:
        """Another kill while this one is under way: its vehicles join, the next round is now."""
        with self.lock:
            self.fleet = self.fleet or fleet
            for i in ids:
                if i not in self.pending and i not in self.done:
                    self.ids.append(i)
                    self.pending[i] = 0
            self.next_s = now_s

    def observe(self, sysid: int, t_s: float, armed: bool) -> None:
        """A HEARTBEAT of ``sysid`` received at ``t_s``."""
        if armed or t_s < self.started_s or sysid not in self.pending:
            return
        with self.lock:
            if sysid in self.pending:
                self.copies[sysid] = self.pending.pop(sysid)
                self.done[sysid] = t_s - self.started_s

    def observe_frames(self, items) -> None:
        for t_s, m in items:
            if m.get_type() == "HEARTBEAT":
                self.observe(m.get_srcSystem(), t_s, bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED))

    def due(self, now_s: float) -> list:
        """The copies to send now: a round every KILL_REPEAT_S until KILL_TIMEOUT_S."""
        with self.lock:
            if not self.pending or now_s < self.next_s:
                return []
            if now_s - self.started_s > KILL_TIMEOUT_S:
                self.timed_out = sorted(self.pending)
                self.pending.clear()
                return []
            conf = min(self.rounds, 255)
            out = [commands.kill(0, conf)] if self.fleet else []
            pending = list(self.pending)
            start = self.turn % len(pending)
            chosen = (pending[start:] + pending[:start])[:KILL_PER_ROUND]
            twice = not self.fleet and 2 * len(chosen) <= KILL_PER_ROUND  # two copies a round each, like 0 + i
            for i in chosen * (2 if twice else 1):
                out.append(commands.kill(i, conf))
                self.pending[i] += 1
            self.turn = start + KILL_PER_ROUND
            self.rounds += 1
            self.next_s = now_s + KILL_REPEAT_S
            return out


@dataclass
class YawStick:
    """The virtual yaw stick: ``latched`` in [-1, 1] (moved by [ ]) plus a spring deflection."""

    latched: float = 0.0
    spring: float = 0.0
    spring_until_s: float = -math.inf
    release_left: int = 0
    next_send_s: float = -math.inf

    def value(self, now_s: float) -> float:
        if now_s < self.spring_until_s:
            return max(-1.0, min(1.0, self.spring))
        return self.latched


class Controls:
    """Operator actions on ``model`` through ``sender``. ``clock()`` is the source's clock."""

    def __init__(self, model: FleetModel, sender, context: FormationContext, clock):
        self.model = model
        self.sender = sender
        self.context_base = context
        self.clock = clock
        self.stick = YawStick()
        self.selected: int | None = None
        self.outbox: deque = deque()
        self.pending_commands: dict[tuple[int, int], PendingCommand] = {}
        self._requested: dict[int, float] = {}  # sysid -> when its parameters were requested
        self.fleet_queue: deque = deque()  # (name, value) of the formation change still to send
        self.fleet_set: FleetSet | None = None
        self.fleet_done: list[tuple[FleetSet, str]] = []  # each fleet-wide set sent and how it ended
        self.kill_state: Kill | None = None  # the kill under way (or the last one, finished)
        self.kills: list[Kill] = []  # every kill, finished or not (tests, reports)
        self._kill_attached = False  # the link worker runs it (else tick does)
        self._kill_logged: set = set()  # vehicles of the kill under way whose disarm was logged
        self._kill_reported: Kill | None = None  # the kill whose end was logged
        try:
            self.base_settings = context.base()
        except Exception:  # noqa: BLE001 - the CLI checked the scenario; tests may pass none
            self.base_settings = FormationSettings()

    # ------------------------------------------------------------------ helpers
    def _send(self, msg, what: str | None = None) -> bool:
        ok = self.sender.send(msg)
        if what is not None:
            self.model.log(self.clock(), f"sent {what}" if ok else f"not sent (no link): {what}")
        return ok

    def sim_ms(self) -> int:
        """The fleet's simulated time (ms) to stamp commands with; 0 before any is heard."""
        t = self.model.sim_time_s
        return 0 if t is None else int(round(t * 1000))

    def vehicle_ids(self) -> list[int]:
        """Every vehicle heard, or the scenario's 1..N before any is."""
        if self.model.vehicles:
            return sorted(self.model.vehicles)
        n = self.context_base.vehicles
        if n is None:
            try:
                from flightcore import scenario as scen

                n = scen.load(self.context_base.scenario, list(self.context_base.overrides)).vehicles.count
            except Exception:  # noqa: BLE001
                n = 1
        return list(range(1, n + 1))

    def targets(self, all_vehicles: bool) -> list[int]:
        if all_vehicles:
            return self.vehicle_ids()
        return [self.selected] if self.selected is not None else []

    @property
    def leader(self) -> int:
        return self.model.leader_sysid

    def context(self) -> FormationContext:
        n = max(self.model.vehicles) if self.model.vehicles else self.context_base.vehicles
        return FormationContext(self.context_base.scenario, self.context_base.overrides, n)

    # ------------------------------------------------------------------ per-vehicle commands
    def _command(self, msg, what: str) -> None:
        self._send(msg, what)
        self.pending_commands[(msg.target_system, msg.command)] = PendingCommand(msg, self.clock())

    def _retry_commands(self, now: float) -> None:
        for key, pc in list(self.pending_commands.items()):
            ack = self.model.acks.get(key)
            if ack is not None and ack[1] >= pc.sent_s:
                del self.pending_commands[key]
            elif now - pc.sent_s > COMMAND_RETRY_S:
                if pc.attempts >= COMMAND_ATTEMPTS:
                    del self.pending_commands[key]
                    self.model.log(now, f"no COMMAND_ACK from {key[0]} for command {key[1]} after "
                                        f"{pc.attempts} attempts", severity=4)
                    continue
                pc.msg.confirmation = pc.attempts
                pc.attempts += 1
                pc.sent_s = now
                self.outbox.append(pc.msg)

    def arm(self, all_vehicles: bool = False, armed: bool = True, ids: list[int] | None = None) -> list[int]:
        """ARM_DISARM to the selected vehicle, all of them, or ``ids``; returns who."""
        ids = self.targets(all_vehicles) if ids is None else ids
        for i in ids:
            self._command(commands.arm(i, armed), f"{'ARM' if armed else 'DISARM'} -> {i}")
        return ids

    def takeoff(self, all_vehicles: bool = False, altitude_m: float = 0.0, ids: list[int] | None = None) -> list[int]:
        ids = self.targets(all_vehicles) if ids is None else ids
        for i in ids:
            self._command(commands.takeoff(i, altitude_m), f"TAKEOFF -> {i}")
        return ids

    def land(self, all_vehicles: bool = False, ids: list[int] | None = None) -> list[int]:
        ids = self.targets(all_vehicles) if ids is None else ids
        for i in ids:
            self._command(commands.land(i), f"LAND -> {i}")
        return ids

    def describe(self, ids: list[int]) -> str:
        """``1 (FLYING), 2 (ARMED), 3 (not heard)``: the vehicles a confirmation names."""
        out = []
        for i in ids:
            v = self.model.vehicles.get(i)
            out.append(f"{i} ({'not heard' if v is None else v.mode})")
        return ", ".join(out)

    # ------------------------------------------------------------------ the kill switch
    def kill(self, all_vehicles: bool = False, ids: list[int] | None = None) -> list[int]:
        """Forced disarm (module docstring) of the selected vehicle, the whole fleet, or
        ``ids``; returns who. Sent now; :meth:`tick` repeats it until each is seen disarmed."""
        ids = self.targets(all_vehicles) if ids is None else list(ids)
        if not ids:
            return ids
        now = self.clock()
        for key in [k for k in self.pending_commands if all_vehicles or k[0] in ids]:
            del self.pending_commands[key]  # no retried ARM / TAKEOFF after a kill
        self.outbox = deque(m for m in self.outbox if not (
            m.get_type() == "COMMAND_LONG" and (all_vehicles or m.target_system in ids)))
        self._kill_tick(now)  # a kill just finished is logged before another starts
        k = self.kill_state
        if k is not None and not k.finished:  # a kill under way takes the new vehicles on
            k.add(ids, all_vehicles, now)
        else:
            k = self.kill_state = Kill(ids, all_vehicles, now)
            self._kill_logged = set()
            self.kills.append(k)
            attach = getattr(self.sender, "run_kill", None)
            self._kill_attached = attach is not None
            if attach is not None:
                attach(k)  # the link worker repeats it and watches the HEARTBEATs
        who = f"ALL {len(ids)} vehicles ({', '.join(map(str, ids))}) and target 0" if all_vehicles else \
            f"vehicle{'s' if len(ids) > 1 else ''} {', '.join(map(str, ids))}"
        self.model.log(now, f"KILL: forced disarm (param2={FORCE_DISARM_MAGIC}) -> {who}",
                       severity=mav.MAV_SEVERITY_CRITICAL)
        for m in k.due(now):  # the first round at once, from here
            self._send(m)
        return ids

    def _kill_tick(self, now: float) -> None:
        """Log what the kill under way has come to; without a link worker, run it from here."""
        k = self.kill_state
        if k is None or self._kill_reported is k:
            return
        if not self._kill_attached:
            for i in list(k.pending):
                v = self.model.vehicles.get(i)
                for t, armed in (v.beats if v is not None else ()):
                    k.observe(i, t, armed)
            for m in k.due(now):
                self._send(m)
        with k.lock:
            done = sorted(k.done.items(), key=lambda x: x[1])
            timed_out, finished = list(k.timed_out), k.finished
        for i, dt in done:
            if i not in self._kill_logged:
                self._kill_logged.add(i)
                n = k.copies.get(i, 0)
                self.model.log(now, f"KILL: vehicle {i} disarmed (HEARTBEAT) {dt:.2f} s after the kill, "
                                    f"{n} cop{'y' if n == 1 else 'ies'} sent to it")
        if not finished:
            return
        self._kill_reported = k
        if timed_out:
            self.model.log(now, f"KILL: no disarmed HEARTBEAT from vehicle(s) {', '.join(map(str, timed_out))} "
                                f"{KILL_TIMEOUT_S:g} s after the kill ({k.rounds} rounds sent): may still be armed",
                           severity=mav.MAV_SEVERITY_CRITICAL)
        else:
            self.model.log(now, f"KILL: all {len(k.ids)} vehicle(s) disarmed within {max(k.done.values()):.2f} s "
                                f"({k.rounds} round(s))", severity=mav.MAV_SEVERITY_NOTICE)

    @property
    def killing(self) -> bool:
        """A kill is under way (until its end is logged)."""
        return self.kill_state is not None and self._kill_reported is not self.kill_state

    def request_params(self) -> None:
        """Ask each newly heard vehicle for its formation parameters (PARAM_REQUEST_READ),
        and again every ``REQUEST_RETRY_S`` until it has answered for FORM_SHAPE."""
        now = self.clock()
        for sysid, v in self.model.vehicles.items():
            asked = self._requested.get(sysid)
            if asked is None or ("FORM_SHAPE" not in v.params and now - asked > REQUEST_RETRY_S):
                self._requested[sysid] = now
                for name in REQUESTED_PARAMS:
                    if name not in v.params:
                        self.outbox.append(commands.param_request_read(sysid, name))

    def tick(self) -> int:
        """Every 50 ms: the yaw stick, the kill, command retries, the fleet-wide parameter
        sequence, then up to OUTBOX_PER_TICK queued frames. Returns the number of frames sent."""
        sent = int(self.stick_tick())
        now = self.clock()
        self._kill_tick(now)
        if self.killing:
            return sent  # the radio's queue is the kill's
        self._retry_commands(now)
        self._fleet_tick(now)
        budget = OUTBOX_PER_TICK if self.model.radio.txbuf >= 50 else OUTBOX_PER_TICK_LOW_TXBUF
        while self.outbox and budget > 0:
            self._send(self.outbox.popleft())
            budget -= 1
            sent += 1
        return sent

    # ------------------------------------------------------------------ leader inputs
    def waypoint(self, x_m: float, y_m: float, altitude_m: float | None = None) -> bool:
        """CM reference (x, y) paper frame; altitude (up) or None to keep the current one."""
        alt = "" if altitude_m is None else f", alt {altitude_m:g} m"
        return self._send(commands.cm_waypoint(self.leader, x_m, y_m, altitude_m, self.sim_ms()),
                          f"CM waypoint ({x_m:g}, {y_m:g}){alt} -> {self.leader}")

    def heading(self, yaw_rad: float) -> bool:
        return self._send(commands.heading(self.leader, yaw_rad, self.sim_ms()),
                          f"heading {yaw_rad:+.3f} rad ({math.degrees(yaw_rad):+.1f} deg) -> {self.leader}")

    def stick_rate_radps(self) -> float:
        v = self.model.leader()
        return v.params.get("YAW_STICK_RATE", DEFAULT_STICK_RATE_RADPS) if v else DEFAULT_STICK_RATE_RADPS

    def stick_step(self, direction: int) -> float:
        """Move the latched stick one step left (-1) or right (+1); returns the new value."""
        s = self.stick
        s.latched = max(-1.0, min(1.0, round((s.latched + direction * STICK_STEP) / STICK_STEP) * STICK_STEP))
        s.next_send_s = -math.inf
        if s.latched == 0.0:
            s.release_left = STICK_RELEASE_FRAMES
        return s.latched

    def stick_spring(self, direction: int) -> None:
        """Full deflection while the key is held (auto-repeat); back to the latch after."""
        s = self.stick
        s.spring = float(direction)
        s.spring_until_s = self.clock() + SPRING_HOLD_S
        s.next_send_s = -math.inf

    def stick_centre(self) -> None:
        s = self.stick
        s.latched, s.spring_until_s = 0.0, -math.inf
        s.release_left = STICK_RELEASE_FRAMES
        s.next_send_s = -math.inf

    def stick_tick(self) -> bool:
        """Called often (>= 10 Hz): sends MANUAL_CONTROL when due; True if it sent."""
        s, now = self.stick, self.clock()
        r = s.value(now)
        if now < s.next_send_s:
            return False
        if r == 0.0:
            if s.release_left <= 0:
                return False
            s.release_left -= 1
        else:
            s.release_left = STICK_RELEASE_FRAMES
        # drift-free 10 Hz on a coarser tick: the next slot follows the last one, not now
        s.next_send_s = s.next_send_s + STICK_PERIOD_S if now - s.next_send_s < STICK_PERIOD_S else now + STICK_PERIOD_S
        return self._send(commands.manual_control(self.leader, r))

    # ------------------------------------------------------------------ formation
    def current_settings(self) -> FormationSettings:
        """The scenario's formation with the parameters the leader echoed applied."""
        s = self.base_settings
        v = self.model.leader() or (self.model.sorted_vehicles()[0] if self.model.vehicles else None)
        if v is not None:
            for name in PARAM_KEYS:
                if name in v.params:
                    s = s.with_param(name, v.params[name])
        return s

    def preview(self, settings: FormationSettings) -> Verdict:
        return check(self.context(), settings)

    def live_state(self, cm_reference: tuple[float, float] | None = None,
                   altitude_m: float | None = None) -> LiveState:
        """What a preview starts from: the fleet's live states, clock and CM reference (or
        a CM waypoint's ``cm_reference`` and ``altitude_m``)."""
        n = self.context().vehicles  # the highest sysid heard (None: nobody yet)
        cm = self.model.cm_reference() if cm_reference is None else cm_reference
        return LiveState(self.model.states(n) if n else None, self.model.sim_time_s, cm, altitude_m)

    def plan_formation(self, settings: FormationSettings) -> Plan:
        """The verdict, the PARAM_SETs and the preview (the simulated check from the live
        states) of a change; nothing is sent (:meth:`send_formation` sends it)."""
        return plan(self.context(), self.current_settings(), settings, self.live_state())

    def apply_formation(self, settings: FormationSettings) -> Plan:
        """Plan and send at once, without the console's second confirmation (scripts, tests)."""
        return self.send_formation(self.plan_formation(settings))

    def send_formation(self, p: Plan) -> Plan:
        """Send a planned change to every vehicle if the verdict allows; nothing otherwise.
        The simulated check's warning and the preview's figures are logged."""
        now = self.clock()
        if not p.ok:
            self.model.log(now, f"formation change not sent: {p.verdict.text if not p.verdict.ok else p.note}")
            return p
        ids = self.vehicle_ids()
        self.fleet_queue = deque(p.sets)  # parameter by parameter: every vehicle passes the same states
        self.fleet_set = None
        self.model.log(now, f"formation change queued for {len(ids)} vehicles: "
                            + ", ".join(f"{k}={v:g}" for k, v in p.sets) + f"; {p.verdict.check}")
        if p.verdict.figures:
            self.model.log(now, f"preview: {p.verdict.figures}")
        if p.verdict.warning:
            self.model.log(now, f"warning: {p.verdict.warning}", severity=mav.MAV_SEVERITY_WARNING)
        self._fleet_next(now)
        return p

    def preview_waypoint(self, x_m: float, y_m: float, altitude_m: float | None = None) -> Verdict:
        """The preview of a CM waypoint: the current formation flown from the live states to
        (x, y) and ``altitude_m`` (None: kept). Nothing is sent."""
        ctx, settings = self.context(), self.current_settings()
        v = check(ctx, settings)
        if not v.ok:
            return v
        return with_preview(v, simulate(ctx, settings, self.live_state((x_m, y_m), altitude_m)))

    def _fleet_next(self, now: float) -> None:
        if not self.fleet_queue:
            self.fleet_set = None
            return
        name, value = self.fleet_queue.popleft()
        ids = self.vehicle_ids()
        for i in ids:
            self.model.expect_param(i, name, value, now, fleet=True)
        self.fleet_set = FleetSet(name, value, ids, now)
        self.outbox.append(commands.param_set(0, name, value, target_component=0))

    def _fleet_tick(self, now: float) -> None:
        """The fleet-wide change under way: next one when every vehicle echoed it, again after
        FLEET_RETRY_S (or an abort for a silence), stop at a refusal or after FLEET_ATTEMPTS."""
        fs = self.fleet_set
        if fs is None:
            return
        found = [self.model.params.get((i, fs.name)) for i in fs.ids]
        reqs = [r for r in found if r is not None]
        if all(r.status == "accepted" for r in reqs):
            self.model.log(now, f"{fs.name}={fs.value:g} applied by vehicles {', '.join(str(i) for i in fs.ids)} "
                                f"({fs.attempts} PARAM_SET{'s' if fs.attempts > 1 else ''})")
            self.fleet_done.append((fs, "applied"))
            self._fleet_next(now)
            return
        refused = [r for r in reqs if r.status == "refused"]
        if refused:
            self.model.log(now, f"formation change stopped at {fs.name}={fs.value:g}: {refused[0].reason}",
                           severity=4)
            self.fleet_done.append((fs, "refused"))
            self.fleet_queue.clear()
            self.fleet_set = None
            return
        again = any(r.retry for r in reqs) or now - fs.sent_s > FLEET_RETRY_S
        if not again:
            return
        if fs.attempts >= FLEET_ATTEMPTS:
            missing = ", ".join(str(r.sysid) for r in reqs if r.status != "accepted")
            self.model.log(now, f"formation change stopped at {fs.name}={fs.value:g}: no echo from vehicle(s) "
                                f"{missing} after {fs.attempts} attempts", severity=4)
            for r in reqs:
                if r.status == "pending":
                    r.status, r.reason = "refused", "no echo"
            self.fleet_done.append((fs, "no echo"))
            self.fleet_queue.clear()
            self.fleet_set = None
            return
        for r in reqs:
            r.retry = False
        fs.attempts += 1
        fs.sent_s = now
        self.outbox.append(commands.param_set(0, fs.name, fs.value, target_component=0))
