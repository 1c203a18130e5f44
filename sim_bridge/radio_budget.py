"""Channel budget of the emulated 802.15.4 radio: what a message set costs in channel time.

Pure arithmetic over :class:`~sim_bridge.radio.RadioConfig` (no medium, no clock):
MAVLink 2 frame sizes, the channel time of one frame with its CSMA access and interframe
space, the fraction of the channel N nodes use, and the table of docs/radio.md (print it
with ``python -m sim_bridge.radio_budget``). It builds on :mod:`sim_bridge.radio`'s public
names only; the medium does not import it.
"""

from __future__ import annotations

import math
import numbers
from typing import Mapping, Sequence

from .radio import RadioConfig, RadioError, airtime_s, check_size, fragment_sizes, ifs_s

MAVLINK2_HEADER_BYTES = 10
MAVLINK2_CRC_BYTES = 2
MAVLINK2_SIGNATURE_BYTES = 13
# Full (untruncated) MAVLink 2 payload lengths, bytes; tests check them against pymavlink.
MAVLINK2_PAYLOAD_BYTES = {
    "HEARTBEAT": 9, "GLOBAL_POSITION_INT": 28, "LOCAL_POSITION_NED": 28, "ATTITUDE": 28,
    "HIL_STATE_QUATERNION": 64,
}


def mavlink2_frame_bytes(payload_bytes: int, signed: bool = False) -> int:
    """Bytes on the wire of a MAVLink 2 frame: header 10 + payload + CRC 2 (+ 13 signed)."""
    return (MAVLINK2_HEADER_BYTES + payload_bytes + MAVLINK2_CRC_BYTES
            + (MAVLINK2_SIGNATURE_BYTES if signed else 0))


def frame_channel_time_s(payload_bytes: int, config: RadioConfig,
                         include_access: bool = True) -> float:
    """Channel time one frame costs, s: airtime, plus (``include_access``) the mean first CSMA
    backoff (2^macMinBE - 1)/2 unit periods, CCA, turnaround and the interframe space."""
    t = airtime_s(payload_bytes, config)
    if include_access:
        sym = config.symbol_s
        mean_backoff = (2 ** config.mac_min_be - 1) / 2 * config.unit_backoff_period_symbols
        t += (mean_backoff + config.cca_duration_symbols + config.turnaround_time_symbols) * sym
        t += ifs_s(payload_bytes, config)
    return t


def channel_budget(message_sizes_bytes: Mapping[str, int], rates_hz: Mapping[str, float],
                   n_nodes: int, config: RadioConfig, include_access: bool = True) -> float:
    """Fraction of channel time used when each of ``n_nodes`` broadcasts every message
    ``name`` of ``message_sizes_bytes[name]`` bytes (as handed to the radio, e.g. a whole
    MAVLink frame) at ``rates_hz[name]``. Counts PHY+MAC overheads and fragmentation, and
    with ``include_access`` the mean CSMA backoff, CCA, turnaround and IFS of every frame.
    1.0 means the channel is saturated."""
    if set(message_sizes_bytes) != set(rates_hz):
        raise RadioError(f"message_sizes_bytes keys {sorted(message_sizes_bytes)} and rates_hz "
                         f"keys {sorted(rates_hz)} must name the same messages")
    if isinstance(n_nodes, bool) or not isinstance(n_nodes, numbers.Integral) or n_nodes < 0:
        raise RadioError(f"n_nodes={n_nodes!r} must be a non-negative integer")
    per_node = 0.0
    for name, size in message_sizes_bytes.items():
        rate = rates_hz[name]
        if not (isinstance(rate, numbers.Real) and math.isfinite(rate) and rate >= 0):
            raise RadioError(f"rates_hz[{name!r}]={rate!r} must be a non-negative finite number")
        check_size(size, f"message_sizes_bytes[{name!r}]")
        if not config.fragment and size > config.max_payload_bytes:
            raise RadioError(f"message {name!r} of {size} bytes needs fragmentation but "
                             f"radio.fragment is false")
        per_node += rate * sum(frame_channel_time_s(s, config, include_access)
                               for s in fragment_sizes(size, config))
    return n_nodes * per_node


def max_nodes_at_rate(message_sizes_bytes: Mapping[str, int], rates_hz: Mapping[str, float],
                      config: RadioConfig, budget: float = 1.0, include_access: bool = True) -> int:
    """Largest number of nodes whose :func:`channel_budget` stays within ``budget``."""
    per_node = channel_budget(message_sizes_bytes, rates_hz, 1, config, include_access)
    if per_node <= 0:
        raise RadioError("every rate in rates_hz is zero; any number of nodes fits")
    return int(math.floor(budget / per_node + 1e-9))


# ---------------------------------------------------------------- budget table (docs/radio.md)

def _formation_set(rate_hz: float, signed: bool) -> tuple[dict, dict]:
    names = ("LOCAL_POSITION_NED", "ATTITUDE", "HEARTBEAT")
    sizes = {k: mavlink2_frame_bytes(MAVLINK2_PAYLOAD_BYTES[k], signed) for k in names}
    return sizes, {"LOCAL_POSITION_NED": rate_hz, "ATTITUDE": rate_hz, "HEARTBEAT": 1.0}


def budget_table(rates_hz: Sequence[float] = (1, 2, 5, 10, 20, 25, 50),
                 config: RadioConfig | None = None, signed: bool = False) -> list[tuple]:
    """Rows (R Hz, per-node budget, max nodes, max nodes on airtime alone) for
    LOCAL_POSITION_NED + ATTITUDE at R plus HEARTBEAT at 1 Hz from every node."""
    config = config or RadioConfig()
    rows = []
    for r in rates_hz:
        sizes, rates = _formation_set(r, signed)
        rows.append((r, channel_budget(sizes, rates, 1, config),
                     max_nodes_at_rate(sizes, rates, config),
                     max_nodes_at_rate(sizes, rates, config, include_access=False)))
    return rows


def max_rate_hz(n_nodes: int, config: RadioConfig | None = None, signed: bool = False) -> float:
    """Largest R (Hz) at which ``n_nodes`` fit the channel with that message set (budget 1)."""
    config = config or RadioConfig()
    fixed = channel_budget(*_formation_set(0.0, signed), n_nodes, config)
    per_hz = channel_budget(*_formation_set(1.0, signed), n_nodes, config) - fixed
    return max(0.0, (1.0 - fixed) / per_hz)


if __name__ == "__main__":
    for signed in (False, True):
        print(f"\nLOCAL_POSITION_NED + ATTITUDE at R, HEARTBEAT at 1 Hz, signed={signed}\n")
        print("| R (Hz) | channel_budget per node | max nodes | max nodes, airtime only |")
        print("|---:|---:|---:|---:|")
        for r, b, n_acc, n_air in budget_table(signed=signed):
            print(f"| {r:g} | {b:.4f} | {n_acc} | {n_air} |")
    print("\n| nodes | max R (Hz), unsigned | max R (Hz), signed |\n|---:|---:|---:|")
    for n in (2, 3, 4, 6, 8, 10, 12, 16, 20):
        print(f"| {n} | {max_rate_hz(n):.1f} | {max_rate_hz(n, signed=True):.1f} |")
