"""Local NED positions to and from geodetic coordinates (WGS-84), around a fleet origin.

The flight core, the bridge and the companions keep positions in a local frame (NED on
MAVLink, the paper's z-up frame inside the law); that stays the truth. Only what a ground
station's map needs is converted here: GLOBAL_POSITION_INT, GPS_GLOBAL_ORIGIN and
HOME_POSITION. The conversion is pymap3d's (``ned2geodetic`` / ``geodetic2ned``, exact on
the WGS-84 ellipsoid through ECEF), not ours.
"""

from __future__ import annotations

from dataclasses import dataclass

import pymap3d


@dataclass(frozen=True)
class Origin:
    """Geodetic position of the local frame's origin: degrees, metres above the ellipsoid."""

    lat_deg: float
    lon_deg: float
    alt_m: float


def ned_to_geodetic(north_m: float, east_m: float, down_m: float, origin: Origin) -> tuple[float, float, float]:
    """(latitude deg, longitude deg, altitude m) of a point ``north_m, east_m, down_m`` from ``origin``."""
    lat, lon, alt = pymap3d.ned2geodetic(north_m, east_m, down_m, origin.lat_deg, origin.lon_deg, origin.alt_m)
    return float(lat), float(lon), float(alt)


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float, origin: Origin) -> tuple[float, float, float]:
    """(north, east, down) m of a geodetic point from ``origin``."""
    n, e, d = pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, origin.lat_deg, origin.lon_deg, origin.alt_m)
    return float(n), float(e), float(d)
