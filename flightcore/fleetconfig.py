"""The fleet-wide part of a scenario: what every vehicle's law must share, and its id.

The formation (shape, sizes, slots, altitude, separation), the topology, every gain and
saturation level of the law, the collision avoidance (``[safety]``), the geofence
(``[geofence]``), the fleet size and the
leader: a vehicle flying other values of any of these flies another formation than its
neighbours. The geodetic ``[origin]`` is
not part of it: it only places the local frame on a map, and a float32 parameter cannot
carry it exactly enough for a hash. :func:`fleet_values` is that
part of a typed :class:`~flightcore.scenario.Scenario` as plain JSON values, and
:func:`config_hash` its SHA-256 truncated to a signed int32, the hash the companions
broadcast as NAMED_VALUE_INT ``CFG_ID`` (docs/protocol.md, Fleet configuration). Numbers
are compared as floats (``radius = 2`` and ``radius = 2.0`` are one configuration); keys
the scenario leaves out count with their defaults. Pure: no I/O.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math

#: scenario sections (whole) and [vehicles] keys that make up the fleet configuration
FLEET_SECTIONS = ("formation", "topology", "law", "safety", "geofence")
FLEET_VEHICLE_KEYS = ("count", "leader")

#: words a companion puts in the STATUSTEXT of a fleet-wide change it aborted because a
#: vehicle did not answer (a ground station may send the PARAM_SET again)
NO_ANSWER = "did not acknowledge"
#: ... and because another change is still under way (committing, or bound): send it again
BUSY = "in progress, try again"


def _canon(v):
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _canon(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, dict):
        return {str(k): _canon(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_canon(x) for x in v]
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, (int, float)):
        f = float(v)
        return f if math.isfinite(f) else repr(f)
    return repr(v)


def fleet_values(scenario) -> dict:
    """The fleet-wide values of ``scenario`` (a typed Scenario) as JSON-able data."""
    from .scenario import effective_law  # the law as flown: derived defaults count by value

    out = {name: _canon(getattr(scenario, name)) for name in FLEET_SECTIONS}
    out["law"] = _canon(effective_law(scenario))
    out["vehicles"] = {k: _canon(getattr(scenario.vehicles, k)) for k in FLEET_VEHICLE_KEYS}
    return out


def config_hash(scenario) -> int:
    """SHA-256 of :func:`fleet_values` (canonical JSON), first 4 bytes as a signed int32."""
    text = json.dumps(fleet_values(scenario), sort_keys=True, separators=(",", ":"))
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "big", signed=True)


def hash_text(h: int) -> str:
    """The hash as 8 hex digits (its unsigned 32-bit value)."""
    return f"{h & 0xFFFFFFFF:08x}"


def id_text(version: int, h: int) -> str:
    """A configuration id as the texts print it: ``v3 #1a2b3c4d``."""
    return f"v{version} #{hash_text(h)}"


def split_hash(h: int) -> tuple[float, float]:
    """The hash as two 16-bit halves, each exact in a float32 (COMMAND_LONG params)."""
    u = h & 0xFFFFFFFF
    return float(u >> 16), float(u & 0xFFFF)


def join_hash(hi: float, lo: float) -> int | None:
    """The signed int32 of :func:`split_hash`'s halves (None if they are not 16-bit integers)."""
    if not (math.isfinite(hi) and math.isfinite(lo)) or hi != int(hi) or lo != int(lo):
        return None
    hi_i, lo_i = int(hi), int(lo)
    if not (0 <= hi_i <= 0xFFFF and 0 <= lo_i <= 0xFFFF):
        return None
    u = (hi_i << 16) | lo_i
    return u - (1 << 32) if u >= 1 << 31 else u
