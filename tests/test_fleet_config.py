"""One formation configuration for the whole fleet (companion/agreement.py), in process:
companions + the paper dynamics over a broadcast radio, lockstep (tests/fleet_harness.py).

A PARAM_SET of a fleet-wide parameter to one vehicle (what MAVProxy's ``param set`` and
QGroundControl send) is proposed to the fleet and applied by every vehicle at one time, or
by none; a neighbour flying another configuration is announced and left out of the
consensus, and the odd vehicle adopts the majority's configuration; with no majority every
vehicle holds. Under 30 % bursty loss a change made with the console's mechanism ends with
one radius across the fleet, run after run.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion import agreement, params
from companion.config import Setup
from flightcore import fleetconfig
from mavio.link import mavlink2 as mav

from fleet_harness import BURSTY_30, RadioFleet, distances, param_set

SIDE_2 = 2.0 * math.sqrt(3.0)  # side of the triangle of circumradius 2
STILL = "reference.waypoints=[{t = 0.0, x = 3.0, y = 0.0}]"  # the CM stays at (3, 0): no second leg


class Recorder:
    """What the ground station received: STATUSTEXTs (chunks joined) and PARAM_VALUEs."""

    def __init__(self, fleet: RadioFleet):
        self.texts: list[tuple[float, int, str]] = []
        self.values: list[tuple[float, int, str, float]] = []
        self.commands: list[tuple[float, int, int]] = []
        self._chunks: dict = {}
        fleet.on_gcs = self.on

    def on(self, t, m) -> None:
        kind = m.get_type()
        if kind == "STATUSTEXT":
            key = (m.get_srcSystem(), m.id)
            if m.id:
                self._chunks.setdefault(key, []).append(m.text)
                if len(m.text) == 50:
                    return
                text = "".join(self._chunks.pop(key))
            else:
                text = m.text
            self.texts.append((t, m.get_srcSystem(), text))
        elif kind == "PARAM_VALUE":
            self.values.append((t, m.get_srcSystem(), m.param_id, m.param_value))
        elif kind == "COMMAND_LONG":
            self.commands.append((t, m.get_srcSystem(), m.command))

    def said(self, sysid: int, words: str) -> list[str]:
        return [text for _, s, text in self.texts if s == sysid and words in text]


def fleet(*overrides, **kw) -> RadioFleet:
    return RadioFleet(Setup.load("paper-cyclic", list(overrides)), **kw)


# ------------------------------------------------------------------ the configuration id

def test_the_id_hashes_the_fleet_part_of_the_scenario_only():
    low = "law.integral_level=0.2"  # below half of every M1: each level can be halved alone
    base = Setup.load("paper-cyclic", [low])
    h = fleetconfig.config_hash(base.scenario)
    same = [Setup.load("paper-cyclic", [low, "formation.radius=1.0"]),  # 1 and 1.0 are one value
            params.apply(base, params.find("BCAST_RATE"), 5.0),  # per vehicle
            params.apply(base, params.find("NBR_TIMEOUT"), 2.0),
            Setup.load("paper-cyclic", [low, "radio.loss=0.3", "duration=30"])]
    assert all(fleetconfig.config_hash(s.scenario) == h for s in same)
    other = [params.apply(base, params.find(p.name), (p.get(base) * 0.5 or 0.05) if p.kind == "real" else
                          (0.0 if p.get(base) else 1.0))  # 0 (INT_GAIN, INT_OBS_DRAG) -> 0.05
             for p in params.PARAMS if p.fleet and p.name not in ("FORM_SHAPE", "TOPO_KIND", "LEADER_SYSID",
                                                                 "FORM_SPACING") and not p.name.startswith("FENCE_")]
    box = [low, "geofence.x_min=-3", "geofence.x_max=12", "geofence.y_min=-4", "geofence.y_max=4"]
    fenced = Setup.load("paper-cyclic", box + ["geofence.enable=true"])
    other += [Setup.load("paper-cyclic", box), fenced,  # the polygon has no parameter; FENCE_ENABLE
              params.apply(fenced, params.find("FENCE_MARGIN"), 0.5),
              params.apply(fenced, params.find("FENCE_ACTION"), 0.0),
              Setup.load("paper-cyclic", [low, "formation.min_separation=0.2"]),  # no parameter carries it
              params.apply(base, params.find("LEADER_SYSID"), 2.0)]
    hashes = {fleetconfig.config_hash(s.scenario) for s in other}
    assert h not in hashes and len(hashes) == len(other)
    assert -2 ** 31 <= h < 2 ** 31
    for v in (h, 0, -1, 2 ** 31 - 1, -2 ** 31):
        assert fleetconfig.join_hash(*fleetconfig.split_hash(v)) == v
    assert fleetconfig.join_hash(65536.0, 0.0) is None and fleetconfig.join_hash(1.5, 0.0) is None


def test_the_id_is_on_the_air_at_1_hz_and_with_every_change():
    f = fleet()
    got = []
    f.on_gcs = lambda t, m: got.append((m.get_srcSystem(), m.name, m.value, m.time_boot_ms)) \
        if m.get_type() == "NAMED_VALUE_INT" and m.name.startswith("CFG") else None
    f.run(5.0)
    h = f.comps[0].agreement.digest
    for sysid in (1, 2, 3):
        slot_ms = round((sysid - 1) * 100 / 3)  # its first state burst (10 Hz, staggered by sysid)
        mine = [g for g in got if g[0] == sysid]
        assert [g[1] for g in mine[:2]] == ["CFG_VER", "CFG_ID"]
        assert abs(mine[0][3] - slot_ms) <= 10 and mine[1][3] == mine[0][3]  # with the first burst, one stamp
        ids = [g for g in mine if g[1] == "CFG_ID"]
        assert all(g[2] == h for g in ids)
        # then at 1 Hz in its slot, 1 broadcast period after the first: the first of them waits
        # for the burst after the announcement's CFG_ID (one report's frame per burst)
        stamps = [g[3] for g in ids[1:]]
        assert len(stamps) == 5 and np.all(np.diff(stamps[1:]) == 1000)
        assert abs(stamps[0] - (200 + slot_ms)) <= 10 and abs(stamps[1] - (1100 + slot_ms)) <= 10
        assert [g[2] for g in mine if g[1] == "CFG_VER"] == [0] * 6
    got.clear()
    f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
    f.run(3.0)
    applied_ms = round(f.comps[0].agreement.changed_t * 1000)
    new = f.comps[0].agreement.digest
    for sysid in (1, 2, 3):  # each says so with its first state burst after the change (within 0.1 s)
        ver = [g[3] for g in got if g[0] == sysid and g[1] == "CFG_VER" and g[2] == 1]
        assert ver and applied_ms <= ver[0] <= applied_ms + 100
        assert (sysid, "CFG_ID", new, ver[0]) in got


# ------------------------------------------------------------------ a change for everyone

def test_param_set_to_one_vehicle_changes_the_whole_fleet_at_one_time():
    """MAVProxy's `param set FORM_RADIUS 2.0` addresses vehicle 1 only: vehicle 1 proposes it,
    2 and 3 acknowledge, all three fly it from the same tick; the triangle grows to 2 sqrt 3."""
    f = fleet(STILL)
    rec = Recorder(f)
    f.run(30.0)
    f.record_from = f.t
    f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
    f.run(1.0)
    echo = [(t, v) for t, s, name, v in rec.values if s == 1 and name == "FORM_RADIUS"]
    assert echo and echo[0][1] == 2.0 and echo[0][0] < 30.2  # answered at the decision, well inside MAVProxy's 1 s
    assert f.radii() == [1.0] * 3  # not yet: at the commit time
    f.run(3.0)
    assert f.radii() == [2.0] * 3 and len(set(f.ids())) == 1 and f.ids()[0][0] == 1
    assert f.mixed_ticks() == 0  # never a mix, not even for one tick
    assert all(rec.said(s, "configuration v1 #") for s in (1, 2, 3))
    assert {s for _, s, cmd in rec.commands if cmd == agreement.CMD_PROPOSE} == {1}
    f.run(41.0)  # t = 75 s
    np.testing.assert_allclose(distances(f.states), SIDE_2, atol=0.05)


def test_the_fleet_wide_form_is_coordinated_by_the_leader():
    f = fleet()
    rec = Recorder(f)
    f.run(3.0)
    f.gcs_send(param_set(0, "CONS_GAIN", 0.8, compid=0))
    f.run(3.5)
    assert [f.param(s, "CONS_GAIN") for s in (1, 2, 3)] == [pytest.approx(0.8)] * 3
    assert {s for _, s, cmd in rec.commands if cmd == agreement.CMD_PROPOSE} == {1}
    echoes = {s for _, s, name, v in rec.values if name == "CONS_GAIN" and v == pytest.approx(0.8)}
    assert echoes == {1, 2, 3}  # every vehicle says it flies the new value
    f.gcs_send(param_set(0, "CONS_GAIN", 0.8, compid=0))  # a ground station's retry: an echo from each
    n = len(rec.values)
    f.run(0.1)
    assert {s for _, s, name, v in rec.values[n:] if name == "CONS_GAIN"} == {1, 2, 3}
    assert sum(1 for _, s, cmd in rec.commands if cmd == agreement.CMD_PROPOSE) >= 1
    assert f.comps[0].agreement.version == 1  # the retry proposed nothing


def test_a_value_the_coordinator_refuses_changes_nobody():
    f = fleet()
    rec = Recorder(f)
    f.run(3.0)
    f.gcs_send(param_set(2, "FORM_RADIUS", 0.1))  # slots 0.17 m apart: under formation.min_separation
    f.run(1.0)
    assert rec.said(2, "FORM_RADIUS refused") and "min_separation" in rec.said(2, "FORM_RADIUS refused")[0]
    assert [v for _, s, name, v in rec.values if s == 2] == [1.0]
    assert not rec.commands and f.radii() == [1.0] * 3


def test_a_vehicle_that_does_not_acknowledge_aborts_the_change():
    f = fleet()
    rec = Recorder(f)
    f.run(3.0)
    f.drop = lambda s, d, m: s == 2 and m.get_type() == "COMMAND_ACK"  # vehicle 3 heard, never answering
    f.record_from = f.t
    f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
    f.run(3.0)
    text = rec.said(1, "FORM_RADIUS refused")
    assert text and f"vehicle(s) 3 {fleetconfig.NO_ANSWER} within 2 s" in text[0], rec.texts
    assert [v for _, s, name, v in rec.values if s == 1 and name == "FORM_RADIUS"] == [1.0]
    assert f.radii() == [1.0] * 3 and len(set(f.ids())) == 1 and f.ids()[0][0] == 0
    assert {cmd for _, s, cmd in rec.commands} == {agreement.CMD_PROPOSE, agreement.CMD_ABORT}
    f.drop = None  # the ground station tries again: now it goes through
    f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
    f.run(3.0)
    assert f.radii() == [2.0] * 3 and f.mixed_ticks() == 0


def test_a_vehicle_bound_to_another_change_refuses_and_the_change_is_aborted():
    f = fleet()
    rec = Recorder(f)
    f.run(3.0)
    other = agreement.Change(params.find("CONS_GAIN"), 0.9, 1, 12345, 2)
    f.comps[2].agreement.pending = agreement.Pending(other, f.t)  # as if vehicle 2 had proposed first
    f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
    f.run(1.0)
    assert rec.said(3, "from vehicle 1 refused: bound to v1 #00003039 from vehicle 2")
    assert rec.said(1, "not made: refused by vehicle 3")
    assert f.radii() == [1.0] * 3


def test_a_change_needs_a_majority_of_the_fleet():
    f = fleet()
    rec = Recorder(f)
    f.cut = [(2, 0.0, 60.0), (3, 0.0, 60.0)]  # vehicle 1 alone in range
    f.run(3.0)
    f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
    f.run(1.0)
    assert rec.said(1, "needs a majority of the 3 vehicles and vehicle 1 hears 0 other(s)")
    assert f.radii() == [1.0] * 3


def _commits_to(f: RadioFleet, node: int, lose_first: int, also=None) -> list[float]:
    """f.drop: the first ``lose_first`` COMMITs to radio node ``node`` are lost (and what
    ``also`` drops); the times of every COMMIT to that node are returned, as they come."""
    seen: list[float] = []

    def drop(s, d, m) -> bool:
        if d == node and m.get_type() == "COMMAND_LONG" and m.command == agreement.CMD_COMMIT:
            seen.append(f.t)
            return len(seen) <= lose_first
        return also is not None and also(s, d, m)

    f.drop = drop
    return seen


def test_a_vehicle_not_heard_at_the_proposal_that_acknowledged_is_told_of_the_commit():
    """Vehicle 1 does not hear vehicle 2 when it proposes (2 is not required), 2 hears the
    PROPOSE and acknowledges it (bound), and loses the first COMMIT. Vehicle 3 answers the
    COMMIT at once; the COMMIT goes on until vehicle 2 answered too, so 2 flies the change
    from the tick the others do (seed 63 of the 100 console changes, without the loss)."""
    f = fleet()
    rec = Recorder(f)
    f.run(8.0)
    deaf = lambda s, d, m: s == 1 and d == 0 and m.get_type() != "COMMAND_ACK"  # noqa: E731 (1 hears no state of 2)
    f.drop = deaf
    f.run(1.5)
    assert not f.comps[0].neighbours.fresh(2, f.comps[0].clock_s)
    commits = _commits_to(f, 1, lose_first=1, also=deaf)
    f.record_from = f.t
    f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
    f.run(0.2)
    c = f.comps[0].agreement.coord
    assert c is not None and c.state == "committing" and c.required == {3} and 2 in c.acked
    f.run(3.0)
    assert len(commits) >= 2 and 2 in c.commit_acked
    assert f.radii() == [2.0] * 3 and len(set(f.ids())) == 1 and f.mixed_ticks() == 0
    assert all(rec.said(s, "FORM_RADIUS=2 from vehicle 1") for s in (2, 3))


def test_a_participant_that_hears_no_commit_applies_the_change_when_it_hears_it_flown():
    """Every COMMIT to vehicle 3 is lost, nothing else: it is bound to the change it
    acknowledged, and applies it as soon as it hears the id of a vehicle flying it (within two
    broadcast periods of the commit time, when 1 and 2 announce their new id), not LOCK_S later."""
    f = fleet()
    rec = Recorder(f)
    f.run(8.0)
    commits = _commits_to(f, 2, lose_first=10 ** 6)
    f.record_from = f.t
    f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
    f.run(4.0)
    assert commits and f.radii() == [2.0] * 3 and len(set(f.ids())) == 1
    said = rec.said(3, "committed without vehicle 3 (vehicle ")
    assert said and said[0].endswith("flies it)"), rec.texts
    # from the commit until 3 hears an id of the others: they announce it with their next state
    # bursts (CFG_VER, then CFG_ID one broadcast period later), not LOCK_S later
    assert 1 <= f.mixed_ticks() <= 20


def test_a_vehicle_on_another_configuration_answers_the_commit_and_stops_it():
    """Vehicle 3 cannot fly the fleet's configuration (another min_separation): it answers the
    COMMIT of a change it cannot apply with DENIED, so the COMMIT is not repeated for it."""
    f = fleet(setups={3: Setup.load("paper-cyclic", ["formation.min_separation=0.25"])})
    rec = Recorder(f)
    f.run(8.0)
    acks = []

    def heard_by_1(s, d, m) -> bool:  # the answers vehicle 1 gets; nothing is lost
        if d == 0 and m.get_type() == "COMMAND_ACK":
            acks.append((s, m.command, m.result))
        return False

    f.drop = heard_by_1
    f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
    f.run(3.0)
    assert f.radii() == [2.0, 2.0, 1.0]
    assert (2, agreement.CMD_COMMIT, mav.MAV_RESULT_DENIED) in acks
    assert sum(1 for _, s, cmd in rec.commands if cmd == agreement.CMD_COMMIT) == 1
    assert f.comps[0].agreement.coord is None


# ------------------------------------------------------------------ out of range, restarts

def test_a_vehicle_out_of_range_at_the_commit_applies_the_change_when_heard_again():
    """Vehicle 3 acknowledged, then left radio range before any COMMIT reached it: 1 and 2
    commit; when it is heard again the fleet's id is the change it acknowledged: it applies it."""
    f = fleet()
    rec = Recorder(f)
    f.run(8.0)
    f.record_from = f.t
    f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
    f.drop = lambda s, d, m: d == 2 and m.get_type() == "COMMAND_LONG" and m.command == agreement.CMD_COMMIT
    f.run(0.1)
    assert f.comps[2].agreement.pending is not None  # acknowledged
    f.cut = [(3, f.t, f.t + 6.0)]
    f.run(6.0)
    assert f.radii() == [2.0, 2.0, 1.0]  # 1 and 2 committed without it
    f.drop = None
    f.run(3.0)
    assert f.radii() == [2.0] * 3 and len(set(f.ids())) == 1
    assert rec.said(3, "committed without vehicle 3")
    # vehicle 1 may have seen 3's old id before 3 heard the fleet's: then it said so, and then that they agree
    assert len(rec.said(1, "configuration mismatch: vehicle 3 flies v0 #")) == len(rec.said(1, "agreed: vehicle 3"))
    mixed_s = f.mixed_ticks() * 0.01
    assert mixed_s < 6.0 + 1.5, mixed_s  # out of range, then at most one report period and a tick


def test_a_vehicle_out_of_range_for_the_whole_change_reads_the_fleets_configuration():
    f = fleet()
    rec = Recorder(f)
    f.run(6.0)
    f.cut = [(3, 6.0, 14.0)]
    f.run(2.0)
    f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
    f.run(6.0)
    assert f.radii() == [2.0, 2.0, 1.0]
    f.run(3.0)
    assert f.radii() == [2.0] * 3 and len(set(f.ids())) == 1
    assert rec.said(3, "applied: adopted from vehicle 1")
    assert rec.said(3, "vehicle(s) 1, 2 fly v1 #") and rec.said(3, "vehicle 3 v0 #")


def test_a_companion_restarted_with_other_settings_adopts_the_fleets():
    """`companion --set formation.radius=3` rejoining a fleet at radius 2: the others leave it
    out of the consensus (saying so), it holds, reads their parameters, flies radius 2."""
    f = fleet(STILL)
    rec = Recorder(f)
    con = f.attach_console()
    console_ingest = f.on_gcs
    f.on_gcs = lambda t, m: (rec.on(t, m), console_ingest(t, m))
    f.run(6.0)
    f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
    f.run(24.0)
    assert f.radii() == [2.0] * 3
    fleet_id = f.ids()[0]
    restart = f.t
    c3 = f.replace(3, Setup.load("paper-cyclic", [STILL, "formation.radius=3"]))
    assert c3.agreement.id_text == "v0 #" + fleetconfig.hash_text(c3.agreement.digest)
    saw_odd = []
    for _ in range(300):
        f.tick()
        saw_odd.append(con.model.vehicles[3].odd)
        if f.comps[2].agreement.digest == fleet_id[1] and f.t - restart > 1.0:
            break
    took = f.t - restart
    f.run(0.05)  # what it said on the way
    assert f.ids() == [fleet_id] * 3 and f.radii() == [2.0] * 3 and took < 3.0, took
    mine, theirs = fleetconfig.id_text(0, fleetconfig.config_hash(
        Setup.load("paper-cyclic", [STILL, "formation.radius=3"]).scenario)), fleetconfig.id_text(*fleet_id)
    for s in (1, 2):  # both ids and both sysids in the text
        assert rec.said(s, f"configuration mismatch: vehicle 3 flies {mine}, vehicle {s} {theirs}: 3 out of the "
                           f"consensus")
    assert rec.said(3, f"vehicle(s) 1, 2 fly {theirs}, vehicle 3 {mine}: adopting theirs")
    assert rec.said(3, "adopted from vehicle 1")
    f.run(3.0)
    assert not con.model.vehicles[3].odd and not con.model.config_split
    f.run(45.0)  # t = 78 s: vehicle 3 back in its slot
    np.testing.assert_allclose(distances(f.states), SIDE_2, atol=0.05)


def test_the_console_marks_a_vehicle_that_stays_odd():
    """A vehicle from another scenario file (another min_separation: no parameter carries it)
    cannot adopt the fleet's configuration: it holds, says why, and the console marks it."""
    f = fleet(setups={3: Setup.load("paper-cyclic", ["formation.min_separation=0.25"])})
    rec = Recorder(f)
    con = f.attach_console()
    console_ingest = f.on_gcs
    f.on_gcs = lambda t, m: (rec.on(t, m), console_ingest(t, m))
    f.run(8.0)
    assert rec.said(3, "cannot adopt v0 #") and rec.said(3, "no parameter carries")
    assert f.comps[2].hold_reason == "hears no one" and f.comps[0].row == [1] and f.comps[1].row == [0]
    assert con.model.vehicles[3].odd and not con.model.vehicles[1].odd and not con.model.vehicles[2].odd
    assert any(e.kind == "config" and e.text.startswith("fleet configuration split: 1, 2 v0 #") for e in
               con.model.events)


def test_with_no_majority_every_vehicle_holds_until_the_operator_sets_the_parameter():
    f = fleet(setups={2: Setup.load("paper-cyclic", ["formation.radius=2"]),
                      3: Setup.load("paper-cyclic", ["formation.radius=3"])})
    rec = Recorder(f)
    f.run(10.0)
    assert [c.agreement.verdict for c in f.comps] == ["split"] * 3
    assert [c.hold_reason for c in f.comps] == ["hears no one"] * 3
    assert all(rec.said(s, "no majority of the 3 vehicles") for s in (1, 2, 3))
    held = f.states[:, :2].copy()
    f.run(2.0)
    assert np.abs(f.states[:, :2] - held).max() < 0.05  # holding
    f.record_from = f.t
    f.gcs_send(param_set(2, "FORM_RADIUS", 2.0))  # the operator resolves it
    f.run(4.0)
    assert f.radii() == [2.0] * 3 and len(set(f.ids())) == 1
    assert [c.agreement.verdict for c in f.comps] == ["agreed"] * 3
    assert [c.hold_reason for c in f.comps] == [None] * 3


# ------------------------------------------------------------------ lossy radio

def _console_change(seed: int):
    f = RadioFleet(Setup.load("paper-cyclic"), seed=seed, **BURSTY_30)
    con = f.attach_console()
    f.run(6.0)  # mid-flight: airborne, closing on the formation
    f.record_from = f.t
    plan = con.apply_formation(dataclasses.replace(con.current_settings(), radius_m=2.0))
    assert plan.ok, plan
    start = f.t
    f.run(40.0, until=lambda fl: con.fleet_set is None and not con.fleet_queue)
    done_s = f.t - start

    def radius_echoes():
        return sorted(r.status for k, r in con.model.params.items() if k[1] == "FORM_RADIUS")

    f.run(2.0)
    # a vehicle the console stopped asking ("no echo") is shown accepted once its id is heard
    f.run(5.0, until=lambda fl: radius_echoes() == ["accepted"] * 3)
    echoes = radius_echoes()
    return f, done_s, echoes


@pytest.mark.slow
@pytest.mark.parametrize("first_seed", [0, 25, 50, 75])  # 100 seeds in four parts (two test workers)
def test_100_console_changes_under_30_percent_bursty_loss_end_with_one_radius(first_seed):
    """The console's Apply (PARAM_SET to target 0, retried until every vehicle echoes it) of
    radius 2 at t = 6 s, 100 seeds of 30 % mean loss in bursts of 5 frames (Gilbert-Elliott
    per link, as sim_bridge/radio.py): every run ends with radius 2 on every vehicle, the same
    configuration id, not one tick of a mix, and every echo seen by the console."""
    outcomes, done, lost = [], [], []
    for seed in range(first_seed, first_seed + 25):
        f, done_s, echoes = _console_change(seed)
        outcomes.append((tuple(f.radii()), len(set(f.ids())), f.mixed_ticks(), tuple(echoes)))
        done.append(done_s)
        lost.append(f.lost / f.frames)
    assert 0.27 < float(np.mean(lost)) < 0.33  # the channel is what it says
    want = ((2.0, 2.0, 2.0), 1, 0, ("accepted",) * 3)
    assert [first_seed + k for k, o in enumerate(outcomes) if o != want] == [], [o for o in outcomes if o != want]
    assert float(np.median(done)) < 6.0 and max(done) < 40.0


@pytest.mark.slow
def test_changes_without_retries_commit_everywhere_or_nowhere_under_bursty_loss():
    """MAVProxy's `param set` (3 attempts, 1 s apart) to vehicle 1, 40 seeds of 30 % bursty
    loss: some changes are made, some not (the PARAM_SET or every answer lost); each run ends
    with one radius on every vehicle."""
    ends = []
    for seed in range(40):
        f = RadioFleet(Setup.load("paper-cyclic"), seed=1000 + seed, **BURSTY_30)
        rec = Recorder(f)
        f.run(6.0)
        f.record_from = f.t
        for _ in range(3):
            if any(s == 1 and v == 2.0 for _, s, name, v in rec.values):
                break
            f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
            f.run(1.0)
        f.run(6.0)
        assert len(set(f.radii())) == 1 and len(set(f.ids())) == 1 and f.mixed_ticks() == 0, (seed, f.radii())
        ends.append(f.radii()[0])
    assert ends.count(2.0) >= 30  # most go through
