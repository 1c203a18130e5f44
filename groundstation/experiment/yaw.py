"""The paper's yaw-coordination experiment (Section 4.2, Fig. 13), driven by the ground station.

``run(YawExperiment(...))`` starts ``sim-bridge up --vehicles 2 --scenario yaw-experiment
--lockstep`` with the scenario's own heading steps switched off
(``--set reference.yaw_steps.amplitude=0.0``), listens as the ground station (sysid 255,
compid 190) on the endpoint it passes as ``--gcs-url``, and plays the profile as the
leader's R/C: at the first leader broadcast whose simulated time (``time_boot_ms``) reaches
a change point it sends the new heading as an absolute reference,
SET_POSITION_TARGET_LOCAL_NED to vehicle 1 with only yaw used (type_mask 2559),
``time_boot_ms`` = the simulated time it was sent at. A reference the leader has not echoed
in its POSITION_TARGET_LOCAL_NED 2.5 s later is sent again.

Every link is signed (MAVLink 2) with a fresh key the GCS writes to ``out/sitl/signing.key``
and gives the stack, unless ``signing`` is off.

Writes into ``out``: experiment.tlog (everything received and sent, stamped with the run's
start time + simulated time), yaw.csv (``t,leader_ref,leader_yaw,follower_yaw``: the
reference the GCS had sent and both vehicles' broadcast ATTITUDE.yaw at the same simulated
time), metrics.json and fig13_yaw.png; the stack's own run directory is ``out/sitl``.
"""

from __future__ import annotations

import bisect
import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from mavio.link import GCS_SYSID, LinkError, open_link
from mavio.tlog import TlogWriter

from .. import commands
from ..sitl import HOST, SitlStack, pick_udp_port
from ..source import GCS_COMPID, sign_link
from .analysis import TOLERANCE_RAD, analyse
from .figure import plot_yaw
from .profile import Profile

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2
SCENARIO = "yaw-experiment"
RESEND_AFTER_S = 2.5  # simulated seconds without the leader's 1 Hz echo before a resend (one may be lost)
ECHO_TOL_RAD = 1e-3
GROUP_WAIT_MS = 1000  # an ATTITUDE pair incomplete this long is filled from the last heading
DRAIN_S = 1.0  # wall seconds of listening after the stack has exited


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass
class YawExperiment:
    """What to run. ``command``: replaces ``sim-bridge up`` (tests pass a fake stack)."""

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
    groups: dict = field(default_factory=dict)  # time_boot_ms -> {sysid: yaw}
    latest: dict = field(default_factory=dict)  # sysid -> yaw
    rows: list = field(default_factory=list)  # (t, ref, leader, follower)
    received: int = 0


class _Run:
    def __init__(self, exp: YawExperiment, link, tlog: TlogWriter, anchor_s: float, log):
        self.exp, self.link, self.tlog, self.anchor, self.log = exp, link, tlog, anchor_s, log
        self.st = _State()
        self._next_hb = 0.0

    def stamp(self) -> float:
        return self.anchor + (self.st.sim_s or 0.0)

    def send(self, msg) -> None:
        self.link.send(msg)
        self.tlog.write(bytes(msg.get_msgbuf()), self.stamp())

    def heartbeat(self) -> None:
        now = time.monotonic()
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            self.send(commands.heartbeat())

    def ref_at(self, t: float) -> float:
        st = self.st
        k = bisect.bisect_right([s[0] for s in st.sent], t + 1e-9) - 1
        if k >= 0:
            return st.sent[k][1]
        v = self.exp.profile.value_at(t)
        return math.nan if v is None else v

    def on_message(self, m) -> None:
        st, exp = self.st, self.exp
        st.received += 1
        self.tlog.write(m.get_msgbuf(), self.stamp())
        src, kind = m.get_srcSystem(), m.get_type()
        if kind == "ATTITUDE" and src in (exp.leader, exp.follower):
            if src == exp.leader:
                st.sim_s = max(st.sim_s or 0.0, m.time_boot_ms / 1000.0)
            st.latest[src] = m.yaw
            g = st.groups.setdefault(m.time_boot_ms, {})
            g[src] = m.yaw
            if len(g) == 2:
                self._row(m.time_boot_ms, st.groups.pop(m.time_boot_ms))
            for ms in [k for k in st.groups if k < m.time_boot_ms - GROUP_WAIT_MS]:
                self._row(ms, st.groups.pop(ms))
        elif kind == "LOCAL_POSITION_NED" and src == exp.leader:
            st.sim_s = max(st.sim_s or 0.0, m.time_boot_ms / 1000.0)
        elif kind == "POSITION_TARGET_LOCAL_NED" and src == exp.leader and st.sent:
            t_sent, v = st.sent[-1]
            if m.time_boot_ms / 1000.0 >= t_sent and abs(wrap(m.yaw - v)) < ECHO_TOL_RAD:
                st.echoed = True
        elif kind == "STATUSTEXT" and src in (exp.leader, exp.follower):
            self.log(f"vehicle {src}: {m.text}")

    def _row(self, ms: int, g: dict) -> None:
        st, exp = self.st, self.exp
        t = ms / 1000.0
        yl = g.get(exp.leader, st.latest.get(exp.leader, math.nan))
        yf = g.get(exp.follower, st.latest.get(exp.follower, math.nan))
        st.rows.append((t, self.ref_at(t), yl, yf))

    def drive(self) -> None:
        """Send the profile's next change point when the leader's clock reaches it."""
        st, prof = self.st, self.exp.profile
        if st.sim_s is None:
            return
        while st.next_k < len(prof.times) and prof.times[st.next_k] <= st.sim_s + 1e-9:
            v = prof.values[st.next_k]
            st.next_k += 1
            self._send_heading(v)
        if not st.echoed and st.sim_s - st.last_send_s >= RESEND_AFTER_S and st.sent:
            self.log(f"no echo of heading {st.sent[-1][1]:+.3f} rad from the leader at t={st.sim_s:.1f} s: resending")
            self._send_heading(st.sent[-1][1], resend=True)

    def _send_heading(self, v: float, resend: bool = False) -> None:
        st = self.st
        ms = int(round(st.sim_s * 1000))
        self.send(commands.heading(self.exp.leader, v, ms))
        if not resend:
            st.sent.append((st.sim_s, v))
        st.last_send_s, st.echoed = st.sim_s, False


def run(exp: YawExperiment, log=print) -> int:
    """Run the experiment; returns the exit status (0 ok, 1 run failed, 2 bad input)."""
    out = Path(exp.out)
    out.mkdir(parents=True, exist_ok=True)
    port = pick_udp_port()
    stack = SitlStack(2, SCENARIO, out / "sitl", port, lockstep=True, duration_s=exp.duration_s,
                      # both vehicles broadcast at the same instants: one row pairs the two headings
                      sets=("reference.yaw_steps.amplitude=0.0", "companion.broadcast_slots=false")
                      + tuple(exp.extra_sets), command=exp.command,
                      signing=exp.signing)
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
        log(f"groundstation experiment: yaw, {exp.duration_s:g} s lockstep, profile {exp.profile.source}; "
            f"stack log {stack.log_path}; GCS on udpin:{HOST}:{port}")
        start = time.monotonic()
        exited_at = None
        while True:
            r.heartbeat()
            m = link.recv(0.05)
            while m is not None:
                r.on_message(m)
                r.drive()
                m = link.recv(0.0)
            r.drive()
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
    for ms in sorted(st.groups):  # pairs still incomplete at the end: fill from the last heading
        r._row(ms, st.groups.pop(ms))
    rows = sorted(st.rows)
    if not rows:
        log(f"groundstation experiment: error: no ATTITUDE of vehicles {exp.leader} and {exp.follower} received "
            f"({st.received} messages)")
        return EXIT_FAIL
    with open(out / "yaw.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "leader_ref", "leader_yaw", "follower_yaw"])
        for t, ref, yl, yf in rows:
            w.writerow([f"{t:.3f}", repr(float(ref)), repr(float(yl)), repr(float(yf))])
    t, ref, yl, yf = (list(c) for c in zip(*rows))
    holds = exp.profile.holds(t[-1] + 1e-6)
    metrics = analyse(t, ref, yl, yf, holds, TOLERANCE_RAD)
    metrics.update({"duration_s": exp.duration_s, "profile": exp.profile.source,
                    "commands_sent": len(st.sent), "messages_received": st.received})
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    plot_yaw(out / "fig13_yaw.png", t, ref, yl, yf, metrics)
    log(f"groundstation experiment: {metrics['samples']} samples to t={t[-1]:.1f} s; RMS follower-leader "
        f"{metrics.get('rms_follower_leader_rad', math.nan):.4f} rad, lag {metrics.get('lag_follower_behind_leader_s', math.nan):.2f} s")
    for h in metrics.get("holds", []):
        log(f"  hold {h['start_s']:6.1f}-{h['end_s']:6.1f} s ref {h['ref_rad']:+.3f}: leader-ref "
            f"{h['leader_error_rad']:+.4f}, follower-leader {h['follower_error_rad']:+.4f} rad "
            f"{'ok' if h['ok'] else 'OUT OF TOLERANCE'}")
    log(f"groundstation experiment: {'PASS' if metrics['pass'] else 'FAIL'} (tolerance {TOLERANCE_RAD} rad); "
        f"wrote {out}/yaw.csv, metrics.json, fig13_yaw.png, experiment.tlog")
    return EXIT_OK
