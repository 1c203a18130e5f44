"""One formation configuration for the whole fleet: its id, its changes, its disagreements.

The fleet-wide parameters (``Param.fleet``: formation, topology, gains, saturation levels,
leader) and the rest of the fleet part of the scenario (:mod:`flightcore.fleetconfig`)
make up the *formation configuration*; its id is a version (0 at start, +1 per change)
and a hash. :class:`FleetAgreement` owns this vehicle's view of it (docs/companion.md,
Fleet configuration; docs/protocol.md, Fleet configuration):

* **id on the air**: NAMED_VALUE_INT ``CFG_VER`` (version) then ``CFG_ID`` (hash, int32),
  same ``time_boot_ms``, at 1 Hz in the vehicle's slot and at once after every change; a
  receiver takes a pair only when both halves carry the same ``time_boot_ms``.
* **a change is two-phase**: a PARAM_SET of a fleet-wide parameter (to this vehicle, or to
  target_system 0 when this vehicle coordinates: the leader, or the lowest live sysid
  while the leader is not heard) makes this vehicle the coordinator. It checks the value
  here (range, resolve), then PROPOSEs it on the radio (COMMAND_LONG ``MAV_CMD_USER_1``
  every ``PROPOSE_RETRY_S``); every live vehicle that agrees with it checks the same
  value on its own configuration, must get the same new hash and answers COMMAND_ACK
  ACCEPTED (DENIED with a STATUSTEXT if not; TEMPORARILY_REJECTED while bound to another
  change). All acknowledged within ``ACK_TIMEOUT_S``: COMMIT (``MAV_CMD_USER_2``, with the
  change and the commit time ``COMMIT_LEAD_S`` ahead, repeated every ``COMMIT_RETRY_S``
  until every other vehicle of the fleet answered it, required or not, at most until
  ``COMMIT_TAIL_S`` after it) and every vehicle applies it at the first step at or after
  that time; the coordinator answers the PARAM_SET with the new value. A vehicle that heard
  none of the COMMITs in time applies the same change late: at the first COMMIT it hears,
  at the first id it hears of a vehicle flying it (it acknowledged it), or by the vote
  (docs/companion.md, Fleet configuration: when a change is late). A refusal or
  a silence: ABORT (``MAV_CMD_USER_3``, ``ABORT_COPIES`` times) and the PARAM_SET is
  answered with the unchanged value and a STATUSTEXT ``NAME refused: ...``. A change
  needs a strict majority of ``vehicles.count`` (coordinator included) to acknowledge it.
* **disagreement is a fault**: a neighbour whose reported hash differs from this vehicle's
  for ``GRACE_S`` (its report heard after this vehicle's last change) is announced
  (STATUSTEXT naming both ids and sysids). The vote over this vehicle and every neighbour
  heard within ``REPORT_STALE_S`` decides: a strict majority shares this vehicle's hash:
  the odd ones leave the consensus until they agree; a majority shares another hash: this
  vehicle is the odd one, leaves every neighbour out (so it holds position: "hears no
  one") and adopts the majority's configuration (a change it acknowledged with that hash,
  or every fleet-wide parameter read from a majority vehicle with PARAM_REQUEST_READ,
  checked against the hash); no majority: every vehicle holds until the operator resolves
  it (a PARAM_SET of the parameter that differs).

Pure: the companion clock comes in (seconds, and ms of the step), messages go out as
:class:`~companion.model.Outgoing`; no link, no wall clock.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from flightcore import fleetconfig
from flightcore.errors import FormationError
from mavio.link import MAV_COMP_ID_ONBOARD_COMPUTER, mavlink2 as mav

from . import messages, params
from .config import Setup
from .model import GROUND_PORTS, Counters, Outgoing, Port
from .neighbours import NeighbourTable
from .reference import ReferenceState

CMD_PROPOSE = mav.MAV_CMD_USER_1  # 31010
CMD_COMMIT = mav.MAV_CMD_USER_2  # 31011
CMD_ABORT = mav.MAV_CMD_USER_3  # 31012
COMMANDS = (CMD_PROPOSE, CMD_COMMIT, CMD_ABORT)

# companion-clock seconds (docs/companion.md, Fleet configuration)
PROPOSE_RETRY_S = 0.2  # PROPOSE again while acknowledgements are missing
ACK_TIMEOUT_S = 2.0  # every live vehicle must have acknowledged by then, else ABORT
COMMIT_LEAD_S = 2.0  # the commit time is this far after the decision
COMMIT_RETRY_S = 0.1  # COMMIT again until every vehicle acknowledged it, at most COMMIT_TAIL_S after the commit time
COMMIT_TAIL_S = 2.0
ABORT_COPIES = 3
ABORT_RETRY_S = 0.2
LOCK_S = ACK_TIMEOUT_S + COMMIT_LEAD_S + 1.0  # an acknowledgement binds for this long after the last PROPOSE
RECENT_S = 30.0  # changes seen are remembered this long (a vehicle that missed the COMMIT applies one)
REPORT_STALE_S = 3.5  # a neighbour's id counts in the vote this long after it was heard
SWITCH_S = 0.5  # a neighbour's id heard sooner than this after this vehicle's change does not vote
VOTE_PERIOD_S = 0.1  # the vote runs when an id is heard, after a change, and at least this often
STARTUP_S = 1.0  # after the first step, a vehicle not heard yet abstains (its first report is on its way)
FETCH_BATCH = 6  # PARAM_REQUEST_READs per round when adopting
FETCH_RETRY_S = 0.15
FETCH_TIMEOUT_S = 5.0
FETCH_FAIL_RETRY_S = 10.0
MAX_PARAM_ECHOES = 8  # PARAM_VALUEs announced after a change (the radio queue holds 16 frames)


class Host(Protocol):
    """What the agreement uses of a companion (``companion.vehicle.Companion``)."""

    sysid: int
    setup: Setup
    counters: Counters
    neighbours: NeighbourTable
    ref: ReferenceState

    @property
    def clock_s(self) -> float | None: ...
    def install(self, setup: Setup) -> None: ...
    def status(self, severity: int, text: str) -> list[Outgoing]: ...


@dataclass
class Peer:
    """A neighbour's last configuration id (companion-clock times)."""

    version: int
    digest: int
    t_heard: float
    t_since: float  # first heard with this hash (continuously since)


@dataclass(frozen=True)
class Change:
    """One fleet-wide change: parameter ``index`` to ``value`` gives configuration (version, digest)."""

    index: int
    value: float
    version: int
    digest: int
    origin: int  # the coordinator's sysid

    @property
    def key(self) -> tuple[int, int]:
        return self.version, self.digest

    def text(self) -> str:
        return f"{params.PARAMS[self.index].name}={self.value:g}"


@dataclass
class Coordination:
    """The change this vehicle coordinates."""

    change: Change
    requester: tuple[Port, int, int] | None  # port, sysid, compid of the PARAM_SET
    t_start: float
    required: set[int]  # the live vehicles that must acknowledge the PROPOSE
    others: set[int]  # every other vehicle of the fleet: told of the COMMIT until each has answered it
    acked: set[int] = field(default_factory=set)
    commit_acked: set[int] = field(default_factory=set)  # answered the COMMIT (applies it, or cannot here)
    state: str = "proposing"  # committing, aborting
    t_sent: float = -math.inf
    sends: int = 0
    commit_ms: int | None = None
    applied: bool = False


@dataclass
class Pending:
    """A change this vehicle acknowledged (or heard committed): applied at ``commit_ms``, or
    at once when a neighbour is heard flying it while no COMMIT was (``flown_by``)."""

    change: Change
    t_heard: float
    commit_ms: int | None = None
    flown_by: int | None = None  # a neighbour that reported the change's id: it was committed


@dataclass
class Fetch:
    """Adopting the majority's configuration: its fleet-wide parameters read from ``source``."""

    source: int
    version: int
    digest: int
    t_start: float
    values: dict = field(default_factory=dict)
    t_next: float = -math.inf


def _digest(setup: Setup) -> int:
    return fleetconfig.config_hash(setup.scenario)


def _f32(v: float) -> float:
    return float(np.float32(v))


class FleetAgreement:
    """Vehicle ``sysid``'s formation configuration and the protocol around it (module docstring)."""

    def __init__(self, sysid: int, setup: Setup):
        self.sysid = sysid
        self.version = 0
        self.digest = _digest(setup)
        self.changed_t: float | None = None  # companion time of the last change (None: none yet)
        self.peers: dict[int, Peer] = {}
        self._ver: dict[int, tuple[int, int]] = {}  # sysid -> (time_boot_ms, version) of its last CFG_VER
        self.coord: Coordination | None = None
        self.pending: Pending | None = None
        self.recent: dict[tuple[int, int], tuple[Change, float]] = {}
        self.fetch: Fetch | None = None
        self._fetch_failed: dict[int, float] = {}
        self.verdict = "agreed"  # agreed | odd | split
        self.majority: int | None = None
        self.excluded: set[int] = set()
        self._reported: dict[int, int] = {}  # neighbour -> the hash announced as a disagreement
        self._refused: set[tuple[int, int]] = set()  # proposals refused with a STATUSTEXT
        self.announce = False  # send the id with the next step
        self._started = False
        self._t_start: float | None = None  # companion time of the first step
        self._vote_due = True
        self._next_vote = -math.inf
        self.commits = 0
        self.aborts = 0
        self.adoptions = 0

    # ------------------------------------------------------------ views
    @property
    def id_text(self) -> str:
        return fleetconfig.id_text(self.version, self.digest)

    def report(self, t_ms: int) -> list[Outgoing]:
        """CFG_VER + CFG_ID on the radio and GCS links."""
        self.announce = False
        msgs = [messages.named_value_int(t_ms, "CFG_VER", self.version),
                messages.named_value_int(t_ms, "CFG_ID", self.digest)]
        return [Outgoing(p, m) for p in GROUND_PORTS for m in msgs]

    def reset(self) -> None:
        """The autopilot clock went back: forget what was heard and every change under way."""
        self.peers.clear()
        self._ver.clear()
        self.coord = self.pending = self.fetch = None
        self.recent.clear()
        self.changed_t = None
        self._started = False

    def coordinates(self, host: Host, t: float) -> bool:
        """Does this vehicle take a fleet-wide PARAM_SET sent to target_system 0? The leader
        does; while the leader is not heard, the lowest live sysid."""
        leader = host.setup.mission.leader + 1
        if leader == self.sysid:
            return True
        nb = host.neighbours
        if nb.fresh(leader, t):
            return False
        return all(self.sysid < s for s in range(1, host.setup.mission.n + 1) if s != self.sysid and nb.fresh(s, t))

    # ------------------------------------------------------------ reports
    def on_report(self, src: int, name: str, value: int, time_boot_ms: int, t: float | None) -> None:
        if t is None:
            return
        if name == "CFG_VER":
            self._ver[src] = (time_boot_ms, int(value))
            return
        ver = self._ver.get(src)
        if ver is None or ver[0] != time_boot_ms:
            return  # the CFG_VER of this report was lost
        self._vote_due = True
        p = self.peers.get(src)
        if p is None or p.digest != int(value):
            self.peers[src] = Peer(ver[1], int(value), t, t)
        else:
            p.version, p.t_heard = ver[1], t
        pd = self.pending
        if pd is not None and pd.commit_ms is None and pd.change.key == (ver[1], int(value)):
            pd.flown_by = src  # a vehicle flies a change only once it is committed: every COMMIT was lost here

    # ------------------------------------------------------------ PARAM_SET (ground station)
    def on_param_set(self, host: Host, port: Port, m, index: int) -> list[Outgoing]:
        """A PARAM_SET of fleet-wide parameter ``index`` for this vehicle (or target 0)."""
        t = host.clock_s if host.clock_s is not None else 0.0
        p = params.PARAMS[index]
        n = host.setup.mission.n
        leads = m.target_system == self.sysid or self.coordinates(host, t)
        try:
            value = params.checked(index, m.param_value)
            new = params.apply(host.setup, index, m.param_value)
        except (params.ParamRefused, FormationError) as exc:
            if not leads:
                return []
            if not math.isfinite(m.param_value):
                host.counters.nan_dropped += 1
            return self._refuse(host, port, index, f"{p.name} refused: {exc}")
        digest = _digest(new)
        c = self.coord
        if c is not None and c.state != "aborting":
            if c.change.digest == digest:  # the same change again (a ground station's retry)
                return self._echo(host, port, index, value) if c.state == "committing" else []
            if leads:
                return self._refuse(host, port, index, f"{p.name} refused: change {self._text(c.change)} "
                                                       f"{fleetconfig.BUSY}")
            return []
        pd = self.pending
        if pd is not None and self._bound(pd, t):
            if pd.change.digest == digest:
                return self._echo(host, port, index, value) if pd.commit_ms is not None else []
            if leads:
                return self._refuse(host, port, index, f"{p.name} refused: change {self._text(pd.change)} from "
                                                       f"vehicle {pd.change.origin} {fleetconfig.BUSY}")
            return []
        if digest == self.digest and self.verdict == "agreed" and not self.excluded:
            return self._echo(host, port, index, value)  # nothing to change (the value is the current one)
        if not leads:
            return []  # the coordinator proposes it; this vehicle answers at the commit
        change = Change(index, value, self.version + 1, digest, self.sysid)
        if n == 1:
            out = self._apply(host, change, t, "set")
            return self._echo(host, port, index, value) + out
        odd = self.excluded if self.verdict == "agreed" else set()  # kept out by the fleet's majority
        required = {s for s in range(1, n + 1) if s != self.sysid and host.neighbours.fresh(s, t) and s not in odd}
        if 2 * (1 + len(required)) <= n:
            return self._refuse(host, port, index,
                                f"{p.name} refused: a fleet-wide change needs a majority of the {n} vehicles "
                                f"and vehicle {self.sysid} hears {len(required)} other(s)")
        others = {s for s in range(1, n + 1) if s != self.sysid}
        self.coord = Coordination(change, (port, m.get_srcSystem(), m.get_srcComponent()), t, required, others,
                                  t_sent=t, sends=1)
        self.recent[change.key] = (change, t)
        return host.status(mav.MAV_SEVERITY_INFO, f"{change.text()}: proposing {self._text(change)}") + \
            self._send(CMD_PROPOSE, change, t)

    def _bound(self, pd: Pending, t: float) -> bool:
        """Is this vehicle bound by the change it acknowledged (committed or not expired)?"""
        return pd.commit_ms is not None or t - pd.t_heard <= LOCK_S

    def _text(self, change: Change) -> str:
        return fleetconfig.id_text(change.version, change.digest)

    def _echo(self, host: Host, port: Port, index: int, value: float | None = None) -> list[Outgoing]:
        v = params.value(host.setup, index) if value is None else _f32(value)
        return [Outgoing(port, messages.param_value(params.PARAMS[index].name, v, params.count(), index))]

    def _refuse(self, host: Host, port: Port, index: int, text: str) -> list[Outgoing]:
        host.counters.params_refused += 1
        return self._echo(host, port, index) + host.status(mav.MAV_SEVERITY_WARNING, text)

    # ------------------------------------------------------------ the protocol on the radio
    def _send(self, command: int, change: Change, t: float, commit_ms: int = 0, sends: int = 0) -> list[Outgoing]:
        hi, lo = fleetconfig.split_hash(change.digest)
        p6, p7 = (float(commit_ms >> 16), float(commit_ms & 0xFFFF)) if command == CMD_COMMIT else (0.0, 0.0)
        msg = mav.MAVLink_command_long_message(0, 0, command, min(sends, 255), float(change.index),
                                               change.value, float(change.version), hi, lo, p6, p7)
        return [Outgoing(Port.RADIO, msg)]

    def on_command(self, host: Host, src: int, m) -> list[Outgoing]:
        """COMMAND_LONG PROPOSE / COMMIT / ABORT from vehicle ``src``."""
        t = host.clock_s
        if t is None or m.target_system not in (0, self.sysid):
            host.counters.ignored += 1
            return []
        digest = fleetconfig.join_hash(m.param4, m.param5)
        vals = (m.param1, m.param2, m.param3)
        if digest is None or not all(math.isfinite(v) for v in vals) or int(m.param1) not in params.FLEET \
                or m.param1 != int(m.param1) or not 0 <= m.param3 < 2 ** 24 or m.param3 != int(m.param3):
            host.counters.nan_dropped += 1
            return []
        change = Change(int(m.param1), float(m.param2), int(m.param3), digest, src)
        if m.command == CMD_PROPOSE:
            return self._on_propose(host, change, t)
        if m.command == CMD_COMMIT:
            if not (0 <= m.param6 < 2 ** 16 and 0 <= m.param7 < 2 ** 16):
                host.counters.nan_dropped += 1
                return []
            return self._on_commit(host, change, (int(m.param6) << 16) | int(m.param7), t)
        return self._on_abort(host, change)

    def _ack(self, change: Change, result: int, command: int = CMD_PROPOSE) -> list[Outgoing]:
        return [Outgoing(Port.RADIO, mav.MAVLink_command_ack_message(
            command, result, 0, change.digest, change.origin, MAV_COMP_ID_ONBOARD_COMPUTER))]

    def _refuse_proposal(self, host: Host, change: Change, result: int, why: str) -> list[Outgoing]:
        out = self._ack(change, result)
        if change.key not in self._refused:
            self._refused.add(change.key)
            out += host.status(mav.MAV_SEVERITY_WARNING, f"change {self._text(change)} ({change.text()}) from "
                                                         f"vehicle {change.origin} refused: {why}")
        return out

    def _on_propose(self, host: Host, change: Change, t: float) -> list[Outgoing]:
        if change.digest == self.digest:
            return self._ack(change, mav.MAV_RESULT_ACCEPTED)  # applied already: a late copy
        pd = self.pending
        if pd is not None and pd.change.key == change.key:
            pd.t_heard = t
            return self._ack(change, mav.MAV_RESULT_ACCEPTED)
        c = self.coord
        if c is not None and c.state != "aborting":
            if c.change.key == change.key:  # two coordinators of one change
                return self._ack(change, mav.MAV_RESULT_ACCEPTED)
            return self._refuse_proposal(host, change, mav.MAV_RESULT_TEMPORARILY_REJECTED,
                                         f"coordinating {self._text(c.change)}")
        if pd is not None and self._bound(pd, t):
            return self._refuse_proposal(host, change, mav.MAV_RESULT_TEMPORARILY_REJECTED,
                                         f"bound to {self._text(pd.change)} from vehicle {pd.change.origin}")
        try:
            new = params.apply(host.setup, change.index, change.value)
        except (params.ParamRefused, FormationError) as exc:
            return self._refuse_proposal(host, change, mav.MAV_RESULT_DENIED, str(exc))
        here = _digest(new)
        if here != change.digest:
            return self._refuse_proposal(host, change, mav.MAV_RESULT_DENIED,
                                         f"here it gives #{fleetconfig.hash_text(here)} (vehicle {self.sysid} "
                                         f"flies {self.id_text})")
        self.pending = Pending(change, t)
        self.recent[change.key] = (change, t)
        return self._ack(change, mav.MAV_RESULT_ACCEPTED)

    def _on_commit(self, host: Host, change: Change, commit_ms: int, t: float) -> list[Outgoing]:
        """A COMMIT: the change is applied at ``commit_ms`` here if this vehicle acknowledged it
        or gets its hash. Answered either way (so the coordinator stops repeating it): ACCEPTED,
        or DENIED when this vehicle flies another configuration (the vote decides then)."""
        done = self._ack(change, mav.MAV_RESULT_ACCEPTED, CMD_COMMIT)
        if change.digest == self.digest:
            self.version = max(self.version, change.version)
            return done
        self.recent.setdefault(change.key, (change, t))
        pd = self.pending
        if pd is not None and pd.change.key == change.key:
            if pd.commit_ms is None:
                pd.commit_ms = commit_ms
            return done
        c = self.coord
        if c is not None and c.change.key == change.key and c.state == "proposing":
            c.state, c.commit_ms, c.t_sent = "committing", commit_ms, t  # another coordinator decided it
            return done
        try:  # not acknowledged here (not live at the proposal): applied if it gives the same hash here
            ok = _digest(params.apply(host.setup, change.index, change.value)) == change.digest
        except (params.ParamRefused, FormationError):
            ok = False
        if ok:
            self.pending = Pending(change, t, commit_ms)  # a committed change wins over one only proposed
            return done
        return self._ack(change, mav.MAV_RESULT_DENIED, CMD_COMMIT)

    def _on_abort(self, host: Host, change: Change) -> list[Outgoing]:
        pd = self.pending
        if pd is not None and pd.change.key == change.key and pd.commit_ms is None:
            self.pending = None
        return []

    def on_ack(self, host: Host, src: int, m) -> list[Outgoing]:
        """COMMAND_ACK of a PROPOSE or a COMMIT from vehicle ``src``."""
        c = self.coord
        if c is None or m.target_system != self.sysid or m.result_param2 != c.change.digest:
            return []
        if m.command == CMD_COMMIT:  # heard: ACCEPTED (applies it) or DENIED (another configuration there)
            c.commit_acked.add(src)
            return []
        if m.command != CMD_PROPOSE or c.state != "proposing":
            return []
        if m.result == mav.MAV_RESULT_ACCEPTED:
            c.acked.add(src)
        elif src in c.required:
            return self._abort(host, c, f"refused by vehicle {src}")
        return []

    def on_param_value(self, src: int, m) -> None:
        """PARAM_VALUE from vehicle ``src``: one answer of a fetch."""
        f = self.fetch
        if f is None or src != f.source:
            return
        index = m.param_index
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")
        if index in params.FLEET and params.PARAMS[index].name == name.rstrip("\x00") \
                and math.isfinite(m.param_value):
            f.values[index] = float(m.param_value)

    # ------------------------------------------------------------ every step
    def step(self, host: Host, t: float, t_ms: int) -> list[Outgoing]:
        """Timers of the change under way, the commit at its time, the vote, the adoption."""
        out: list[Outgoing] = []
        if not self._started:  # the first step: say which configuration this vehicle flies
            self._started = self.announce = True
            self._t_start = t
        c = self.coord
        if c is not None:
            out += self._coordinate(host, c, t, t_ms)
        pd = self.pending
        if pd is not None:
            if pd.commit_ms is not None and t_ms >= pd.commit_ms:
                self.pending = None
                out += self._apply(host, pd.change, t, f"from vehicle {pd.change.origin}")
            elif pd.commit_ms is None and pd.flown_by is not None:  # committed, its COMMITs missed: late
                self.pending = None
                out += self._apply(host, pd.change, t, f"from vehicle {pd.change.origin}, committed without "
                                                       f"vehicle {self.sysid} (vehicle {pd.flown_by} flies it)")
            elif pd.commit_ms is None and t - pd.t_heard > LOCK_S:
                self.pending = None
        if self.recent:
            for key in [k for k, (_, t0) in self.recent.items() if t - t0 > RECENT_S]:
                del self.recent[key]
        busy = self.coord is not None or self.pending is not None or self.verdict != "agreed" or self.excluded
        if busy or self._vote_due or t >= self._next_vote:  # a quiet fleet is counted 10 times a second
            self._vote_due, self._next_vote = False, t + VOTE_PERIOD_S
            out += self._vote(host, t)
        f = self.fetch
        if f is not None:
            out += self._fetch(host, f, t)
        return out

    def _coordinate(self, host: Host, c: Coordination, t: float, t_ms: int) -> list[Outgoing]:
        """The change this vehicle coordinates (``self.coord``) moves on."""
        out: list[Outgoing] = []
        if c.state == "proposing":
            if c.required <= c.acked:
                c.state, c.commit_ms, c.t_sent = "committing", t_ms + int(round(COMMIT_LEAD_S * 1000)), -math.inf
                if c.requester is not None:
                    out += self._echo(host, c.requester[0], c.change.index, c.change.value)
                out += host.status(mav.MAV_SEVERITY_INFO, f"{self._text(c.change)} acknowledged: commit at "
                                                          f"t={c.commit_ms / 1000:.2f} s")
            elif t - c.t_start >= ACK_TIMEOUT_S:
                missing = ", ".join(str(s) for s in sorted(c.required - c.acked))
                return self._abort(host, c, f"vehicle(s) {missing} {fleetconfig.NO_ANSWER} within {ACK_TIMEOUT_S:g} s")
            elif t - c.t_sent >= PROPOSE_RETRY_S:
                c.t_sent, c.sends = t, c.sends + 1
                out += self._send(CMD_PROPOSE, c.change, t, sends=c.sends - 1)
        commit_ms = c.commit_ms  # set with the committing state
        if c.state == "committing" and commit_ms is not None:
            tail_ms = commit_ms + int(round(COMMIT_TAIL_S * 1000))
            everyone = c.others <= c.commit_acked  # not only the required: any vehicle may hear and apply it
            if t - c.t_sent >= COMMIT_RETRY_S and t_ms <= tail_ms and not everyone:
                c.t_sent, c.sends = t, c.sends + 1
                out += self._send(CMD_COMMIT, c.change, t, commit_ms, c.sends - 1)
            if not c.applied and t_ms >= commit_ms:
                c.applied = True
                self.commits += 1
                out += self._apply(host, c.change, t, "coordinated here")
            if c.applied and (everyone or t_ms > tail_ms):
                self.coord = None
        elif c.state == "aborting":
            if c.sends >= ABORT_COPIES:
                self.coord = None
            elif t - c.t_sent >= ABORT_RETRY_S:
                c.t_sent, c.sends = t, c.sends + 1
                out += self._send(CMD_ABORT, c.change, t, sends=c.sends - 1)
        return out

    def _abort(self, host: Host, c: Coordination, reason: str) -> list[Outgoing]:
        """The change this vehicle coordinates (``self.coord``) is not made."""
        c.state = "aborting"
        self.aborts += 1
        name = params.PARAMS[c.change.index].name
        out: list[Outgoing] = []
        if c.requester is not None:
            out += self._echo(host, c.requester[0], c.change.index)
        out += host.status(mav.MAV_SEVERITY_WARNING,
                           f"{name} refused: fleet-wide change {self._text(c.change)} not made: {reason}")
        c.t_sent, c.sends = host.clock_s or 0.0, 1
        return out + self._send(CMD_ABORT, c.change, c.t_sent)

    # ------------------------------------------------------------ applying a configuration
    def _apply(self, host: Host, change: Change, t: float, why: str) -> list[Outgoing]:
        """Fly ``change`` (recomputed on the current Setup, which must give its hash)."""
        try:
            new = params.apply(host.setup, change.index, change.value)
        except (params.ParamRefused, FormationError) as exc:
            return host.status(mav.MAV_SEVERITY_CRITICAL, f"change {self._text(change)} not applied: {exc}")
        if _digest(new) != change.digest:
            return host.status(mav.MAV_SEVERITY_CRITICAL, f"change {self._text(change)} not applied: it gives "
                                                          f"#{fleetconfig.hash_text(_digest(new))} here")
        return self._install(host, new, change.version, t, f"{change.text()} {why}")

    def _install(self, host: Host, new: Setup, version: int, t: float, why: str) -> list[Outgoing]:
        old = host.setup
        try:
            host.install(new)
        except FormationError as exc:
            return host.status(mav.MAV_SEVERITY_CRITICAL, f"configuration v{version} not applied: {exc}")
        if new.scenario.formation.altitude != old.scenario.formation.altitude:
            host.ref.set_alt(None)  # the new formation altitude takes effect
        self.version, self.digest = version, _digest(new)
        self.changed_t = t
        self.announce = self._vote_due = True
        self.fetch = None
        if self.pending is not None and self.pending.change.digest == self.digest:
            self.pending = None
        out = host.status(mav.MAV_SEVERITY_NOTICE, f"configuration {self.id_text} applied: {why}")
        changed = [k for k in params.FLEET if params.value(old, k) != params.value(new, k)]
        for k in changed[:MAX_PARAM_ECHOES]:
            msg = messages.param_value(params.PARAMS[k].name, params.value(new, k), params.count(), k)
            out += [Outgoing(p, msg) for p in GROUND_PORTS]
        return out

    # ------------------------------------------------------------ the vote
    def _votes(self, p: Peer) -> bool:
        """Does the neighbour's id vote? Not when heard before this vehicle's last change can
        have reached it (``SWITCH_S``), nor when it is the id of a change this vehicle is
        bound to (it is on its way here): the neighbour abstains then."""
        if p.digest == self.digest:
            return True  # agreement is agreement, however recent
        ct = self.changed_t if self.changed_t is not None else -math.inf
        if p.t_heard < ct + SWITCH_S:
            return False
        coming = set()
        if self.pending is not None:
            coming.add(self.pending.change.digest)
        if self.coord is not None and self.coord.state != "aborting":
            coming.add(self.coord.change.digest)
        return p.digest not in coming

    def _vote(self, host: Host, t: float) -> list[Outgoing]:
        """Voters: this vehicle and every neighbour whose id was heard within REPORT_STALE_S
        (and votes); abstaining: the other live neighbours, and for ``STARTUP_S`` after the
        first step the vehicles not heard yet (their first reports follow the slots). A hash held by a strict majority
        of voters + abstainers wins; no hash can win even with every abstainer: split;
        otherwise the verdict waits (and stays what it was)."""
        n = host.setup.mission.n
        voters = {s: p for s, p in self.peers.items()
                  if s != self.sysid and 1 <= s <= n and t - p.t_heard <= REPORT_STALE_S and self._votes(p)}
        for p in voters.values():
            if p.digest == self.digest:
                self.version = max(self.version, p.version)  # the same configuration, a later count
        starting = self._t_start is not None and t - self._t_start < STARTUP_S  # the slots: not all heard yet
        abstain = [s for s in range(1, n + 1)
                   if s != self.sysid and s not in voters
                   and (host.neighbours.fresh(s, t) or (starting and s not in self.peers))]
        counts = Counter(p.digest for p in voters.values())
        counts[self.digest] += 1
        total = sum(counts.values()) + len(abstain)
        major = [d for d, k in counts.items() if 2 * k > total]
        if not major and any(2 * (k + len(abstain)) > total for k in counts.values()):
            return []  # undecided until the abstainers are heard
        self.majority = major[0] if major else None
        differ = {s: p for s, p in voters.items() if p.digest != self.digest}
        out: list[Outgoing] = []
        before = self.verdict
        if self.majority == self.digest:
            self.verdict = "agreed"
            self.excluded = set(differ)
            for s, p in differ.items():
                if self._reported.get(s) != p.digest:
                    self._reported[s] = p.digest
                    out += host.status(mav.MAV_SEVERITY_WARNING, f"configuration mismatch: vehicle {s} flies "
                                       f"{fleetconfig.id_text(p.version, p.digest)}, vehicle {self.sysid} "
                                       f"{self.id_text}: {s} out of the consensus")
            for s in [s for s in self._reported if s not in differ]:
                del self._reported[s]
                if s in voters:
                    out += host.status(mav.MAV_SEVERITY_NOTICE, f"configuration agreed: vehicle {s} flies "
                                                                f"{self.id_text}")
            self.fetch = None
            if before != "agreed":
                out += host.status(mav.MAV_SEVERITY_NOTICE, f"configuration {self.id_text} shared by "
                                                            f"{counts[self.digest]} of {total}: formation resumed")
        else:
            self.excluded = set(range(1, n + 1)) - {self.sysid}
            if self.majority is not None:
                self.verdict = "odd"
                out += self._adopt(host, self.majority, voters, t, before)
            else:
                self.verdict = "split"
                if before != "split":
                    groups = "; ".join(f"{', '.join(str(s) for s in self._holders(d, voters))} "
                                       f"{self._id_of(d, voters)}" for d in counts)
                    out += host.status(mav.MAV_SEVERITY_WARNING, f"configuration mismatch: no majority of the "
                                                                 f"{total} vehicles ({groups}): holding")
        for s in range(1, n + 1):
            if s != self.sysid:
                host.neighbours.set_agreed(s, s not in self.excluded)
        return out

    def _holders(self, digest: int, known: dict[int, Peer]) -> list[int]:
        mine = [self.sysid] if digest == self.digest else []
        return sorted([s for s, p in known.items() if p.digest == digest] + mine)

    def _id_of(self, digest: int, known: dict[int, Peer]) -> str:
        if digest == self.digest:
            return self.id_text
        return fleetconfig.id_text(max(p.version for p in known.values() if p.digest == digest), digest)

    def _adopt(self, host: Host, m: int, known: dict[int, Peer], t: float, before: str) -> list[Outgoing]:
        """This vehicle is the odd one: take the majority's configuration (hash ``m``)."""
        holders = [s for s in self._holders(m, known) if s != self.sysid]
        version = max(known[s].version for s in holders)
        out: list[Outgoing] = []
        if before != "odd" or (self.fetch is not None and self.fetch.digest != m):
            out += host.status(mav.MAV_SEVERITY_WARNING, f"configuration mismatch: vehicle(s) "
                               f"{', '.join(str(s) for s in holders)} fly {fleetconfig.id_text(version, m)}, vehicle "
                               f"{self.sysid} {self.id_text}: adopting theirs")
        for key, (change, _) in list(self.recent.items()):
            if change.digest != m:
                continue
            try:  # a change seen here and committed there
                ok = _digest(params.apply(host.setup, change.index, change.value)) == m
            except (params.ParamRefused, FormationError):
                ok = False
            if ok:
                return out + self._apply(host, change, t, f"from vehicle {change.origin}, committed without "
                                                          f"vehicle {self.sysid}")
            del self.recent[key]  # based on another configuration than this vehicle's
        f = self.fetch
        if f is not None and (f.digest != m or f.source not in holders):
            f = self.fetch = None
        if f is None and t - self._fetch_failed.get(m, -math.inf) >= FETCH_FAIL_RETRY_S:
            self.fetch = Fetch(holders[0], version, m, t)
        elif f is not None:
            f.version = max(f.version, version)
        return out

    def _fetch(self, host: Host, f: Fetch, t: float) -> list[Outgoing]:
        """The adoption under way (``self.fetch``): read the missing parameters, or install them."""
        missing = [k for k in params.FLEET if k not in f.values]
        if not missing:
            self.fetch = None
            try:
                new = params.apply_all(host.setup, f.values)
            except (params.ParamRefused, FormationError) as exc:
                self._fetch_failed[f.digest] = t
                return host.status(mav.MAV_SEVERITY_CRITICAL, f"cannot adopt {fleetconfig.id_text(f.version, f.digest)}"
                                                              f" of vehicle {f.source}: {exc}: holding")
            here = _digest(new)
            if here != f.digest:
                self._fetch_failed[f.digest] = t
                return host.status(mav.MAV_SEVERITY_CRITICAL,
                                   f"cannot adopt {fleetconfig.id_text(f.version, f.digest)} of vehicle {f.source}: "
                                   f"its parameters give #{fleetconfig.hash_text(here)} here, the configurations "
                                   f"differ in keys no parameter carries (scenario file?): holding")
            self.adoptions += 1
            return self._install(host, new, f.version, t, f"adopted from vehicle {f.source}")
        if t - f.t_start > FETCH_TIMEOUT_S:
            self.fetch = None
            return []
        if t < f.t_next:
            return []
        f.t_next = t + FETCH_RETRY_S
        return [Outgoing(Port.RADIO, mav.MAVLink_param_request_read_message(
            f.source, MAV_COMP_ID_ONBOARD_COMPUTER, params.PARAMS[k].name.encode("ascii"), k))
            for k in missing[:FETCH_BATCH]]
