"""The paper's yaw-coordination experiment (Section 4.2, Fig. 13), driven by the ground station.

``run(YawExperiment(...))`` starts ``sim-bridge up --vehicles 2 --scenario yaw-experiment
--lockstep --gcs-lockstep`` with the scenario's own heading steps switched off
(``--set reference.yaw_steps.amplitude=0.0``), listens as the ground station (sysid 255,
compid 190) on the endpoint it passes as ``--gcs-url``, and plays the profile as the
leader's R/C: at the first leader broadcast whose simulated time (``time_boot_ms``) reaches
a change point it sends the new heading as an absolute reference,
SET_POSITION_TARGET_LOCAL_NED to vehicle 1 with only yaw used (type_mask 2559),
``time_boot_ms`` = the simulated time it was sent at. A reference the leader has not echoed
in its POSITION_TARGET_LOCAL_NED 2.5 s later is sent again.

Lockstep, and the same figures run after run: with ``--gcs-lockstep`` the radio sends this
ground station a TIMESYNC request after each tick's deliveries and the bridge waits for the
answer (:mod:`sim_bridge.hub`). The answer goes out after whatever those deliveries made the
ground station send, so its commands go on the air at the tick of the broadcast they answer,
and its HEARTBEAT is timed by simulated time (one a simulated second, sent before an answer).
Nothing this ground station sends in lockstep is timed by the wall clock; the broadcasts are
paired by simulated time only (:func:`~groundstation.experiment.analysis.pair_headings`).
The vehicles broadcast in their slots (``companion.broadcast_slots``, the default): the
follower's heading at the leader's broadcast times is interpolated between its own.

Every link is signed (MAVLink 2) with a fresh key the GCS writes to ``out/sitl/signing.key``
and gives the stack, unless ``signing`` is off.

Writes into ``out``: experiment.tlog (everything received and sent, stamped with the run's
start time + simulated time), yaw.csv (``t,leader_ref,leader_yaw,follower_yaw,filled``: at
every leader broadcast, the reference the GCS had sent by then, the leader's heading and the
follower's heading at that simulated time, and which of them was not broadcast at that time
but interpolated), metrics.json and fig13_yaw.png; the stack's own run directory is
``out/sitl``.
"""

from __future__ import annotations

import bisect
import csv
import json
import math
import shlex
import time
from dataclasses import dataclass, field
from pathlib import Path

from flightcore.errors import EXIT_FAIL, EXIT_OK, EXIT_USAGE
from mavio.link import GCS_SYSID, RADIO_SYSID, LinkError, open_link
from mavio.tlog import TlogWriter

from .. import commands
from ..sitl import HOST, SitlStack, pick_udp_port
from ..source import GCS_COMPID, sign_link
from .analysis import FILLED_FOLLOWER, TOLERANCE_RAD, analyse, pair_headings
from .figure import plot_yaw
from .profile import Profile, steps

SCENARIO = "yaw-experiment"
RESEND_AFTER_S = 2.5  # simulated seconds without the leader's 1 Hz echo before a resend (one may be lost)
ECHO_TOL_RAD = 1e-3
HEARTBEAT_S = 1.0  # the GCS HEARTBEAT period (simulated seconds while the stack paces us)
UNPACED_AFTER_S = 2.0  # wall seconds without a TIMESYNC request: the bridge no longer paces us
DRAIN_S = 1.0  # wall seconds of listening after the stack has exited
# what the stack runs with besides the flags: the scenario's own steps off (the GCS moves the heading)
STACK_SETS = ("reference.yaw_steps.amplitude=0.0",)


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass
class YawExperiment:
    """What to run. ``profile``: the leader's heading profile (None: :func:`steps` over
    ``duration_s``); ``command``: replaces ``sim-bridge up`` (tests pass a fake stack)."""

    out: Path
    duration_s: float = 100.0
    profile: Profile | None = None
    command: list[str] | None = None
    leader: int = 1
    follower: int = 2
    wall_timeout_s: float | None = None
    extra_sets: tuple[str, ...] = ()
    signing: bool = True  # a fresh key in out/sitl/signing.key for the stack and the GCS


@dataclass
class _State:
    sim_s: float | None = None
    next_k: int = 0
    sent: list = field(default_factory=list)  # (sim s, value), in order
    last_send_s: float = -math.inf
    echoed: bool = True
    headings: dict = field(default_factory=dict)  # sysid -> {time_boot_ms: yaw}
    received: int = 0
    sync: int | None = None  # ts1 of a TIMESYNC request to answer once its batch is handled
    syncs: int = 0  # TIMESYNC requests answered
    last_sync_wall: float | None = None
    next_hb_sim: float = 0.0


class _Run:
    def __init__(self, exp: YawExperiment, link, tlog: TlogWriter, anchor_s: float, log):
        self.exp, self.link, self.tlog, self.anchor, self.log = exp, link, tlog, anchor_s, log
        self.st = _State()
        self._next_hb = 0.0
        self.profile: Profile = exp.profile if exp.profile is not None else steps(exp.duration_s)

    def stamp(self) -> float:
        return self.anchor + (self.st.sim_s or 0.0)

    def send(self, msg) -> None:
        self.link.send(msg)
        self.tlog.write(bytes(msg.get_msgbuf()), self.stamp())

    def heartbeat(self) -> None:
        """Wall-clock HEARTBEAT, only once the bridge has stopped pacing us (it sent TIMESYNC
        requests and then none for UNPACED_AFTER_S): a lockstep GCS times it by simulated
        time (:meth:`answer_sync`), never by the wall clock, which would put it on the air
        at whichever tick happened to be running."""
        st = self.st
        now = time.monotonic()
        if st.last_sync_wall is None or now - st.last_sync_wall < UNPACED_AFTER_S:
            return
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            self.send(commands.heartbeat())

    def answer_sync(self) -> None:
        """After the batch a TIMESYNC request closed: the HEARTBEAT if one is due in simulated
        time, then the answer (tc1 = our clock, ts1 echoed), last, so the bridge has read
        everything this tick made us send when it sees the answer."""
        st = self.st
        if st.sync is None:
            return
        if st.sim_s is not None and st.sim_s + 1e-9 >= st.next_hb_sim:
            self.send(commands.heartbeat())
            while st.next_hb_sim <= st.sim_s + 1e-9:
                st.next_hb_sim += HEARTBEAT_S
        ts1, st.sync = st.sync, None
        self.send(self.link.mav.timesync_encode(max(1, time.time_ns()), ts1))
        st.syncs += 1
        st.last_sync_wall = time.monotonic()

    def ref_at(self, t: float) -> float:
        st = self.st
        k = bisect.bisect_right([s[0] for s in st.sent], t + 1e-9) - 1
        if k >= 0:
            return st.sent[k][1]
        v = self.profile.value_at(t)
        return math.nan if v is None else v

    def on_message(self, m) -> None:
        st, exp = self.st, self.exp
        st.received += 1
        self.tlog.write(m.get_msgbuf(), self.stamp())
        src, kind = m.get_srcSystem(), m.get_type()
        if kind == "ATTITUDE" and src in (exp.leader, exp.follower):
            if src == exp.leader:
                st.sim_s = max(st.sim_s or 0.0, m.time_boot_ms / 1000.0)
            st.headings.setdefault(src, {})[m.time_boot_ms] = m.yaw
        elif kind == "TIMESYNC" and src == RADIO_SYSID and m.tc1 == 0:
            st.sync = m.ts1
        elif kind == "LOCAL_POSITION_NED" and src == exp.leader:
            st.sim_s = max(st.sim_s or 0.0, m.time_boot_ms / 1000.0)
        elif kind == "POSITION_TARGET_LOCAL_NED" and src == exp.leader and st.sent:
            t_sent, v = st.sent[-1]
            if m.time_boot_ms / 1000.0 >= t_sent and abs(wrap(m.yaw - v)) < ECHO_TOL_RAD:
                st.echoed = True
        elif kind == "STATUSTEXT" and src in (exp.leader, exp.follower):
            self.log(f"vehicle {src}: {m.text}")

    def rows(self) -> list[tuple[float, float, float, float, str]]:
        """(t, reference, leader, follower, filled) at every leader broadcast (pair_headings)."""
        st, exp = self.st, self.exp
        return [(t, self.ref_at(t), yl, yf, filled)
                for t, yl, yf, filled in pair_headings(st.headings.get(exp.leader, {}),
                                                       st.headings.get(exp.follower, {}))]

    def drive(self) -> None:
        """Send the profile's next change point when the leader's clock reaches it."""
        st, prof = self.st, self.profile
        sim_s = st.sim_s
        if sim_s is None:
            return
        while st.next_k < len(prof.times) and prof.times[st.next_k] <= sim_s + 1e-9:
            v = prof.values[st.next_k]
            st.next_k += 1
            self._send_heading(sim_s, v)
        if not st.echoed and sim_s - st.last_send_s >= RESEND_AFTER_S and st.sent:
            self.log(f"no echo of heading {st.sent[-1][1]:+.3f} rad from the leader at t={sim_s:.1f} s: resending")
            self._send_heading(sim_s, st.sent[-1][1], resend=True)

    def _send_heading(self, sim_s: float, v: float, resend: bool = False) -> None:
        st = self.st
        self.send(commands.heading(self.exp.leader, v, int(round(sim_s * 1000))))
        if not resend:
            st.sent.append((sim_s, v))
        st.last_send_s, st.echoed = sim_s, False


def run(exp: YawExperiment, log=print) -> int:
    """Run the experiment; returns the exit status (0 ok, 1 run failed, 2 bad input)."""
    out = Path(exp.out)
    out.mkdir(parents=True, exist_ok=True)
    port = pick_udp_port()
    stack = SitlStack(2, SCENARIO, out / "sitl", port, lockstep=True, duration_s=exp.duration_s,
                      sets=STACK_SETS + tuple(exp.extra_sets), command=exp.command,
                      signing=exp.signing, gcs_lockstep=True)
    try:
        link = open_link(f"udpin:{HOST}:{port}", GCS_SYSID, GCS_COMPID, whole_datagrams=True)
    except LinkError as exc:
        log(f"groundstation experiment: error: {exc}")
        return EXIT_FAIL
    sign_link(link, stack.key())
    anchor = time.time()
    tlog = TlogWriter(out / "experiment.tlog", clock=lambda: anchor)
    r = _Run(exp, link, tlog, anchor, log)
    timeout = exp.wall_timeout_s or max(120.0, 5.0 * exp.duration_s + 60.0)
    rc = None
    try:
        stack.start()
        log(f"groundstation experiment: yaw, {exp.duration_s:g} s lockstep, profile {r.profile.source}; "
            f"stack log {stack.log_path}; GCS on udpin:{HOST}:{port}")
        log(f"groundstation experiment: $ {shlex.join(stack.argv())}")
        start = time.monotonic()
        exited_at = None
        while True:
            r.heartbeat()
            m = link.recv(0.05)
            while m is not None:
                r.on_message(m)
                r.drive()
                r.answer_sync()
                m = link.recv(0.0)
            tlog.maybe_flush()
            if exited_at is None and stack.poll() is not None:
                exited_at = time.monotonic()
            if exited_at is not None and time.monotonic() - exited_at > DRAIN_S:
                break
            if time.monotonic() - start > timeout:
                log(f"groundstation experiment: error: no end after {timeout:.0f} s wall; stopping the stack")
                break
    finally:
        rc = stack.stop()
        tlog.close()
        link.close()
    if rc not in (0,):
        log(f"groundstation experiment: error: the SITL stack exited with status {rc}:\n{stack.tail()}")
        return EXIT_USAGE if rc == 2 else EXIT_FAIL
    return _write_results(r, out, log)


def _write_results(r: _Run, out: Path, log) -> int:
    st, exp = r.st, r.exp
    rows = r.rows()
    if not rows:
        log(f"groundstation experiment: error: no ATTITUDE of vehicles {exp.leader} and {exp.follower} received "
            f"({st.received} messages)")
        return EXIT_FAIL
    with open(out / "yaw.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "leader_ref", "leader_yaw", "follower_yaw", "filled"])
        for row in rows:
            w.writerow([f"{row[0]:.3f}", *(repr(float(x)) for x in row[1:4]), row[4]])
    t, ref, yl, yf, filled = (list(c) for c in zip(*rows))
    holds = r.profile.holds(t[-1] + 1e-6)
    metrics = analyse(t, ref, yl, yf, holds, TOLERANCE_RAD)
    metrics.update({"duration_s": exp.duration_s, "profile": r.profile.source,
                    "commands_sent": len(st.sent), "messages_received": st.received,
                    "follower_filled": sum(f == FILLED_FOLLOWER for f in filled), "timesync_answered": st.syncs})
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    plot_yaw(out / "fig13_yaw.png", t, ref, yl, yf, metrics)
    log(f"groundstation experiment: {metrics['samples']} samples to t={t[-1]:.1f} s; RMS follower-leader "
        f"{metrics.get('rms_follower_leader_rad', math.nan):.4f} rad, "
        f"lag {metrics.get('lag_follower_behind_leader_s', math.nan):.2f} s")
    for h in metrics.get("holds", []):
        log(f"  hold {h['start_s']:6.1f}-{h['end_s']:6.1f} s ref {h['ref_rad']:+.3f}: leader-ref "
            f"{h['leader_error_rad']:+.4f}, follower-leader {h['follower_error_rad']:+.4f} rad "
            f"{'ok' if h['ok'] else 'OUT OF TOLERANCE'}")
    log(f"groundstation experiment: {'PASS' if metrics['pass'] else 'FAIL'} (tolerance {TOLERANCE_RAD} rad); "
        f"wrote {out}/yaw.csv, metrics.json, fig13_yaw.png, experiment.tlog")
    return EXIT_OK if metrics["pass"] else EXIT_FAIL  # a script can tell a failed verdict (files written)
