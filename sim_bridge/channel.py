"""The batch engine's channel model: how likely a companion's frame gets on the air.

The SITL hosts the event-driven 802.15.4 medium (:mod:`sim_bridge.radio`): every frame
runs CSMA-CA, and a frame whose sender finds the channel busy five times in a row is
dropped (channel-access failure). Emulating that per frame is too slow for thousands of
vehicles, so the batch engine draws each frame's access from a curve measured on that
medium (:func:`calibrate`, ``benchmarks/calibrate_channel.py``; docs/radio.md, Batch):

* **staggered broadcasts** (``companion.broadcast_slots``, the default): the access
  probability is a function of the offered load of the sender's contention domain, the
  channel budget of the nodes in it (:func:`sim_bridge.radio_budget.channel_budget`,
  the companion's message set, signed MAVLink 2). Beyond the last measured load it falls
  as ``load^-ALPHA`` (a saturated channel's throughput is capped);
* **synchronised broadcasts** (slots off: SITL companions share one clock and all send at
  once) it is a function of the number of nodes that contend at the same instant.

A sender's contention domain is every node when ``radio.range_m`` is unset (one channel)
and, with a range, the nodes within ``range_m`` of it (spatial reuse: nodes out of range
neither hear nor block each other; the SITL medium senses every node whatever the range,
so the two agree only while the fleet fits inside the range). Domains are counted with a
k-d tree (scipy.spatial) and updated once per chunk of the batch run.

The CSMA timing settings the curves were measured with are fixed; a scenario that changes
them is refused by the batch engine (:data:`UNMODELLED`).
"""

from __future__ import annotations


import numpy as np

from flightcore.companion_settings import CONFIG_REPORT_HZ

from .radio import RadioConfig
from .radio_budget import channel_budget, mavlink2_frame_bytes

# payload bytes of the companion's radio messages (MAVLink 2, pymavlink 2.4.50)
PAYLOAD_BYTES = {"LOCAL_POSITION_NED": 28, "ATTITUDE": 28, "HEARTBEAT": 9,
                 "POSITION_TARGET_LOCAL_NED": 51, "NAMED_VALUE_INT": 18, "GLOBAL_POSITION_INT": 28,
                 "SYS_STATUS": 31}  # SYS_STATUS without its (zero, truncated) extension fields
HEALTH_MESSAGES = 3  # NAMED_VALUE_INT SIG_DROP, BAD_FRM, VAL_DROP per health period
CONFIG_MESSAGES = 2  # NAMED_VALUE_INT CFG_VER, CFG_ID per configuration report (companion/agreement.py)

# Radio settings the curves below were measured with: the batch engine refuses others.
UNMODELLED = ("collisions", "mac_min_be", "mac_max_be", "mac_max_csma_backoffs",
              "unit_backoff_period_symbols", "cca_duration_symbols", "turnaround_time_symbols",
              "tx_queue_limit_frames")

# Channel-access probability against offered load, staggered broadcasts: (load, p).
# Measured by calibrate(slots=True) over 2-30 nodes at 5, 10 and 20 Hz, 20 s, signed.
STAGGERED = np.array([
    (0.00, 1.000), (0.40, 0.999), (0.64, 0.993), (0.77, 0.985), (0.96, 0.950),
    (1.07, 0.927), (1.16, 0.916), (1.28, 0.865), (1.55, 0.800), (1.93, 0.690),
    (2.14, 0.636), (2.32, 0.605), (2.90, 0.505), (3.20, 0.459), (3.87, 0.395),
    (5.80, 0.273)])
ALPHA = 0.9  # p ~ load^-ALPHA past the last point
# Channel-access probability against simultaneous senders, synchronised broadcasts: (n, p).
SYNCHRONISED = np.array([
    (1, 1.000), (2, 0.994), (3, 0.968), (4, 0.915), (6, 0.808), (8, 0.705), (10, 0.625),
    (12, 0.560), (15, 0.480), (20, 0.390), (30, 0.280)])


def check_config(radio: dict) -> RadioConfig:
    """The scenario's [radio] table as a RadioConfig; refuses what the batch channel model
    does not honour, by name (RadioConfigError, a ConfigError-like ValueError)."""
    from .radio import RadioConfigError

    cfg = RadioConfig.from_dict(radio)
    default = RadioConfig()
    def toml(v):
        return str(v).lower() if isinstance(v, bool) else repr(v)

    for name in UNMODELLED:
        if getattr(cfg, name) != getattr(default, name):
            raise RadioConfigError(
                f"radio.{name}={toml(getattr(cfg, name))} is not modelled by the batch engine, whose "
                f"channel-access curves were measured with the standard's {toml(getattr(default, name))} "
                "(docs/radio.md, Batch); fly it in SITL (sim-bridge up)")
    return cfg


def node_budget(cfg: RadioConfig, bcast_rate_hz: float, hb_rate_hz: float = 1.0,
                target_rate_hz: float = 1.0, health_rate_hz: float = 1.0, global_rate_hz: float = 1.0,
                battery_rate_hz: float = 1.0, signed: bool = True,
                config_rate_hz: float = CONFIG_REPORT_HZ) -> float:
    """Fraction of the channel one companion's broadcasts take (access overheads included):
    its states, HEARTBEAT, target, health counters, GLOBAL_POSITION_INT, SYS_STATUS and
    configuration id (CFG_VER + CFG_ID)."""
    sizes = {k: mavlink2_frame_bytes(v, signed) for k, v in PAYLOAD_BYTES.items()}
    rates = {"LOCAL_POSITION_NED": bcast_rate_hz, "ATTITUDE": bcast_rate_hz,
             "HEARTBEAT": hb_rate_hz, "POSITION_TARGET_LOCAL_NED": target_rate_hz,
             "NAMED_VALUE_INT": HEALTH_MESSAGES * health_rate_hz + CONFIG_MESSAGES * config_rate_hz,
             "GLOBAL_POSITION_INT": global_rate_hz, "SYS_STATUS": battery_rate_hz}
    return channel_budget(sizes, rates, 1, cfg)


def access_staggered(load) -> np.ndarray:
    """Channel-access probability at offered ``load`` (array or float), staggered."""
    load = np.asarray(load, dtype=float)
    lo, p_last = STAGGERED[-1]
    p = np.interp(load, STAGGERED[:, 0], STAGGERED[:, 1])
    beyond = load > lo
    return np.where(beyond, p_last * (lo / np.maximum(load, lo)) ** ALPHA, p)


def access_synchronised(n, load) -> np.ndarray:
    """Channel-access probability with ``n`` nodes sending at once (and at most the
    staggered figure at the same load)."""
    n = np.asarray(n, dtype=float)
    n_last, p_last = SYNCHRONISED[-1]
    p = np.interp(n, SYNCHRONISED[:, 0], SYNCHRONISED[:, 1])
    p = np.where(n > n_last, p_last * (n_last / np.maximum(n, n_last)) ** ALPHA, p)
    return np.minimum(p, access_staggered(load))


def domain_sizes(positions: np.ndarray, range_m: float | None) -> np.ndarray:
    """Nodes in each node's contention domain, itself included: (N, 3) -> (N,) int."""
    n = positions.shape[0]
    if range_m is None or n <= 1:
        return np.full(n, n, dtype=np.int64)
    from scipy.spatial import cKDTree

    tree = cKDTree(positions)
    return np.asarray(tree.query_ball_point(positions, r=range_m, return_length=True), dtype=np.int64)


def access_probability(positions: np.ndarray, cfg: RadioConfig, budget: float, slots: bool) -> np.ndarray:
    """Per-sender channel-access probability (N,) for the fleet at ``positions`` (N, 3)."""
    n_dom = domain_sizes(positions, cfg.range_m)
    load = n_dom * budget
    return access_staggered(load) if slots else access_synchronised(n_dom, load)


def calibrate(n: int, rate_hz: float, slots: bool = True, duration_s: float = 20.0, seed: int = 0,
              cfg: RadioConfig | None = None, tick_ms: int = 10) -> tuple[float, float]:
    """Run the event-driven medium with ``n`` companions sending their message set
    (LOCAL_POSITION_NED + ATTITUDE at ``rate_hz``, HEARTBEAT, POSITION_TARGET_LOCAL_NED,
    three NAMED_VALUE_INT, GLOBAL_POSITION_INT, SYS_STATUS and CFG_VER + CFG_ID at 1 Hz,
    signed) on a ``tick_ms`` control clock, with the companion's slots, for ``duration_s``;
    return (offered load, channel-access probability) as measured on the medium: frames on
    air / (frames on air + access failures)."""
    from flightcore.companion_settings import slot_offset_ms

    from .radio import RadioMedium

    cfg = cfg or RadioConfig()
    sizes = {k: mavlink2_frame_bytes(v, True) for k, v in PAYLOAD_BYTES.items()}
    period = max(1, int(round(1000.0 / rate_hz)))
    plan = (("bcast", period, ("LOCAL_POSITION_NED", "ATTITUDE")), ("hb", 1000, ("HEARTBEAT",)),
            ("target", 1000, ("POSITION_TARGET_LOCAL_NED",)),
            ("health", 1000, ("NAMED_VALUE_INT",) * HEALTH_MESSAGES), ("global", 1000, ("GLOBAL_POSITION_INT",)),
            ("batt", 1000, ("SYS_STATUS",)),
            ("cfg", 1000, ("NAMED_VALUE_INT",) * CONFIG_MESSAGES))  # the companion splits these over 2 bursts
    medium = RadioMedium(cfg, list(range(1, n + 1)), seed)
    nxt: dict[tuple[int, str], int | None] = {}
    for t_ms in range(0, int(duration_s * 1000), tick_ms):
        for sysid in range(1, n + 1):
            for name, per, msgs in plan:
                key = (sysid, name)
                cur = nxt.get(key)
                off = slot_offset_ms(name, sysid, n, period) if slots else 0
                if cur is None and off:
                    nxt[key] = t_ms + off
                    continue
                if cur is not None and t_ms < cur:
                    continue
                nxt[key] = cur + per if cur is not None and cur + per > t_ms else t_ms + per
                for m in msgs:
                    medium.send(sysid, bytes(sizes[m]), t_ms / 1000.0)
    medium.poll(duration_s + 1.0)
    st = [medium.status(s) for s in range(1, n + 1)]
    on_air = sum(x.frames_sent for x in st)
    failed = sum(x.dropped_channel_access for x in st)
    load = n * node_budget(cfg, rate_hz)
    return load, on_air / max(1, on_air + failed)
