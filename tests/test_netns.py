"""``sim-bridge up --netns``: the stack on separate "hosts" (Linux network namespaces).

The flight: paper-cyclic in lockstep for 60 s with the bridge + radio, each companion and a
listening ground station (tests/netns_gcs.py) each in its own namespace on 10.77.0.0/24. It
must converge like the loopback run (tests/test_sitl_e2e.py: at t = 60 s the CM within
0.05 m of (3, 0) and every side within 0.05 m of sqrt 3) and stay within 0.05 m of the batch
engine (tests/test_batch_sitl_parity.py); every process must have run in the namespace
endpoints.json names (its /proc/PID/ns/net is that namespace's), on a non-loopback address,
and the ground station must have heard every vehicle from the bridge's address. After the
run, on a companion's death and on Ctrl-C, no namespace, veth or process is left.

Skipped (with the reason) where namespaces cannot be created: not root, no ``ip``, or a
kernel / container that refuses ``ip netns add``. The in-process cases at the end (no
namespace needed) check the refusals and ``up --host`` / ``--gcs-command``.
"""

from __future__ import annotations

import ipaddress
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import procs
from flightcore.errors import UsageError
from sim_bridge import cli, netns
from test_sitl_e2e import SIDE, pairwise, positions_at

pytestmark = pytest.mark.sitl
HERE = Path(__file__).resolve().parent
GCS = HERE / "netns_gcs.py"
FAKE = HERE / "sitl_fakes.py"
SUBNET = ipaddress.IPv4Network("10.77.0.0/24")


def _why_no_netns() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "no iproute2 `ip` on PATH"
    name = f"qfprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True, timeout=10)
    if r.returncode != 0:
        return f"`ip netns add` is refused here: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10, check=True)
    return None


@pytest.fixture(scope="module")
def netns_ok():
    why = _why_no_netns()
    if why:
        pytest.skip(why)


def run_namespaces(pid: int) -> list[str]:
    """The namespaces of the run whose launcher is ``pid``."""
    return [n for n in netns.list_namespaces() if n.startswith(f"qfn{pid}-")]


def root_links() -> str:
    return subprocess.run(["ip", "-o", "link"], capture_output=True, text=True, timeout=10, check=True).stdout


def start_up(out: Path, *args) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "sim_bridge.cli", "up", "--netns", "--vehicles", "3", "--scenario", "paper-cyclic",
           "--out", str(out), *args]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def clean_up(p: subprocess.Popen, out: Path) -> None:
    """Stop the run and every process it recorded; delete any namespace it left (a failed test)."""
    procs.stop_run(p, out)
    for name in run_namespaces(p.pid):
        subprocess.run(["ip", "netns", "del", name], timeout=10)


def ns_inode(pid: int) -> str:
    return os.readlink(f"/proc/{pid}/ns/net")


def named_ns_inode(name: str) -> str:
    return f"net:[{os.stat(f'/run/netns/{name}').st_ino}]"


def wait_for(path: Path, timeout_s: float = 30.0) -> None:
    end = time.monotonic() + timeout_s
    while not path.exists():
        assert time.monotonic() < end, f"{path} did not appear within {timeout_s} s"
        time.sleep(0.05)


def assert_nothing_left(p: subprocess.Popen, out: Path) -> None:
    assert run_namespaces(p.pid) == [], "a namespace outlived the run"
    assert f"qfn{p.pid}" not in root_links() and "p-bridge" not in root_links()
    assert not [r["pid"] for r in json.loads((out / "endpoints.json").read_text()) if procs.alive(r["pid"])]


class TestPaperCyclicInNamespaces:
    """One 60 s lockstep flight in namespaces, several checks."""

    @pytest.fixture(scope="class")
    def run(self, netns_ok, tmp_path_factory):
        out = tmp_path_factory.mktemp("netns-paper-cyclic")
        gcs = shlex.join([sys.executable, str(GCS), "{gcs_url}", str(out / "gcs.json"), "--max-s", "200"])
        p = start_up(out, "--lockstep", "--duration", "60", "--gcs-command", gcs)
        try:
            wait_for(out / "endpoints.json")
            procs.wait_for_flight(out, 1.0, timeout_s=120)  # every process is in its namespace by now
            recs = json.loads((out / "endpoints.json").read_text())
            seen = {r["pid"]: (ns_inode(r["pid"]), named_ns_inode(r["netns"])) for r in recs}
            names_during = run_namespaces(p.pid)
            stdout, stderr = p.communicate(timeout=300)
        finally:
            clean_up(p, out)
        return out, p, recs, seen, names_during, stdout, stderr

    def test_exits_0_and_leaves_no_namespace_veth_or_process(self, run):
        out, p, recs, _, names_during, stdout, stderr = run
        assert p.returncode == 0, f"stdout:\n{stdout}\nstderr:\n{stderr}"
        assert [(r["role"], r["sysid"]) for r in recs] == [("bridge", None), ("companion", 1), ("companion", 2),
                                                          ("companion", 3), ("gcs", None)]
        assert sorted(names_during) == sorted([f"qfn{p.pid}-{s}" for s in ("hub", "bridge", "c1", "c2", "c3", "gcs")])
        assert_nothing_left(p, out)

    def test_converges_like_the_loopback_run_and_the_batch_engine(self, run):
        from flightcore import scenario
        from sim_bridge import batch

        out, p, *_ = run
        assert p.returncode == 0
        pos = positions_at(out, 60.0)
        cm = pos[:, :2].mean(axis=0)
        assert np.hypot(*(cm - np.array((3.0, 0.0)))) < 0.05, f"CM {cm} at t=60"
        assert np.all(np.abs(np.array(pairwise(pos)) - SIDE) < 0.05), f"distances {pairwise(pos)} at t=60"
        r = batch.simulate(scenario.load("paper-cyclic", ["duration=60.0"]).resolve())
        k = int(np.argmin(np.abs(r.t - 60.0)))
        assert np.abs(pos[:, :2] - r.states[k, 0, :, 0:2]).max() < 0.05
        summary = json.loads((out / "summary.json").read_text())
        assert all(v["failsafe_ticks"] == 0 for v in summary["sitl"]["vehicles"].values())

    def test_every_process_ran_in_its_own_namespace_on_a_real_address(self, run):
        _, _, recs, seen, *_ = run
        own = ns_inode(os.getpid())
        inodes = [seen[r["pid"]][0] for r in recs]
        assert len(set(inodes)) == len(recs) and own not in inodes, inodes
        for r in recs:
            assert seen[r["pid"]][0] == seen[r["pid"]][1], f"{r['role']} {r['sysid']} is not in {r['netns']}"
            assert r["argv"][:4] == ["ip", "netns", "exec", r["netns"]]
            addr = ipaddress.IPv4Address(r["address"])
            assert addr in SUBNET and not addr.is_loopback
            for url in r["listens"] + r["sends_to"]:
                host = url.split(":")[1]
                assert ipaddress.IPv4Address(host) in SUBNET, url
        bridge, *companions, gcs = recs
        assert bridge["address"] == "10.77.0.1" and gcs["address"] == "10.77.0.2"
        assert [c["address"] for c in companions] == ["10.77.0.11", "10.77.0.12", "10.77.0.13"]
        assert all(f"udpout:10.77.0.1:{14600 + c['sysid']}" in c["sends_to"] for c in companions)

    def test_the_ground_station_hears_every_vehicle_from_the_bridge_address(self, run):
        out, _, recs, seen, *_ = run
        heard = json.loads((out / "gcs.json").read_text())
        assert heard["listened"] == ["10.77.0.2", 14550] and heard["senders"] == ["10.77.0.1"]
        assert heard["netns"] == seen[recs[-1]["pid"]][0]
        for i in (1, 2, 3):  # HEARTBEAT (0) at 1 Hz and LOCAL_POSITION_NED (32) at 10 Hz, 60 s
            assert heard["frames"].get(f"{i}/0", 0) >= 55 and heard["frames"].get(f"{i}/32", 0) >= 550, heard


def test_a_dead_companion_or_ctrl_c_deletes_the_namespaces_and_stale_ones_go(netns_ok, tmp_path):
    dead = subprocess.Popen(["true"])
    dead.wait(10)
    stale = f"qfn{dead.pid}-hub"  # as left by a launcher killed with SIGKILL
    subprocess.run(["ip", "netns", "add", stale], check=True, timeout=10)
    fake = shlex.join([sys.executable, str(FAKE), "--crash-sysid", "2", "--crash-after", "1"])
    p = start_up(tmp_path / "crash", "--lockstep", "--duration", "600", "--companion-command", fake)
    try:
        out, err = p.communicate(timeout=120)
    finally:
        clean_up(p, tmp_path / "crash")
        subprocess.run(["ip", "netns", "del", stale], capture_output=True, timeout=10)
    assert p.returncode == 1, err
    assert "companion 2 (pid" in err and "exited with status 3" in err
    assert f"namespace(s) left by runs that are gone: {stale}" in err
    assert_nothing_left(p, tmp_path / "crash")

    fake = shlex.join([sys.executable, str(FAKE)])
    p = start_up(tmp_path / "int", "--realtime", "--duration", "600", "--companion-command", fake)
    try:
        wait_for(tmp_path / "int" / "endpoints.json")
        assert len(run_namespaces(p.pid)) == 6
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    finally:
        clean_up(p, tmp_path / "int")
    assert p.returncode == 128 + signal.SIGINT, err
    assert_nothing_left(p, tmp_path / "int")


@pytest.mark.parametrize("args, message", [
    (["--netns", "--serial"], "--netns puts every link on IP between namespaces, --serial on pseudo-terminals"),
    (["--netns", "--host", "127.0.0.2"], "--host 127.0.0.2: --netns gives every part its own address"),
    (["--netns", "--gcs-url", "udpout:192.0.2.7:14550"], "--gcs-url udpout:192.0.2.7:14550: with --netns"),
    (["--host", "0.0.0.0"], "--host '0.0.0.0': the companions need an address to send to"),
    (["--host", "192.0.2.7"], "--host 192.0.2.7: not an address of this host"),
    (["--gcs-url", "none", "--gcs-command", "true"], "--gcs-command needs a ground-station node"),
])
def test_network_flags_that_cannot_be_honoured_are_refused_by_name(tmp_path, capsys, args, message):
    rc = cli.main(["up", "--scenario", "paper-cyclic", "--out", str(tmp_path), *args])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "endpoints.json").exists()


def test_netns_refuses_without_root_or_ip():
    with pytest.raises(UsageError, match="--netns needs root .* runs as uid 1000"):
        netns.check_allowed(euid=lambda: 1000)
    with pytest.raises(UsageError, match="--netns needs iproute2's `ip` on PATH"):
        netns.check_allowed(euid=lambda: 0, which=lambda name: None)
    with pytest.raises(UsageError, match="244 vehicles do not fit the run's subnet 10.77.0.0/24"):
        netns.NetnsRun(244)


def test_build_specs_puts_every_part_on_the_given_host(tmp_path):
    from sim_bridge import launcher

    args = cli.build_parser().parse_args(["up", "--scenario", "paper-cyclic", "--host", "127.0.0.2",
                                          "--gcs-url", "udpout:127.0.0.1:14550", "--gcs-command", "gcs {gcs_url}"])
    bridge, c1, c2, gcs = launcher.build_specs(args, 2, 14600, 14700, tmp_path)
    assert bridge.argv[bridge.argv.index("--fc-url-template") + 1] == "udpin:127.0.0.2:{port}"
    assert bridge.argv[bridge.argv.index("--radio-host") + 1] == "127.0.0.2"
    assert c2.sends_to == ["udpout:127.0.0.2:14602", "udpout:127.0.0.2:14702"]
    assert gcs.argv == ["gcs", "udpin:127.0.0.1:14550"] and gcs.role == "gcs" and gcs.netns is None
    net = netns.NetnsRun(2, pid=4242)
    args.host = launcher.HOST
    bridge, c1, c2, gcs = launcher.build_specs(args, 2, 14600, 14700, tmp_path, net=net)
    assert bridge.argv[:4] == ["ip", "netns", "exec", "qfn4242-bridge"] and "udpout:10.77.0.2:14550" in bridge.argv
    assert c1.netns == "qfn4242-c1" and c1.sends_to == ["udpout:10.77.0.1:14601", "udpout:10.77.0.1:14701"]
    assert gcs.argv == ["ip", "netns", "exec", "qfn4242-gcs", "gcs", "udpin:10.77.0.2:14550"]


def test_serial_leaves_the_ground_station_on_udp(tmp_path):
    from sim_bridge import launcher, ptys

    args = cli.build_parser().parse_args(["up", "--scenario", "paper-cyclic", "--serial",
                                          "--gcs-command", "gcs {gcs_url}"])
    specs = launcher.build_specs(args, 2, 14600, 14700, tmp_path)
    pairs = ptys.open_ptys(2)
    try:
        ptys.apply_serial(specs, pairs, 57600, 921600)
    finally:
        pairs.close()
    assert specs[1].sends_to[0].startswith("/dev/pts/") and specs[-1].argv == ["gcs", "udpin:127.0.0.1:14550"]


def test_the_printed_ground_station_commands_can_be_pasted(tmp_path):
    """What `up` prints names the console's whole command, as docs/sitl.md gives it: in the
    ground station's namespace under --netns, with the run's key."""
    from sim_bridge import launcher

    net = netns.NetnsRun(3, pid=4242)
    key = tmp_path / "signing.key"
    hint = launcher.gcs_hint("udpin:10.77.0.2:14550", net, key)
    assert "ip netns exec qfn4242-gcs mavproxy.py --master udpin:10.77.0.2:14550" in hint
    assert f"ip netns exec qfn4242-gcs groundstation --connect udpin:10.77.0.2:14550 --key {key}" in hint
    hint = launcher.gcs_hint("udpin:127.0.0.1:14550", None, None)
    assert hint.endswith("or the console with groundstation --connect udpin:127.0.0.1:14550")
