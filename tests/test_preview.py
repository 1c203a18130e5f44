"""The preview before a change (issue 11, point 3): the simulated check's figures (closest
approach, peak tilt, settling, fence) from live states, and ``sim-bridge preview``."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from flightcore import scenario as scen
from sim_bridge import batch, verdict


@functools.lru_cache(maxsize=1)
def hovering_triangle() -> np.ndarray:
    """(3, 12) states of paper-cyclic's triangle after 40 s (hovering at its slots)."""
    tri = scen.load("paper-cyclic", ["safety.min_separation=0"]).resolve()
    return batch.simulate(tri, duration=40.0, runs=1).states[-1, 0].copy()


def preview(shape: str, min_sep: float) -> verdict.SimulatedCheck:
    m = scen.load("paper-cyclic", [f'formation.shape="{shape}"', f"safety.min_separation={min_sep}"]).resolve()
    return verdict.simulated_check(verdict.live_mission(m, 40.0, None), hovering_triangle(),
                                   start="from the live states", output_rate_hz=verdict.PREVIEW_OUTPUT_RATE_HZ)


def test_triangle_to_line_y_without_avoidance_predicts_a_near_collision():
    c = preview("line-y", 0.0)
    assert c.simulated and c.finite
    assert c.min_separation_m < 0.1  # vehicles 1 and 3 cross the line's middle
    assert c.min_separation_pair == (1, 3) and 2.0 < c.min_separation_at_s < 6.0
    assert c.separation_limit_m == verdict.PREVIEW_SEPARATION_OFF_M == 0.6  # avoidance off: the default
    assert c.separation_ok is False and not c.safe
    assert 5.0 < c.peak_tilt_deg < 30.0
    assert c.fence_ok is None and c.fence_text == "no fence"
    labels = [k for k, _ in c.figures()]
    assert labels == ["min separation", "peak tilt", "settling", "fence"]
    assert "BROKEN" in dict(c.figures())["min separation"]
    d = c.as_dict()
    assert d["separation_ok"] is False and d["safe"] is False and d["fence_ok"] is None
    assert d["min_separation_pair"] == [1, 3] and d["min_separation_m"] == pytest.approx(c.min_separation_m)


def test_the_same_change_with_the_avoidance_on_is_safe():
    c = preview("line-y", 0.6)
    assert c.separation_limit_m == 0.6
    assert c.min_separation_m >= 0.6 and c.separation_ok is True and c.safe
    assert c.settled and math.isfinite(c.settling_s)
    assert "BROKEN" not in c.figures_line


def test_a_broken_fence_alone_makes_the_preview_unsafe():
    """The place for [geofence]: fence_ok False needs the confirmation as a broken separation does."""
    import dataclasses

    c = preview("line-x", 0.6)
    assert c.safe and c.fence_ok is None
    bad = dataclasses.replace(c, fence_ok=False)
    assert not bad.safe and bad.separation_ok is True and dict(bad.figures())["fence"] == "BROKEN"
    assert dataclasses.replace(c, fence_ok=True).fence_text == "holds"


def test_preview_of_20_vehicles_runs_at_the_preview_rate_and_names_its_closest_pair():
    """What it costs is benchmarks/bench_preview.py's (docs/performance.md); here, what it is."""
    m = scen.load("paper-cyclic", ["vehicles.count=20", 'formation.shape="line-y"']).resolve()
    c = verdict.simulated_check(m, output_rate_hz=verdict.PREVIEW_OUTPUT_RATE_HZ)
    assert c.simulated and c.window_s == 120.0 and c.output_rate_hz == verdict.PREVIEW_OUTPUT_RATE_HZ
    assert c.wall_s > 0.0 and math.isfinite(c.min_separation_m) and math.isfinite(c.peak_tilt_deg)
    i, j = c.min_separation_pair
    assert 1 <= i < j <= 20


def test_preview_samples_are_fine_enough_for_the_closest_approach():
    """20 Hz samples find the crossing's closest approach to 0.01 m of 100 Hz ones (2 Hz: 0.035 m off)."""
    m = scen.load("paper-cyclic", ['formation.shape="line-y"', "safety.min_separation=0"]).resolve()
    held = verdict.live_mission(m, 40.0, None)
    fine = verdict.simulated_check(held, hovering_triangle(), output_rate_hz=100.0)
    c = preview("line-y", 0.0)
    assert abs(c.min_separation_m - fine.min_separation_m) < 0.01
    assert abs(c.peak_tilt_deg - fine.peak_tilt_deg) < 0.5


def test_fence_holds_checks_every_sample_against_the_polygon_and_the_ceiling():
    """A box x in [-3, 12.5], y in [-4, 4], ceiling 10 m: the crossing rule over every sample."""
    fence = scen.load("paper-cyclic", ["geofence.enable=true", "geofence.x_min=-3", "geofence.x_max=12.5",
                                       "geofence.y_min=-4", "geofence.y_max=4"]).geofence
    s = np.zeros((5, 3, 12))
    s[..., 0], s[..., 1], s[..., 2] = 1.0, 0.5, 1.0
    assert verdict.fence_holds(fence, s) is True
    out = s.copy()
    out[3, 2, 0] = 12.6  # one vehicle, one sample, 0.1 m past x_max
    assert verdict.fence_holds(fence, out) is False
    high = s.copy()
    high[1, 0, 2] = 10.5  # above the ceiling
    assert verdict.fence_holds(fence, high) is False
    assert verdict.fence_holds(scen.load("paper-cyclic").geofence, out) is None  # no fence


def test_a_preview_inside_a_fence_says_it_holds():
    m = scen.load("paper-cyclic", ['formation.shape="line-y"', "geofence.enable=true", "geofence.x_min=-3",
                                   "geofence.x_max=12.5", "geofence.y_min=-4", "geofence.y_max=4"]).resolve()
    c = verdict.simulated_check(verdict.live_mission(m, 40.0, None), hovering_triangle(),
                                start="from the live states", output_rate_hz=verdict.PREVIEW_OUTPUT_RATE_HZ)
    assert c.fence_ok is True and c.fence_text == "holds" and c.safe
