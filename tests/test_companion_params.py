"""The parameter table: names, ranges, scenario keys, refusals, and docs/parameters.md."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from companion import params
from companion.config import Setup
from companion.model import Port
from companion.vehicle import Companion
from flightcore.errors import FormationError
from mavio.codec import FrameCodec
from mavio.link import mavlink2 as mav

DOCS = Path(__file__).resolve().parents[1] / "docs" / "parameters.md"


@pytest.fixture(scope="module")
def setup():
    return Setup.load("paper-cyclic")


def test_names_are_unique_mavlink_ids():
    names = [p.name for p in params.PARAMS]
    assert len(set(names)) == len(names)
    assert all(len(n) <= 16 and re.fullmatch(r"[A-Z0-9_]+", n) for n in names)


@pytest.mark.parametrize("index", range(params.count()), ids=[p.name for p in params.PARAMS])
def test_setting_the_current_value_is_accepted_and_reads_back(setup, index):
    v = params.value(setup, index)
    new = params.apply(setup, index, v)
    assert params.value(new, index) == pytest.approx(v, rel=1e-7)
    assert new.mission.n == setup.mission.n


@pytest.mark.parametrize("name, value, expect", [
    ("FORM_RADIUS", 1.5, lambda s: s.scenario.formation.radius == 1.5),
    ("FORM_ALT", 2.0, lambda s: s.mission.ref_z[0] == 2.0),
    ("TOPO_KIND", 0.0, lambda s: s.mission.graph.kind == "chain"),
    ("TOPO_NORM", 1.0, lambda s: s.scenario.law.normalise_consensus is True),
    ("SAT_LAT_M3", 0.3, lambda s: s.scenario.law.lateral.as_tuple() == (0.5, 0.5, 0.3, 0.5)),
    ("BCAST_RATE", 5.0, lambda s: s.config.broadcast_rate_hz == 5.0),
    ("LEADER_SYSID", 2.0, lambda s: s.mission.leader == 1),
    ("CM_K", 1.2000000476837158, lambda s: s.scenario.law.cm_gain_k == 1.2),  # float32 1.2 -> 1.2
])
def test_a_set_reaches_the_scenario(setup, name, value, expect):
    assert expect(params.apply(setup, params.find(name), value))


@pytest.mark.parametrize("name, value, error", [
    ("FORM_RADIUS", -1.0, "out of range"),
    ("FORM_RADIUS", math.inf, "not a finite number"),
    ("FORM_RADIUS", 0.1, "min_separation"),  # slots 0.17 m apart
    ("FORM_SHAPE", 6.0, "formation.slots"),  # custom needs slots
    ("FORM_SHAPE", 2.5, "whole number"),
    ("TOPO_KIND", 9.0, "out of range"),
    ("LEADER_SYSID", 4.0, "vehicles.leader"),
    ("NBR_TIMEOUT", 0.0, "out of range"),
    ("CONS_GAIN", 2.0, "unstable"),  # cyclic of 3 with gain 2 leaves the Hurwitz region
])
def test_bad_values_are_refused_with_a_reason(setup, name, value, error):
    with pytest.raises((params.ParamRefused, FormationError), match=error):
        params.apply(setup, params.find(name), value)


def _set(c, name, value, target=1, param_type=mav.MAV_PARAM_TYPE_REAL32):
    return c.receive(Port.RADIO, FrameCodec(255, 190).relay(
        mav.MAVLink_param_set_message(target, 191, name.encode(), value, param_type)))


@pytest.mark.parametrize("param_type", [0, mav.MAV_PARAM_TYPE_UINT8, mav.MAV_PARAM_TYPE_INT32, 200])
def test_a_param_set_of_another_type_than_real32_is_refused_naming_it(param_type):
    """Every parameter is a REAL32 (as its PARAM_VALUEs say): a PARAM_SET of another type
    changes nothing and is answered with the unchanged value and a STATUSTEXT naming the type."""
    c = Companion(1, Setup.load("paper-cyclic"))
    out = _set(c, "BCAST_RATE", 5.0, param_type=param_type)
    assert [o.msg.param_value for o in out if o.msg.get_type() == "PARAM_VALUE"] == [c.config.broadcast_rate_hz]
    assert c.config.broadcast_rate_hz != 5.0 and c.counters.params_refused == 1
    text = "".join(o.msg.text for o in out if o.msg.get_type() == "STATUSTEXT" and o.port == Port.RADIO)
    assert text == f"BCAST_RATE refused: param_type {param_type} is not REAL32", text


def test_param_set_of_a_one_vehicle_fleet_rebuilds_the_mission():
    c = Companion(1, Setup.load("paper-cyclic", ["vehicles.count=1", "formation.shape='polygon'"]))
    old_slots, old_id = c.mission.slots.copy(), c.agreement.digest
    out = _set(c, "FORM_RADIUS", 2.0)
    pv = [o.msg for o in out if o.msg.get_type() == "PARAM_VALUE" and o.port == Port.RADIO]
    assert pv[0].param_value == 2.0 and pv[0].param_index == params.find("FORM_RADIUS")
    np.testing.assert_allclose(c.mission.slots, 2.0 * old_slots, atol=1e-12)
    assert c.agreement.version == 1 and c.agreement.digest != old_id  # a new configuration
    out = _set(c, "FORM_RADIUS", -3.0)
    assert [o.msg.param_value for o in out if o.msg.get_type() == "PARAM_VALUE"] == [2.0]
    warn = [o.msg for o in out if o.msg.get_type() == "STATUSTEXT" and o.port == Port.RADIO]
    assert warn and warn[0].severity == mav.MAV_SEVERITY_WARNING and "FORM_RADIUS" in warn[0].text
    assert c.counters.params_refused == 1 and c.agreement.version == 1
    out = _set(c, "NO_SUCH", 1.0)
    assert [o.msg.get_type() for o in out if o.port == Port.RADIO] == ["STATUSTEXT"]
    assert _set(c, "FORM_RADIUS", 1.0, target=2) == []  # for vehicle 2


def test_a_vehicle_alone_refuses_a_fleet_wide_set_and_applies_a_local_one():
    """A fleet-wide parameter changes for the whole fleet or not at all: a vehicle of 3 that
    hears no other cannot get the majority a change needs (companion/agreement.py)."""
    c = Companion(1, Setup.load("paper-cyclic"))
    out = _set(c, "FORM_RADIUS", 2.0)
    assert [o.msg.param_value for o in out if o.msg.get_type() == "PARAM_VALUE"] == [1.0]
    text = "".join(o.msg.text for o in out if o.msg.get_type() == "STATUSTEXT" and o.port == Port.RADIO)
    assert text.startswith("FORM_RADIUS refused: a fleet-wide change needs a majority of the 3 vehicles"), text
    assert c.setup.scenario.formation.radius == 1.0 and c.agreement.version == 0
    out = _set(c, "BCAST_RATE", 5.0)  # per vehicle: at once
    assert [o.msg.param_value for o in out if o.msg.get_type() == "PARAM_VALUE"] == [5.0]
    assert c.config.broadcast_rate_hz == 5.0 and c.agreement.version == 0
    assert not any(o.msg.get_type() == "COMMAND_LONG" for o in out)


def test_docs_list_every_parameter_with_its_range():
    text = DOCS.read_text()
    rows = {m.group(1): m.group(0) for m in re.finditer(r"^\| `([A-Z0-9_]+)` \|.*$", text, re.M)}
    assert sorted(rows) == sorted(p.name for p in params.PARAMS)
    for p in params.PARAMS:
        assert f"`{p.key}`" in rows[p.name], p.name
        assert rows[p.name].endswith(" yes |" if p.fleet else " no |"), p.name  # the "fleet" column
