"""The companion's I/O loop: links in, :class:`~companion.vehicle.Companion` in the middle.

One thread, one ``select`` over the links' file descriptors with a timeout of at most
``max_wait_s`` (0.1 s), so the loop never blocks for longer whatever the links do.
Each pass:

1. wait until a link is readable (or pymavlink still holds parsed bytes, or the timeout);
   while states come back within ``spin_s`` of each answer (lockstep SITL), poll for up
   to ``spin_s`` before sleeping (:mod:`mavio.loop`: a wake-up from sleep costs more);
2. drain the radio and ground-station links into the companion;
3. read the autopilot link message by message; before a LOCAL_POSITION_NED (the message
   that completes a state) drain the radio and ground-station links again if they are
   readable, so the step sees every radio frame delivered before the state (lockstep
   order, docs/protocol.md), unless step 2 read them to their end after a readiness check
   that already found the state's datagram waiting (no second ``select`` then); what a
   step sends goes out as one write per link;
4. wall-clock timers: while no state arrives, HEARTBEATs at the heartbeat rate on every
   link (presence, and a udpout peer learns our address); after ``failsafe_timeout_s``
   without a state the companion is told once (STATUSTEXT, log) and goes on waiting;
   once a ground station's HEARTBEAT has been heard, ``companion.gcs_timeout_s`` without
   one tells the companion the GCS is lost (faults.py), and its return that it is back;
   a silence is judged only on what has been read: before the autopilot-silence notice what
   waits on the autopilot link is read (at most DRAIN_LIMIT datagrams), and before the GCS is
   declared lost the radio and ground-station links are read to their end, so a companion
   that was not scheduled (SIGSTOP, a host stall) does not declare lost a peer whose messages
   wait in its sockets; after such a stall of the loop (longer than a neighbour's timeout)
   only the newest of the states that queued up is stepped;
   every ``REPORT_PERIOD_S`` a log line with the links' drop counters, if they changed;
   after the autopilot's HEARTBEAT said MAV_STATE_POWEROFF (a bridge at the end of its
   run) its silence is logged at INFO and not reported, and a serial hang-up is no lost link;
   with ``exit_after_silent_s``, the loop ends once the autopilot link has been silent
   that long (no state since the last one, or since the loop started).

Before the loop the compiled law is loaded (:meth:`Companion.warm_up`) and the start-up
objects are frozen out of the garbage collector (:func:`mavio.loop.settle_gc`), so neither
stops the loop for a hundred milliseconds mid-flight.

Malformed frames are counted (the links' ``bad_frames`` / ``drops`` by reason, the
signers' counters, and ``decode_errors`` here) and skipped; the totals reach the companion
(:attr:`Companion.health`) whenever it reports them as NAMED_VALUE_INT. A message that
makes the companion raise is logged with its traceback, counted in ``handler_errors`` and
skipped: one bad frame must not take a vehicle's companion down.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import math
import select
import time
from typing import Callable

from mavio import guard
from mavio.link import mavlink2
from mavio.loop import check_spin_window, scheduling_policy, settle_gc, spin_ready

from . import ground
from .model import Outgoing, Port
from .vehicle import Companion

log = logging.getLogger("companion")
NOTHING_HEARD_HINT_S = 10.0  # wall s with nothing on the autopilot link before the log says what to check
# (longer than a bridge's start-up on this machine: it opens its links, then loads its kernels)

# what the autopilot and radio links decode as mavio.fastpath.LeanMessage: the two halves of a
# state (and of a neighbour's broadcast), and what else every neighbour broadcasts once a second
LEAN_MESSAGES = (mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                 mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED)
DRAIN_LIMIT = 1000  # messages per link per pass, so no link can starve the others
REPORT_PERIOD_S = 10.0  # wall seconds between link-health log lines (when something changed)
SIGNING_NAMES = {"unsigned": "SIG_UNSGN", "bad_signature": "SIG_BADSIG", "replay": "SIG_REPLAY",
                 "future": "SIG_FUTURE"}  # NAMED_VALUE_INT names (<= 10 characters)


class Runner:
    """Runs ``companion`` over ``autopilot``, ``radio`` and optional ``gcs`` links (opened by the caller)."""

    def __init__(self, companion: Companion, autopilot, radio, gcs=None, failsafe_timeout_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic, max_wait_s: float = 0.1, spin_s: float = 0.0,
                 exit_after_silent_s: float | None = None):
        if not (failsafe_timeout_s > 0 and math.isfinite(failsafe_timeout_s)):
            raise ValueError(f"failsafe_timeout_s={failsafe_timeout_s!r} must be a positive number of seconds")
        check_spin_window(spin_s)
        if exit_after_silent_s is not None and not (exit_after_silent_s > 0 and math.isfinite(exit_after_silent_s)):
            raise ValueError(f"exit_after_silent_s={exit_after_silent_s!r} must be a positive number of seconds")
        self.spin_s = float(spin_s)
        self.exit_after_silent_s = exit_after_silent_s
        self.exited_silent = False  # the loop ended because the autopilot link was silent
        self._answered: float | None = None  # wall time the last state was answered
        self._state_gap_s: float | None = None  # from that answer to the next state
        self.companion = companion
        companion.health_source = self.sync_health  # the drop totals, when they are reported
        self.links = {p: link for p, link in ((Port.AUTOPILOT, autopilot), (Port.RADIO, radio), (Port.GCS, gcs))
                      if link is not None}
        # each link's "more buffered?" check, looked up once (a link without one never holds any)
        self._pending_of = {p: f for p, f in ((p, getattr(link, "pending", None)) for p, link in self.links.items())
                            if f is not None}
        # an autopilot link that parses whole datagrams: a pass reads one datagram (a state and
        # what comes with it), the next readiness check finds the next. The radio and ground
        # links are read until empty: in lockstep every radio frame sent before a state is
        # handled before its step (_drain_autopilot)
        self._ap_datagrams = getattr(self.links.get(Port.AUTOPILOT), "whole_datagrams", False) is True
        # the states of every step and the neighbours' broadcasts: no pymavlink objects
        # (mavio.fastpath.LeanMessage)
        for port in (Port.AUTOPILOT, Port.RADIO):
            set_lean = getattr(self.links.get(port), "set_lean", None)
            if set_lean is not None:
                set_lean(LEAN_MESSAGES)
        # the neighbours' state broadcasts go into the companion's table as the radio's
        # datagram is parsed, with no message object, queue or dispatch each; what they
        # broadcast for the ground station only is dropped before its checks
        radio = self.links.get(Port.RADIO)
        if getattr(radio, "whole_datagrams", False) is True and hasattr(radio, "set_direct"):
            radio.set_direct(ground.NEIGHBOUR_STATE_IDS, self._take_neighbour_state)
            radio.set_screen(ground.SCREENED_IDS, lambda frame: ground.wanted_from_radio(companion, frame))
        self.failsafe_timeout_s = float(failsafe_timeout_s)
        self.max_wait_s = float(max_wait_s)
        self._clock = clock
        self._stop = False
        self._start = clock()
        self._last_state: float | None = None  # wall time of the last state message
        self._last_idle_hb = -math.inf
        self._pass_end: float | None = None  # when the last pass ended (a stall is time between passes)
        self._catching_up = False  # after a stall (real time): step only the newest of the queued states
        self.skipped_states = 0  # ... the older ones, not stepped
        self._silence_reported = False
        self._hinted = False  # the nothing-heard hint was logged (_nothing_heard_hint)
        self.decode_errors = 0
        self.handler_errors = 0
        self.send_errors = 0
        self.autopilot_off = False  # the autopilot's HEARTBEAT said MAV_STATE_POWEROFF (the run ended)
        self.step_cpu_s: float | None = None  # CPU seconds of this process from the first state to the last
        self._cpu_first: float | None = None
        self._gcs_count = 0
        self._gcs_last: float | None = None
        self._next_report = self._start + REPORT_PERIOD_S
        self._reported: dict | None = None

    # ------------------------------------------------------------ control

    def stop(self) -> None:
        """Ask the loop to return (safe from a signal handler or another thread)."""
        self._stop = True

    def run(self) -> int:
        """Loop until :meth:`stop`; returns the exit status (0)."""
        log.info("vehicle %d: companion running (%s; scheduling %s)", self.companion.sysid,
                 ", ".join(f"{p.name.lower()}={getattr(link, 'url', '?')}" for p, link in self.links.items()),
                 scheduling_policy())
        try:
            self.companion.warm_up()
        except Exception:  # noqa: BLE001 - the first state loads the law instead
            log.exception("vehicle %d: could not load the compiled law ahead of the first state",
                          self.companion.sysid)
        settle_gc()
        self._start = self._clock()  # the autopilot-silence timer starts with the loop
        try:
            while not self._stop:
                self.run_once()
        finally:
            gc.unfreeze()  # what settle_gc froze is collectable again (in-process runs, tests)
        c = self.companion
        log.info("vehicle %d: stopping after %d steps (nan dropped %d, out of range %d, decode errors %d, "
                 "handler errors %d, CPU %.3f s from the first state to the last); links %s", c.sysid,
                 c.counters.steps, c.counters.nan_dropped, c.counters.out_of_range, self.decode_errors,
                 self.handler_errors, self.step_cpu_s or 0.0, self.link_report())
        return 0

    def run_once(self) -> None:
        """One pass of the loop (see the module docstring); waits at most ``max_wait_s``."""
        timeout = 0.0 if self._any_pending() else self._wait_s()
        asleep = self._clock()
        ready = self._wait(timeout)
        woke = self._clock()
        # this process was not run for longer than a neighbour's timeout (SIGSTOP, a host
        # stall): before the wait, or beyond the wait's own timeout
        ended, self._pass_end = self._pass_end, None
        stalled = max(0.0, woke - asleep - timeout) + (asleep - ended if ended is not None else 0.0)
        if stalled > self.companion.neighbours.timeout_s:
            log.warning("vehicle %d: this loop was not run for %.1f s (a stalled host or process)",
                        self.companion.sysid, stalled)
            self.companion.note_stall()
            # the states that queued up meanwhile (real time; a lockstep bridge waits for each
            # answer, so none) are stepped newest only, not one by one through the stall with
            # the neighbours' frames all read at the first (they would age out and come back
            # within the catch-up)
            self._catching_up = True
        emptied = True
        for port in (Port.RADIO, Port.GCS):
            if port in ready or self._pending(port):
                emptied = self._drain(port) and emptied
        if Port.AUTOPILOT in ready or self._pending(Port.AUTOPILOT):
            # the ground links read to the end after a readiness check that found the state's
            # datagram already there: whatever was sent before that state has been handled
            self._drain_autopilot(seen=emptied and Port.AUTOPILOT in ready and self._ap_datagrams)
        self._timers()
        self._pass_end = self._clock()

    # ------------------------------------------------------------ waiting

    def _wait_s(self) -> float:
        now = self._clock()
        hb = 1.0 / self.companion.config.heartbeat_rate_hz
        # the idle heartbeat is due only once states have stopped for a heartbeat period
        last_state = self._last_state if self._last_state is not None else -math.inf
        nxt = [now + self.max_wait_s, max(self._last_idle_hb, last_state) + hb]
        since = self._last_state if self._last_state is not None else self._start
        if not self._silence_reported:
            nxt.append(since + self.failsafe_timeout_s)
        if self.exit_after_silent_s is not None:
            nxt.append(since + self.exit_after_silent_s)
        return min(self.max_wait_s, max(0.0, min(nxt) - now))

    def _wait(self, timeout_s: float) -> set:
        fds = {}
        for port, link in self.links.items():
            try:
                fds[link.fileno()] = port
            except (OSError, AttributeError, ValueError):
                continue  # a closed or fd-less link is polled through _pending only
        if not fds:
            time.sleep(timeout_s)
            return set()
        try:
            r = []
            if timeout_s > 0 and self._spinning():
                t0 = time.monotonic()
                r = spin_ready(list(fds), min(timeout_s, self.spin_s))
                timeout_s = max(0.0, timeout_s - (time.monotonic() - t0))
            if not r:
                r, _, _ = select.select(list(fds), [], [], timeout_s)
        except (OSError, ValueError) as exc:  # a descriptor went bad: do not spin
            log.warning("select failed: %s", exc)
            time.sleep(min(timeout_s, 0.05) or 0.01)
            return set()
        return {fds[fd] for fd in r}

    def _spinning(self) -> bool:
        """Poll before sleeping? Only while the last state came within ``spin_s`` of the
        answer before it: lockstep, where the next state is due in well under 1 ms."""
        return self.spin_s > 0 and self._state_gap_s is not None and self._state_gap_s <= self.spin_s

    def _pending(self, port: Port) -> bool:
        f = self._pending_of.get(port)
        return f is not None and bool(f())

    def _any_pending(self) -> bool:
        for f in self._pending_of.values():
            if f():
                return True
        return False

    # ------------------------------------------------------------ reading

    def _recv(self, port: Port):
        try:
            return self.links[port].recv(0.0)
        except Exception as exc:  # noqa: BLE001 - a malformed frame must not stop the companion
            self.decode_errors += 1
            log.debug("%s link: undecodable input dropped: %s", port.name.lower(), exc)
            return None

    def _messages(self, port: Port, done: list | None = None):
        """The messages waiting on ``port``'s link; ``done[0]`` is set True only when a read
        found the link empty (not when DRAIN_LIMIT, or the autopilot's one datagram per pass,
        stopped the reading)."""
        if port not in self.links:
            return
        whole = port == Port.AUTOPILOT and self._ap_datagrams
        for _ in range(DRAIN_LIMIT):
            msg = self._recv(port)
            if msg is None:
                if not self._pending(port):
                    if done is not None:
                        done[0] = True
                    return
                continue
            yield msg
            if whole and not self._pending(port):
                return  # its datagram is read: another one waiting is for the next readiness check

    def _drain(self, port: Port) -> bool:
        """Handle what waits on ``port``; True if its link was read to the end."""
        done = [False]
        for msg in self._messages(port, done):
            self._dispatch(port, msg)
        return done[0]

    def _drain_autopilot(self, seen: bool = False) -> None:
        """Handle one pass of the autopilot link. Before a state's step the ground links are
        read (in lockstep the neighbours' frames sent before a state are in its step), unless
        ``seen``: the caller read them to the end after finding this datagram ready."""
        stepped = False
        for msg in self._messages(Port.AUTOPILOT):
            t = msg.get_type()
            if t == "LOCAL_POSITION_NED" and self._catching_up:
                if self._buffered(Port.AUTOPILOT):  # a newer state waits: this one's deadline is long past
                    self.skipped_states += 1
                    self._last_state = self._clock()
                    continue
                self._catching_up = False
            if t == "LOCAL_POSITION_NED":
                stepped = True
                if self._answered is not None:
                    self._state_gap_s = self._clock() - self._answered
                if not seen:
                    self._drain_ground()
                seen = False  # a second state of the pass (a stream link): check again
            if t in ("ATTITUDE", "LOCAL_POSITION_NED"):
                self._last_state = self._clock()
                self._silence_reported = False
                if self.autopilot_off:
                    self._powering_off(False)
            elif t == "HEARTBEAT" and getattr(msg, "system_status", None) == mavlink2.MAV_STATE_POWEROFF:
                self._powering_off(True)
            self._dispatch(Port.AUTOPILOT, msg)
        if stepped:
            self._answered = self._clock()
            cpu = time.process_time()
            if self._cpu_first is None:
                self._cpu_first = cpu
            self.step_cpu_s = cpu - self._cpu_first

    def _powering_off(self, off: bool) -> None:
        """The autopilot announced its end (HEARTBEAT system_status MAV_STATE_POWEROFF: the
        bridge at the end of a run): the silence and the serial hang-ups that follow are the
        end of the run, logged at INFO, not a lost autopilot. A state clears it."""
        if off == self.autopilot_off:
            return
        self.autopilot_off = off
        if off:
            log.info("vehicle %d: the autopilot is powering off (the end of the run)", self.companion.sysid)
        for link in self.links.values():
            port = getattr(getattr(link, "conn", None), "port", None)
            if port is not None and hasattr(port, "expect_hangup"):
                port.expect_hangup = off

    def _take_neighbour_state(self, msgid: int, src: int, comp: int, values) -> bool:
        """:func:`companion.ground.take_neighbour_state` for the radio link's parser; an
        error is logged and counted as :meth:`_dispatch` does (the message is then handled)."""
        try:
            return ground.take_neighbour_state(self.companion, msgid, src, comp, values)
        except Exception:  # noqa: BLE001 - logged with traceback and counted, never silent
            self._handler_failed(f"message {msgid} of vehicle {src} from the radio link")
            return True

    def _dispatch(self, port: Port, msg) -> None:
        try:
            out = self.companion.receive(port, msg)
        except Exception:  # noqa: BLE001 - logged with traceback and counted, never silent
            self._handler_failed(f"{msg.get_type()} from the {port.name.lower()} link")
            return
        self.send(out)

    def _handler_failed(self, what: str) -> None:
        """Count a handler's error and log it with its traceback (called from its ``except``)."""
        self.handler_errors += 1
        log.exception("vehicle %d: error handling %s", self.companion.sysid, what)

    # ------------------------------------------------------------ writing

    def send(self, out: list[Outgoing]) -> None:
        """Send ``out``, one write per link (a UDP link sends one datagram: one wake-up of
        the receiver); the autopilot link last, so that in lockstep the radio frames of a
        step are with the radio before the bridge hears the answer."""
        if not out:
            return
        by_port: dict[Port, list] = {}
        for o in out:
            by_port.setdefault(o.port, []).append(o.msg)
        if Port.AUTOPILOT in by_port:
            by_port[Port.AUTOPILOT] = by_port.pop(Port.AUTOPILOT)
        for port, msgs in by_port.items():
            link = self.links.get(port)
            if link is None:
                continue
            try:
                send_batch = getattr(link, "send_batch", None)
                if send_batch is not None:
                    send_batch(msgs)
                else:
                    with getattr(link, "batch", contextlib.nullcontext)():
                        for msg in msgs:
                            link.send(msg)
            except OSError as exc:
                self.send_errors += 1
                log.debug("%s link: send failed: %s", port.name.lower(), exc)

    # ------------------------------------------------------------ wall-clock timers

    def _timers(self) -> None:
        now = self._clock()
        hb = 1.0 / self.companion.config.heartbeat_rate_hz
        since = self._last_state if self._last_state is not None else self._start
        silent = now - since
        if (self._last_state is None or silent >= hb) and now - self._last_idle_hb >= hb:
            self._last_idle_hb = now
            self.send(self.companion.heartbeats())
        if silent >= self.failsafe_timeout_s and not self._silence_reported:
            # judged on what has been read: what waits on the autopilot link (a process that
            # was not scheduled) is read first, at most DRAIN_LIMIT datagrams (a flood of
            # garbage cannot put the notice off)
            for _ in range(DRAIN_LIMIT):
                if not self._buffered(Port.AUTOPILOT):
                    break
                self._drain_autopilot()
            if self._last_state is not None:  # a state was waiting: no silence
                silent = min(silent, max(0.0, self._clock() - self._last_state))
        if silent >= self.failsafe_timeout_s and not self._silence_reported:
            self._silence_reported = True
            if self.autopilot_off:
                log.info("vehicle %d: no state for %.1f s since the autopilot powered off", self.companion.sysid,
                         silent)
            else:
                self.send(self.companion.autopilot_silent(silent))
        if (self._last_state is None and not self._hinted
                and silent >= max(NOTHING_HEARD_HINT_S, self.failsafe_timeout_s)):
            self._hinted = True
            self._nothing_heard_hint(silent)
        if self.exit_after_silent_s is not None and silent >= self.exit_after_silent_s and not self._stop:
            log.warning("vehicle %d: autopilot link silent for %.1f s (--exit-after-silent %g): exiting",
                        self.companion.sysid, silent, self.exit_after_silent_s)
            self.exited_silent = True
            self._stop = True
        self._watch_gcs(now)
        if now >= self._next_report:
            self._next_report = now + REPORT_PERIOD_S
            self._report_links()

    def _report_links(self) -> None:
        """The ``link health`` log line, when the links' drops changed since the last one
        (none at all yet is no change: the first line comes with the first drop)."""
        rep = self.link_report()
        if rep != self._reported and (self._reported is not None or any(rep.values())):
            self._reported = rep
            log.info("vehicle %d: link health %s", self.companion.sysid, rep)

    def _nothing_heard_hint(self, silent_s: float) -> None:
        """No state yet and nothing at all came on the autopilot link: say where it sends, and
        what a bridge that never answers usually means (on separate machines: the wrong host or
        port, a firewall, the bridge not started yet, or a bridge that cannot verify this
        companion's frames, since it learns where to send from a signed frame)."""
        link = self.links.get(Port.AUTOPILOT)
        counters = getattr(link, "counters", None)
        if link is None or counters is None or counters.received or counters.bad_frames:
            return
        if any(getattr(counters, "drops", {}).values()):  # frames came, dropped (another key: not counted above)
            return
        log.warning("vehicle %d: nothing received on the autopilot link %s in %.1f s: is the bridge "
                    "(sim-bridge serve) running there, the port open to this machine, and its signing key "
                    "this companion's (--key)? A signing bridge sends only where a frame it verified came from",
                    self.companion.sysid, getattr(link, "url", "?"), silent_s)

    def _watch_gcs(self, now: float) -> None:
        """Ground-station presence on the wall clock (a GCS times its HEARTBEATs by it)."""
        c = self.companion
        if c.faults.gcs_heartbeats != self._gcs_count:
            self._gcs_count = c.faults.gcs_heartbeats
            self._gcs_last = now
            if c.faults.gcs_lost_t is not None:
                self.send(c.gcs_restored())
        elif (self._gcs_last is not None and c.faults.gcs_lost_t is None
              and now - self._gcs_last >= c.config.gcs_timeout_s):
            # silence is judged on what has been read: a process that was not scheduled
            # (SIGSTOP, a host stall) first reads the HEARTBEATs waiting in its sockets
            self._drain_ground()
            if c.faults.gcs_heartbeats != self._gcs_count:
                self._gcs_count = c.faults.gcs_heartbeats
                self._gcs_last = now
                return
            self.send(c.gcs_lost(now - self._gcs_last))
            self._gcs_last = now  # declared once per silence; a HEARTBEAT re-arms it

    def _buffered(self, port: Port) -> bool:
        """Does ``port``'s link hold input not read yet (parsed bytes, or a readable descriptor)?"""
        return port in self.links and (self._pending(port) or port in self._wait(0.0))

    def _drain_ground(self) -> None:
        """Read the radio and ground-station links to their end (at most DRAIN_LIMIT each)."""
        ready = self._wait(0.0)  # one readiness check, not a read attempt per idle link
        for port in (Port.RADIO, Port.GCS):
            if port in ready or self._pending(port):
                self._drain(port)

    # ------------------------------------------------------------ link health

    def link_report(self) -> dict:
        """Per link: frames dropped by reason (malformed and signing), e.g. for the log."""
        rep = {}
        for port, link in self.links.items():
            counters = getattr(link, "counters", None)
            drops = dict(getattr(counters, "drops", {}) or {})
            drops.pop(guard.SIGNATURE, None)
            signer = getattr(link, "signer", None)
            if signer is not None:
                drops.update({k: v for k, v in signer.counters.as_dict().items()
                              if v and k not in ("accepted", "unsigned_allowed")})
            rep[port.name.lower()] = {k: v for k, v in sorted(drops.items()) if v}
        return rep

    def sync_health(self) -> None:
        """Copy the links' drop totals into the companion (reported as NAMED_VALUE_INT)."""
        h = self.companion.health
        bad = sig = 0
        by = dict.fromkeys(SIGNING_NAMES.values(), 0)
        for link in self.links.values():
            counters = getattr(link, "counters", None)
            drops = getattr(counters, "drops", None) or {}
            bad += sum(v for k, v in drops.items() if k != guard.SIGNATURE)
            signer = getattr(link, "signer", None)
            if signer is not None:
                sig += signer.counters.dropped
                for k, name in SIGNING_NAMES.items():
                    by[name] += getattr(signer.counters, k)
        h.bad_frames = bad + self.decode_errors
        h.sig_drop = sig
        h.by_reason = by if sig else {}
