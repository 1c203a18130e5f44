"""The batch engine's channel model against the event-driven 802.15.4 medium it stands for."""

from __future__ import annotations

import numpy as np
import pytest

from flightcore import scenario
from sim_bridge import batch, channel
from sim_bridge.radio import RadioConfig, RadioConfigError


@pytest.mark.parametrize("n, rate, slots", [(3, 10.0, True), (10, 10.0, True), (15, 20.0, True),
                                            (6, 10.0, False), (12, 5.0, False)])
def test_access_curve_matches_the_medium(n, rate, slots):
    load, measured = channel.calibrate(n, rate, slots, duration_s=10.0, seed=1)
    model = channel.access_staggered(load) if slots else channel.access_synchronised(n, load)
    assert abs(float(model) - measured) < 0.04, (load, measured, float(model))


def test_access_falls_with_load_and_domain_size():
    loads = np.linspace(0, 20, 81)
    p = channel.access_staggered(loads)
    assert p[0] == 1.0 and np.all(np.diff(p) <= 1e-12) and p[-1] < 0.1
    assert channel.access_synchronised(30, 0.5) < channel.access_synchronised(3, 0.5) < 1.0


def test_range_limits_the_contention_domain():
    pos = np.zeros((4, 3))
    pos[:, 0] = [0.0, 1.0, 10.0, 11.0]
    assert list(channel.domain_sizes(pos, None)) == [4, 4, 4, 4]
    assert list(channel.domain_sizes(pos, 2.0)) == [2, 2, 2, 2]


def test_unmodelled_radio_settings_are_refused_by_name():
    with pytest.raises(RadioConfigError, match=r"radio.collisions=true is not modelled"):
        channel.check_config({"collisions": True})
    with pytest.raises(RadioConfigError, match="radio.mac_max_csma_backoffs=2"):
        channel.check_config({"mac_max_csma_backoffs": 2})
    assert channel.check_config({"loss": 0.3, "range_m": 50.0}).loss == 0.3


def test_batch_delivery_follows_loss_and_channel():
    """30% independent loss on 3 vehicles: about 70% of in-range frames arrive, nearly all
    get on the air; 12 vehicles at 10 Hz fill the channel: access near the 0.81 measured on
    the event-driven medium (the batch draws from the model's curve, so the model alone
    would be the batch engine checked against itself)."""
    r = batch.simulate(scenario.load("paper-cyclic", ["radio.loss=0.3", "duration=20"]).resolve(), record=False)
    s = r.radio_summary()
    assert s["channel_access"] > 0.99 and abs(s["delivered_fraction"] - 0.7) < 0.02
    m = scenario.load("paper-cyclic", ["vehicles.count=12", "formation.shape='polygon'", "sim.link='radio'",
                                       "duration=20", "topology.force=true",
                                       "safety.min_separation=0"]).resolve()  # slots 0.52 m apart
    s = batch.simulate(m, record=False).radio_summary()
    expected = float(channel.access_staggered(12 * channel.node_budget(RadioConfig(), 10.0)))
    assert abs(s["channel_access"] - expected) < 0.02
    _, measured = channel.calibrate(12, 10.0, True, duration_s=20.0, seed=1)  # the medium itself: 0.816
    assert abs(s["channel_access"] - measured) < 0.03, (s["channel_access"], measured)
