"""Linux network namespaces for ``sim-bridge up --netns``: every part of the stack on a host of its own.

One namespace per part, named after the launcher's pid (``qfn<PID>-...``) so parallel runs
never clash: ``-bridge`` (the bridge and its hosted radio), ``-c<I>`` (companion I) and
``-gcs`` (the ground station). Each has its loopback and one interface ``eth0`` with an
address of :data:`SUBNET`; ``eth0`` is one end of a veth pair whose other end is a port of
the Linux bridge device ``br0`` in the namespace ``-hub`` (the switch the "hosts" are plugged
into). Everything is created inside the run's namespaces (``ip -n``), nothing in the
launcher's own, so deleting the namespaces deletes every veth with them: :meth:`NetnsRun.delete`
leaves nothing in ``ip netns list`` or ``ip link``. A launcher killed by SIGKILL cannot delete
them; the next ``up --netns`` deletes the namespaces of runs whose pid is gone
(:func:`sweep_stale`).

Processes run inside their namespace with ``ip netns exec NAME ARGV...``, which switches
namespace and execs ARGV in place (same pid), so the launcher's process-group and
parent-death handling (:mod:`sim_bridge.supervise`) applies unchanged.

Every ``ip`` call has a timeout (:data:`IP_TIMEOUT_S`). Not root, no ``ip`` on PATH, or a
kernel / container that refuses ``ip netns add``: :class:`~flightcore.errors.UsageError`
naming what is missing (exit 2).
"""

from __future__ import annotations

import ipaddress
import os
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from typing import Callable

from flightcore.errors import RunError, UsageError

SUBNET = ipaddress.IPv4Network("10.77.0.0/24")
BRIDGE_ADDRESS = "10.77.0.1"  # the bridge and its hosted radio
GCS_ADDRESS = "10.77.0.2"  # the ground station
COMPANION_HOST_BASE = 10  # companion i is 10.77.0.(10 + i)
MAX_VEHICLES = SUBNET.num_addresses - 2 - COMPANION_HOST_BASE - 1  # 243: .11 .. .253
PREFIX = "qfn"
IP_TIMEOUT_S = 10.0
_NAME = re.compile(rf"^{PREFIX}(\d+)-")


class NetnsError(RunError):
    """An ``ip`` command failed after the namespaces were allowed (exit 1); the message quotes it."""


def companion_address(sysid: int) -> str:
    return str(SUBNET.network_address + COMPANION_HOST_BASE + sysid)


def ip_command(args: list[str], timeout_s: float = IP_TIMEOUT_S) -> subprocess.CompletedProcess:
    """``ip ARGS``; NetnsError quoting its stderr when it fails or does not end within ``timeout_s``."""
    cmd = ["ip", *args]
    try:
        r = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise NetnsError(f"`{' '.join(cmd)}` did not end within {timeout_s:g} s") from None
    if r.returncode != 0:
        raise NetnsError(f"`{' '.join(cmd)}` failed (status {r.returncode}): {r.stderr.strip() or r.stdout.strip()}")
    return r


def check_allowed(euid: Callable[[], int] = os.geteuid, which: Callable[[str], str | None] = shutil.which) -> None:
    """UsageError naming what ``--netns`` lacks here: root, or iproute2's ``ip``."""
    if euid() != 0:
        raise UsageError("--netns needs root (it creates network namespaces and veth links); "
                         f"this process runs as uid {euid()}")
    if which("ip") is None:
        raise UsageError("--netns needs iproute2's `ip` on PATH (apt-get install iproute2)")


def list_namespaces() -> list[str]:
    """The names of ``ip netns list`` (each line is ``NAME`` or ``NAME (id: N)``)."""
    out = ip_command(["netns", "list"]).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_stale(log: Callable[[str], None], own_pid: int | None = None) -> list[str]:
    """Delete the namespaces of ``up --netns`` runs whose launcher pid is gone (or is this
    process: a run that had this pid before is gone too); returns their names."""
    own_pid = os.getpid() if own_pid is None else own_pid
    gone = []
    for name in list_namespaces():
        m = _NAME.match(name)
        if m and (int(m.group(1)) == own_pid or not _pid_alive(int(m.group(1)))):
            try:
                ip_command(["netns", "del", name])
                gone.append(name)
            except NetnsError as exc:
                log(f"could not delete the stale namespace {name}: {exc}")
    if gone:
        log(f"deleted {len(gone)} namespace(s) left by runs that are gone: {', '.join(gone)}")
    return gone


@dataclass
class Part:
    """One "host" of the run: its namespace, its address, the hub's port it is plugged into."""

    netns: str
    address: str
    port: str  # the veth end in the hub namespace (a port of br0)


@dataclass
class NetnsRun:
    """The namespaces of one run (names from ``pid``); :meth:`create` makes them, :meth:`delete` removes them."""

    n: int
    pid: int = field(default_factory=os.getpid)
    gcs: bool = True
    created: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not 1 <= self.n <= MAX_VEHICLES:
            raise UsageError(f"--netns: {self.n} vehicles do not fit the run's subnet {SUBNET} "
                             f"(at most {MAX_VEHICLES})")
        p = f"{PREFIX}{self.pid}"
        self.hub = f"{p}-hub"
        self.bridge = Part(f"{p}-bridge", BRIDGE_ADDRESS, "p-bridge")
        self.companions = {i: Part(f"{p}-c{i}", companion_address(i), f"p-c{i}") for i in range(1, self.n + 1)}
        self.ground = Part(f"{p}-gcs", GCS_ADDRESS, "p-gcs") if self.gcs else None

    @property
    def parts(self) -> list[Part]:
        return [self.bridge, *self.companions.values(), *([self.ground] if self.ground else [])]

    @property
    def names(self) -> list[str]:
        return [self.hub, *(p.netns for p in self.parts)]

    def exec_prefix(self, part: Part) -> list[str]:
        return ["ip", "netns", "exec", part.netns]

    def create(self) -> None:
        """The hub with its switch, then every part plugged into it. The first ``ip netns add``
        refused: UsageError (namespaces are not allowed here); any later failure: NetnsError.
        Whatever was made before a failure is deleted."""
        try:
            ip_command(["netns", "add", self.hub])
        except NetnsError as exc:
            raise UsageError(f"--netns: network namespaces are not allowed here: {exc}") from None
        self.created.append(self.hub)
        try:
            ip_command(["-n", self.hub, "link", "add", "br0", "type", "bridge"])
            ip_command(["-n", self.hub, "link", "set", "br0", "up"])
            for part in self.parts:
                ip_command(["netns", "add", part.netns])
                self.created.append(part.netns)
                ip_command(["-n", self.hub, "link", "add", part.port, "type", "veth",
                            "peer", "name", "eth0", "netns", part.netns])
                ip_command(["-n", self.hub, "link", "set", part.port, "master", "br0", "up"])
                ip_command(["-n", part.netns, "addr", "add", f"{part.address}/{SUBNET.prefixlen}", "dev", "eth0"])
                ip_command(["-n", part.netns, "link", "set", "eth0", "up"])
                ip_command(["-n", part.netns, "link", "set", "lo", "up"])
        except BaseException:
            self.delete()
            raise

    def delete(self) -> list[str]:
        """Delete every namespace this run created (their veth ends go with them); idempotent.
        Returns the ``ip`` errors (a namespace that is already gone is none)."""
        errors = []
        for name in reversed(self.created):
            try:
                ip_command(["netns", "del", name])
            except NetnsError as exc:
                if "No such file" not in str(exc):
                    errors.append(str(exc))
        self.created.clear()
        return errors
