"""The batch engine's watch lists (sim_bridge.batch.watch_lists) of a large dense fleet are
built in memory about their own size (not the two-hop O(N^3) expansion), and a fleet whose
tables exceed the limit is refused by name before anything is allocated."""

import tracemalloc
from types import SimpleNamespace

import numpy as np
import pytest

from flightcore.errors import ConfigError
from sim_bridge import batch


def complete(n, leader=0):
    """A stand-in Mission of ``n`` vehicles on the complete graph (only what watch_lists reads)."""
    indptr = np.arange(n + 1, dtype=np.int64) * (n - 1)
    indices = np.array([j for i in range(n) for j in range(n) if j != i], dtype=np.int32) if n < 200 else \
        np.concatenate([np.delete(np.arange(n, dtype=np.int32), i) for i in range(n)])
    return SimpleNamespace(n=n, leader=leader, graph=SimpleNamespace(kind="complete"),
                           csr=lambda: (indptr, indices, np.ones(indices.shape[0])))


def test_a_complete_fleet_of_2000_tracks_everyone_without_the_two_hop_blow_up():
    m = complete(2000, leader=3)
    tracemalloc.start()
    wptr, wids = batch.watch_lists(m)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    n = m.n
    assert wids.shape == (n * (n - 1),)
    np.testing.assert_array_equal(np.diff(wptr), n - 1)
    np.testing.assert_array_equal(wids[:n - 1], np.arange(1, n))
    np.testing.assert_array_equal(wids[-(n - 1):], np.arange(n - 1))
    # the old expansion held n^3 = 8e9 int64 (59.6 GiB); this holds a few arrays of n^2
    assert peak < 1.5e9, f"peak {peak / 1e9:.2f} GB"


def test_a_fleet_beyond_the_limit_is_refused_naming_the_size():
    with pytest.raises(ConfigError, match=r"vehicles.count=3000 over topology.kind='complete': the neighbour tables "
                                          r"would hold up to 8,997,000 entries per run .* limit of 8,000,000"):
        batch.watch_size(complete(3000))


def test_a_record_beyond_the_limit_is_refused_before_anything_runs(tmp_path, capsys):
    """1,001 vehicles sampled at the physics rate for 800 s: 800,001 samples, 12.8e9 values
    (a 72 GiB allocation that failed with a traceback, or a smaller one that fills the memory
    and is killed writing its rows). Refused by name, exit 2, nothing written; the 100,000
    vehicles for 1 s of docs/performance.md stay inside the limit."""
    from flightcore import scenario
    from sim_bridge import cli

    big = ["vehicles.count=1001", "formation.shape=grid", "topology.kind=complete", "law.normalise_consensus=true",
           "output.rate_hz=1000", "duration=800", "safety.min_separation=0"]
    with pytest.raises(ConfigError, match=r"vehicles.count=1001 for duration=800 s at output.rate_hz=1000: 800,001 "
                                          r"samples of every vehicle would hold 12,812,816,016 values per run, more "
                                          r"than the batch engine's limit of 250,000,000"):
        batch.record_size(scenario.load("paper-cyclic", big).resolve())
    out = tmp_path / "x"
    sets = [a for kv in big for a in ("--set", kv)]
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), *sets]) == 2
    assert "more than the batch engine's limit of 250,000,000" in capsys.readouterr().err
    assert not out.exists()
    fleet = SimpleNamespace(n=100_000, scenario=scenario.load("paper-cyclic", ["duration=1"]))
    assert batch.record_size(fleet) == 21 * 100_000 * 16


BIG_DENSE = ["vehicles.count=100", "formation.shape=grid", "topology.kind=complete", "law.normalise_consensus=true",
             "safety.min_separation=0", "duration=1"]


@pytest.mark.parametrize("sets, needle", [
    (BIG_DENSE, "vehicles.count=100 over topology.kind='complete': the neighbour tables would hold up to 9,900 "
                "entries per run"),
    (["sim.link=radio", "radio.collisions=true"], "radio.collisions=true is not modelled by the batch engine"),
    (["sim.link=ideal", "radio.loss=0.1"], "radio.loss is set but sim.link='ideal' has no radio"),
    (["sim.link=radio", "radio.losss=0.1"], "radio.losss is not a radio setting"),
])
def test_batch_refuses_what_the_engine_cannot_run_before_anything_runs(tmp_path, capsys, monkeypatch, sets, needle):
    """sim-bridge batch: neighbour tables beyond the limit (lowered here), a radio setting the
    batch channel does not model or the ideal link has no use for, exit 2 naming it, nothing written."""
    from sim_bridge import cli

    monkeypatch.setattr(batch, "MAX_WATCH_ENTRIES", 5_000)
    out = tmp_path / "x"
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out),
                     *[a for kv in sets for a in ("--set", kv)]]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_a_sweep_point_beyond_the_table_limit_is_refused_when_planned(monkeypatch):
    from sim_bridge import sweep

    monkeypatch.setattr(batch, "MAX_WATCH_ENTRIES", 5_000)
    spec = sweep.spec_from_table({"scenario": "paper-cyclic", "seeds": 1,
                                  "set": {"formation.shape": "grid", "topology.kind": "complete",
                                          "law.normalise_consensus": True, "safety.min_separation": 0.0,
                                          "duration": 1.0},
                                  "grid": {"vehicles.count": [50, 100]}})
    with pytest.raises(sweep.SpecError, match=r"grid point vehicles.count=100: vehicles.count=100 over "
                                              r"topology.kind='complete': the neighbour tables .* limit of 5,000"):
        sweep.plan(spec)


@pytest.mark.parametrize("sets, grid, needle", [
    ({"sim.link": "radio"}, {"radio.collisions": [False, True]},
     "grid point radio.collisions=true: radio.collisions=true is not modelled by the batch engine"),
    ({"radio.loss": 0.1}, {"sim.link": ["radio", "ideal"]},
     "grid point sim.link=\"ideal\": radio.loss is set but sim.link='ideal' has no radio"),
])
def test_a_sweep_point_its_run_would_refuse_is_refused_when_planned(sets, grid, needle):
    """What a point's run refuses once it starts (an unmodelled radio setting, a radio setting on
    the ideal link) is refused while the sweep is planned, naming the point: it was a traceback
    from the run and exit 1."""
    from sim_bridge import sweep

    spec = sweep.spec_from_table({"scenario": "paper-cyclic", "seeds": 1, "set": {"duration": 1.0, **sets},
                                  "grid": grid})
    with pytest.raises(sweep.SpecError) as exc:
        sweep.plan(spec)
    assert needle in str(exc.value)
