"""A second companion started as ``--sysid 2`` next to a running SITL fleet (real time): the
real companion 2, the radio hub and the console each detect and name it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from groundstation.app import make_app
from groundstation.sitl import SitlStack, alive, pick_udp_port
from groundstation.source import GCS_COMPID, LinkSource, sign_link
from mavio.link import GCS_SYSID, RADIO_SYSID, open_link
from mavio.tlog import read_tlog

from gcs_support import run_async, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.sitl, pytest.mark.realtime]


def _radio_base(out) -> int:
    end = time.monotonic() + 30
    while time.monotonic() < end:
        try:
            for rec in json.loads((out / "endpoints.json").read_text()):
                if rec["role"] == "bridge":
                    argv = rec["argv"]
                    return int(argv[argv.index("--radio-base-port") + 1])
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.2)
    raise AssertionError("no endpoints.json")


def _texts(path, sysid) -> list[str]:
    out, chunks = [], {}
    for _, m in read_tlog(path):
        if m.get_type() != "STATUSTEXT" or m.get_srcSystem() != sysid:
            continue
        if m.id:
            chunks.setdefault(m.id, []).append(m.text)
            if len(m.text) < 50:
                out.append("".join(chunks.pop(m.id)))
        else:
            out.append(m.text)
    return out


@run_async
async def test_second_companion_with_sysid_2_is_named_by_the_companion_the_hub_and_the_console(tmp_path):
    out = tmp_path / "sitl"
    stack = SitlStack(3, "paper-cyclic", out, pick_udp_port(), lockstep=False, duration_s=120.0)
    link = open_link(stack.gcs_url, GCS_SYSID, GCS_COMPID, whole_datagrams=True)
    sign_link(link, stack.key())
    app = make_app(LinkSource(link), scenario="paper-cyclic", tlog_path=tmp_path / "gcs.tlog")
    rogue = None
    stack.start()
    try:
        async with app.run_test(size=(120, 40)) as pilot:
            await wait_until(pilot, lambda: len(app.model.vehicles) == 3, timeout_s=90, what="3 vehicles")
            await pilot.pause(2.0)
            assert all(v.duplicate is None for v in app.model.vehicles.values())
            node3 = _radio_base(out) + 3  # it sends into another node's socket: its own radio
            rogue = subprocess.Popen(
                [sys.executable, "-m", "companion.cli", "--sysid", "2", "--scenario", "paper-cyclic",
                 "--autopilot", f"udpout:127.0.0.1:{pick_udp_port()}", "--radio", f"udpout:127.0.0.1:{node3}",
                 "--key", str(stack.key_path), "--exit-after-silent", "60"],
                stdout=open(tmp_path / "rogue.log", "wb"), stderr=subprocess.STDOUT, start_new_session=True)
            await wait_until(pilot, lambda: app.model.vehicles[2].duplicate is not None, timeout_s=30,
                             what="the console's duplicate mark")
            await wait_until(pilot, lambda: any(e.sysid == RADIO_SYSID and "duplicate sysid 2" in e.text
                                                for e in app.model.events), timeout_s=15, what="the radio's error")
            await wait_until(pilot, lambda: any(e.sysid == 2 and e.text.startswith("duplicate sysid 2: another")
                                                for e in app.model.events), timeout_s=15,
                             what="companion 2's error")
            dup = [e.text for e in app.model.events if e.kind == "duplicate"]
            print("\n" + "\n".join(dup + [e.text for e in app.model.events if "duplicate sysid" in e.text][:2]))
            assert dup[0].startswith("vehicle 2: DUPLICATE SYSID, two sources send as 2/191: source A")
            assert 51 not in app.model.vehicles and set(app.model.vehicles) == {1, 2, 3}
    finally:
        if rogue is not None:
            os.killpg(rogue.pid, signal.SIGTERM)
            rogue.wait(10)
        stack.stop()
    for pid in stack.recorded_pids():
        assert not alive(pid)
    said = _texts(out / "radio.tlog", 2)
    assert any(t.startswith("duplicate sysid 2: another source sends as vehicle 2 (") for t in said), said
    summary = json.loads((out / "summary.json").read_text())
    text = json.dumps(summary)
    assert "duplicate sysid 2: node 2 from 127.0.0.1:" in text and "and node 3 from 127.0.0.1:" in text
