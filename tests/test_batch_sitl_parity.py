"""Batch and lockstep SITL agree on the same scenario and radio settings.

The batch engine flies the companions' broadcasts over its channel model and the SITL
flies companion processes over the emulated 802.15.4 medium; both call the same
per-vehicle law step. With 30% frame loss, and with vehicle 2's companion lost mid-flight
or never heard, both end within the formation's tolerance, and close to each other.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightcore import scenario
from sim_bridge import batch

from test_sitl_e2e import _check_clean_exit, pairwise, positions_at, run_up

pytestmark = [pytest.mark.sitl, pytest.mark.lockstep, pytest.mark.slow]
SIDE = math.sqrt(3.0)


def _batch_positions(name, overrides, t):
    r = batch.simulate(scenario.load(name, overrides).resolve())
    k = int(np.argmin(np.abs(r.t - t)))
    return r.states[k, 0, :, 0:3], r


def test_thirty_percent_loss_batch_and_sitl_end_in_formation(tmp_path):
    proc, _ = run_up(tmp_path, "--duration", "120", "--set", "radio.loss=0.3")
    _check_clean_exit(tmp_path, proc)
    sitl = positions_at(tmp_path, 120.0)
    bat, r = _batch_positions("paper-cyclic", ["radio.loss=0.3"], 120.0)
    assert r.link == "radio" and 0.6 < r.radio_summary()["delivered_fraction"] < 0.8
    for p in (sitl, bat):
        assert np.all(np.abs(np.array(pairwise(p)) - SIDE) < 0.05), f"distances {pairwise(p)}"
    assert np.abs(sitl[:, :2] - bat[:, :2]).max() < 0.05


@pytest.mark.parametrize("name", ["fault-companion-lost", "fault-never-heard"])
def test_vehicle_2_lost_leaves_1_and_3_at_their_side(tmp_path, name):
    proc, _ = run_up(tmp_path, "--scenario", name, "--duration", "120", "--companion-exit", "continue")
    _check_clean_exit(tmp_path, proc)
    sitl = positions_at(tmp_path, 120.0)
    bat, _ = _batch_positions(name, [], 120.0)
    for p in (sitl, bat):
        d13 = float(np.linalg.norm(p[0, :2] - p[2, :2]))
        assert abs(d13 - SIDE) < 0.1, d13
        assert p[1, 2] < 0.05  # vehicle 2 is down (failsafe, then the ground)
    assert np.abs(sitl[[0, 2], :2] - bat[[0, 2], :2]).max() < 0.05
