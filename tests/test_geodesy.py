"""Geodetic positions for ground-station maps: the conversion against known points, and
each vehicle's GLOBAL_POSITION_INT / GPS_GLOBAL_ORIGIN / HOME_POSITION through the origin."""

from __future__ import annotations

import pytest

from companion.model import Port
from flightcore import geodesy, scenario
from flightcore.errors import ConfigError
from mavio.link import mavlink2 as mav

from test_companion_vehicle import Bench, _state

EQUATOR = geodesy.Origin(0.0, 0.0, 0.0)


def test_known_points_on_the_wgs84_ellipsoid():
    # one degree of latitude at the equator is the meridian radius a (1 - e^2) * pi / 180 = 110574.3 m
    lat, lon, alt = geodesy.ned_to_geodetic(1000.0, 0.0, 0.0, EQUATOR)
    assert lat == pytest.approx(1000.0 / 110574.27, rel=1e-5) and abs(lon) < 1e-12
    assert alt == pytest.approx(1000.0 ** 2 / (2 * 6_335_439.0), rel=0.02)  # the tangent plane rises
    # one degree of longitude at the equator is a * pi / 180 = 111319.49 m
    lat, lon, alt = geodesy.ned_to_geodetic(0.0, 1000.0, 0.0, EQUATOR)
    assert lon == pytest.approx(1000.0 / 111319.49, rel=1e-6) and abs(lat) < 1e-12
    # 100 m straight up is 100 m of altitude anywhere
    o = geodesy.Origin(-35.363261, 149.165230, 584.0)
    lat, lon, alt = geodesy.ned_to_geodetic(0.0, 0.0, -100.0, o)
    assert (lat, lon) == pytest.approx((o.lat_deg, o.lon_deg), abs=1e-12) and alt == pytest.approx(684.0, abs=1e-6)


@pytest.mark.parametrize("ned", [(3.0, 2.0, -1.0), (-250.0, 800.0, -30.0), (1e4, -1e4, 5.0)])
def test_round_trip(ned):
    o = geodesy.Origin(48.8584, 2.2945, 35.0)
    assert geodesy.geodetic_to_ned(*geodesy.ned_to_geodetic(*ned, o), o) == pytest.approx(ned, abs=1e-6)


def test_vehicles_report_where_they_fly_through_the_origin():
    b = Bench(sysid=2, overrides=["origin.lat_deg=51.5", "origin.lon_deg=-0.12", "origin.alt_m=20"])
    o = geodesy.Origin(51.5, -0.12, 20.0)
    own = _state(12.3456, -7.891, 1.5, yaw=0.4, vx=0.5)
    glob = []
    for k in range(120):  # 1.2 s: the 1 Hz GLOBAL_POSITION_INT comes in the vehicle's slot
        glob += [x.msg for x in b.state(own) if x.msg.get_type() == "GLOBAL_POSITION_INT" and x.port == Port.RADIO]
    assert glob
    g = glob[-1]
    n, e, d = geodesy.geodetic_to_ned(g.lat / 1e7, g.lon / 1e7, g.alt / 1000.0, o)
    s = b.c.state
    assert abs(n - s[0]) < 0.01 and abs(e - s[1]) < 0.01 and abs(-d - s[2]) < 0.002
    assert g.relative_alt == round(s[2] * 1000) and g.hdg == round(0.4 * 18000 / 3.141592653589793)
    req = mav.MAVLink_command_long_message(2, 191, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                           mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0)
    origin, = [x.msg for x in b.ground(req, Port.GCS) if x.msg.get_type() == "GPS_GLOBAL_ORIGIN"]
    assert (origin.latitude, origin.longitude, origin.altitude) == (515000000, -1200000, 20000)
    req.param1 = mav.MAVLINK_MSG_ID_HOME_POSITION
    home, = [x.msg for x in b.ground(req, Port.GCS) if x.msg.get_type() == "HOME_POSITION"]
    start = b.c.mission.initial_states[1]
    assert (home.x, home.y, home.z) == pytest.approx((start[0], start[1], -start[2]), abs=1e-6)


def test_an_origin_off_the_earth_is_refused():
    with pytest.raises(ConfigError, match="origin.lat_deg=95"):
        scenario.load("paper-cyclic", ["origin.lat_deg=95"])
