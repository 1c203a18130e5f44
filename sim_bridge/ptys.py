"""Pseudo-terminal pairs for ``sim-bridge up --serial``: every companion link over a serial port.

For vehicle *i* the launcher opens two pairs (``os.openpty``), both raw (``tty.setraw`` on
each side: no echo, no line editing, no CR/LF translation, 8 bits):

* the flight-controller pair: the bridge gets the master as ``--fc-link i=fd:N`` (inherited
  with ``pass_fds``), the companion opens the slave as ``--autopilot /dev/pts/K,FC_BAUD``;
* the radio pair: the bridge's hub gets the master as ``--radio-link i=fd:N`` behind an
  emulated XBee at ``--baud``, the companion opens ``--radio /dev/pts/M,BAUD``.

The launcher holds every slave open until the end of the run, so the bridge's master never
sees a hang-up (EIO) while a companion closes and reopens its port (a restart, a test), and
keeps its copies of the masters until it has stopped the companions, so the bridge's exit
at the end of a run is not a hang-up of every companion's ports either (a clean end is not
a lost link). :meth:`PtySet.close` closes everything; the pairs vanish once the bridge and
the companions are gone.
"""

from __future__ import annotations

import os
import tty
from dataclasses import dataclass, field


@dataclass
class PtyPair:
    role: str  # "fc" or "radio"
    sysid: int
    master: int  # -1 once closed in this process
    slave: int
    path: str  # the slave's device, /dev/pts/N


@dataclass
class PtySet:
    """The pairs of one run, by (role, sysid)."""

    pairs: dict = field(default_factory=dict)

    def pair(self, role: str, sysid: int) -> PtyPair:
        return self.pairs[(role, sysid)]

    def masters(self) -> list[int]:
        return [p.master for p in self.pairs.values() if p.master >= 0]

    def close(self) -> None:
        for p in self.pairs.values():
            for name in ("master", "slave"):
                fd = getattr(p, name)
                if fd >= 0:
                    try:
                        os.close(fd)
                    except OSError:
                        pass
                    setattr(p, name, -1)

    def record(self) -> list[dict]:
        """For endpoints.json."""
        return [{"role": p.role, "sysid": p.sysid, "device": p.path} for p in self.pairs.values()]


def open_ptys(n: int) -> PtySet:
    """Two raw pairs per vehicle 1..n (see the module docstring); all closed on an error."""
    ptys = PtySet()
    try:
        for i in range(1, n + 1):
            for role in ("fc", "radio"):
                master, slave = os.openpty()
                ptys.pairs[(role, i)] = PtyPair(role, i, master, slave, os.ttyname(slave))
                tty.setraw(slave)
                tty.setraw(master)
    except BaseException:
        ptys.close()
        raise
    return ptys


def apply_serial(specs, ptys: PtySet, baud: int, fc_baud: int) -> None:
    """Point the bridge and companion process specs (sim_bridge.launcher.ProcessSpec) at the
    pairs: bridge flags and inherited masters; each companion's --autopilot and --radio."""
    bridge = specs[0]
    for (role, i), p in sorted(ptys.pairs.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        flag = "--fc-link" if role == "fc" else "--radio-link"
        bridge.argv += [flag, f"{i}=fd:{p.master}"]
    bridge.argv += ["--baud", str(baud), "--fc-baud", str(fc_baud)]
    bridge.pass_fds = tuple(ptys.masters())
    bridge.listens = [f"pty {p.path} ({p.role} {p.sysid}, bridge holds the master)" for p in ptys.pairs.values()]
    for spec in specs[1:]:
        if spec.role != "companion":  # the ground station (up --gcs-command) stays on UDP
            continue
        fc, radio = ptys.pair("fc", spec.sysid), ptys.pair("radio", spec.sysid)
        ap, rd = f"{fc.path},{fc_baud}", f"{radio.path},{baud}"
        _replace_value(spec.argv, "--autopilot", ap)
        _replace_value(spec.argv, "--radio", rd)
        spec.sends_to = [ap, rd]


def _replace_value(argv: list[str], flag: str, value: str) -> None:
    k = argv.index(flag)
    argv[k + 1] = value
