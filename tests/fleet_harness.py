"""An in-process fleet over a lossy broadcast radio, with a ground-station node.

:class:`RadioFleet` is the closed loop of tests/test_companion_closed_loop.py (companions +
the paper dynamics, lockstep at 100 Hz, every radio frame through MAVLink framing) with
what the fleet-configuration tests need on top:

* every frame a node puts on the radio (a companion's step, its replies to what it heard,
  the ground station's) reaches every other node at the next tick unless lost: per
  directed link a Gilbert-Elliott chain stepped once per frame, as the emulated 802.15.4
  medium does (sim_bridge/radio.py: ``burst_p_good_to_bad``, ``burst_p_bad_to_good``,
  ``burst_loss_good``, ``burst_loss_bad``), seeded;
* ``cut`` windows put a vehicle out of range (it neither hears nor is heard), ``drop`` is
  a test's filter on single frames;
* node ``n`` is the ground station (sysid 255, compid 190): ``gcs_send`` puts a frame on
  the air, ``on_gcs(t, msg)`` gets what it receives; it sends a HEARTBEAT every second
  (``gcs_heartbeats``), as MAVProxy and the console do, so its links' loss chains move; :meth:`attach_console` runs the
  console's Controls + FleetModel on it, on the fleet's clock (Controls.tick every 50 ms).

``history`` keeps, per tick after ``record_from``, each companion's configuration hash, so
a test can count the ticks in which the fleet flew a mix.
"""

from __future__ import annotations

import numpy as np

from companion import messages, params
from companion.config import Setup
from companion.model import Port
from companion.runner import LEAN_MESSAGES
from companion.vehicle import Companion
from mavio.codec import FrameCodec
from mavio.link import mavlink2 as mav
from sim_bridge import dynamics

TICK_MS = 10
SUBSTEPS = 10
GCS_SYSID, GCS_COMPID = 255, 190

# 30 % mean loss in bursts of 5 frames on average (docs/performance.md, benchmarks/sweeps/bursty.toml)
BURSTY_30 = dict(p_gb=0.0857, p_bg=0.2, loss_good=0.0, loss_bad=1.0)


class RadioFleet:
    def __init__(self, setup: Setup, seed: int = 0, p_gb: float = 0.0, p_bg: float = 1.0,
                 loss_good: float = 0.0, loss_bad: float = 1.0, setups: dict | None = None):
        self.setup = setup
        self.mission = m = setup.mission
        self.n = n = m.n
        setups = setups or {}
        self.comps = [Companion(i + 1, setups.get(i + 1, setup)) for i in range(n)]
        # the companions' autopilot and radio links decode their states as the SITL's do (lean)
        self.fc = [FrameCodec(i + 1, mav.MAV_COMP_ID_AUTOPILOT1, lean=LEAN_MESSAGES) for i in range(n)]
        self.tx = [FrameCodec(i + 1, mav.MAV_COMP_ID_ONBOARD_COMPUTER) for i in range(n)] + [
            FrameCodec(GCS_SYSID, GCS_COMPID)]
        self.rx = [FrameCodec(0, 0, lean=LEAN_MESSAGES) for _ in range(n)] + [FrameCodec(0, 0)]
        self.p_gb, self.p_bg, self.loss_good, self.loss_bad = p_gb, p_bg, loss_good, loss_bad
        self.rng = np.random.default_rng(seed)
        self.bad = np.zeros((n + 1, n + 1), dtype=bool)
        self.inbox: list[list] = [[] for _ in range(n + 1)]
        self.air: list[tuple[int, bytes]] = []  # (sender node, frame) put on the air this tick
        self.states = m.initial_states.copy()
        self.u = np.zeros((n, 4))
        self.k = 0
        self.cut: list[tuple[int, float, float]] = []  # (sysid, t0, t1): out of range
        self.drop = None  # callable(src_node, dst_node, msg) -> True to lose that frame
        self.on_gcs = None  # callable(t, msg): what the ground station receives
        self.console = None
        self.gcs_heartbeats = True  # the ground station's 1 Hz HEARTBEAT on the radio
        self.gcs = self.tx[n]  # the ground station's codec
        self.muted: list[tuple[int, float, float]] = []  # (sysid, t0, t1): sends nothing (still hears)
        self.frames = self.lost = 0
        self.history: list[tuple[float, tuple[int, ...]]] = []
        self.record_from: float | None = None
        self._scratch = [np.zeros(12) for _ in range(5)] + [np.zeros(4)]
        self._vp = np.zeros(dynamics.N_VEHICLE)
        self._wind = np.zeros(3)

    @property
    def t(self) -> float:
        return self.k * TICK_MS / 1000.0

    # ------------------------------------------------------------ the radio
    def _out_of_range(self, node: int) -> bool:
        return any(s == node + 1 and t0 <= self.t < t1 for s, t0, t1 in self.cut)

    def _muted(self, node: int) -> bool:
        return any(s == node + 1 and t0 <= self.t < t1 for s, t0, t1 in self.muted)

    def _lose(self, s: int, d: int) -> bool:
        u = self.rng.random(2)
        if self.p_gb > 0.0:
            self.bad[s, d] = bool(u[0] >= self.p_bg) if self.bad[s, d] else bool(u[0] < self.p_gb)
        return bool(u[1] < (self.loss_bad if self.bad[s, d] else self.loss_good))

    def transmit(self, node: int, msg) -> None:
        self.air.append((node, self.tx[node].encode(msg)))

    def gcs_send(self, msg) -> bool:
        self.transmit(self.n, msg)
        return True

    def command(self, sysid: int, msg) -> list:
        """A ground-station message handed to vehicle ``sysid`` now (as if heard on the radio);
        its replies, which go out as the vehicle's output does."""
        out = self.comps[sysid - 1].receive(Port.RADIO, self.tx[self.n].relay(msg))
        self._send_out(sysid - 1, out)
        return out

    def _propagate(self) -> None:
        for s, frame in self.air:
            if self._out_of_range(s) or self._muted(s):
                continue
            for d in range(self.n + 1):
                if d == s or self._out_of_range(d):
                    continue
                self.frames += 1
                if self._lose(s, d):
                    self.lost += 1
                    continue
                msgs = self.rx[d].decode(frame)
                if self.drop is not None:
                    msgs = [m for m in msgs if not self.drop(s, d, m)]
                self.inbox[d] += msgs
        self.air = []

    def _send_out(self, i: int, out) -> None:
        for o in out:
            if o.port == Port.RADIO:
                self.transmit(i, o.msg)
            elif o.port == Port.AUTOPILOT and o.msg.get_type() == "HIL_ACTUATOR_CONTROLS":
                self.u[i] = o.msg.controls[:4]

    # ------------------------------------------------------------ the console
    def attach_console(self, scenario: str = "paper-cyclic", overrides=()):
        from groundstation.controls import Controls
        from groundstation.fleet import FleetModel
        from groundstation.formation import FormationContext

        model = FleetModel(leader_sysid=self.mission.leader + 1, slots_xy=self.mission.slots[:, :2])
        self.console = Controls(model, self, FormationContext(scenario, tuple(overrides), self.n), lambda: self.t)
        self.on_gcs = lambda t, msg: model.ingest(msg, t)
        return self.console

    def send(self, msg) -> bool:  # the console's sender
        return self.gcs_send(msg)

    # ------------------------------------------------------------ the loop
    def replace(self, sysid: int, setup: Setup) -> Companion:
        """A new companion process for vehicle ``sysid`` (a restart, maybe with other settings)."""
        c = Companion(sysid, setup)
        self.comps[sysid - 1] = c
        self.rx[sysid - 1] = FrameCodec(0, 0, lean=LEAN_MESSAGES)
        return c

    def run(self, duration_s: float, until=None) -> None:
        for _ in range(int(round(duration_s * 1000 / TICK_MS))):
            self.tick()
            if until is not None and until(self):
                return

    def tick(self) -> None:
        t_ms = self.k * TICK_MS
        inbox, self.inbox = self.inbox, [[] for _ in range(self.n + 1)]
        for i, c in enumerate(self.comps):
            for msg in inbox[i]:
                self._send_out(i, c.receive(Port.RADIO, msg))
        if self.on_gcs is not None:
            for msg in inbox[self.n]:
                self.on_gcs(self.t, msg)
        if self.gcs_heartbeats and self.k % 100 == 0:
            self.gcs_send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        if self.console is not None and self.k % 5 == 0:
            if self.k % 100 == 0:
                self.console.request_params()
            self.console.tick()
        for i, c in enumerate(self.comps):
            s = self.states[i]
            out = c.receive(Port.AUTOPILOT, self.fc[i].relay(messages.attitude(t_ms, s)))
            out += c.receive(Port.AUTOPILOT, self.fc[i].relay(messages.local_position(t_ms, s)))
            self._send_out(i, out)
        self._propagate()
        if self.record_from is not None and self.t >= self.record_from:
            self.history.append((self.t, tuple(c.agreement.digest for c in self.comps)))
        for i in range(self.n):
            for _ in range(SUBSTEPS):
                dynamics.rk4_step(dynamics.MODEL_PAPER, self.states[i], self.u[i], self._vp, self._wind,
                                  TICK_MS / 1000.0 / SUBSTEPS, *self._scratch)
        self.k += 1

    # ------------------------------------------------------------ views
    def radii(self) -> list[float]:
        return [c.setup.scenario.formation.radius for c in self.comps]

    def ids(self) -> list[tuple[int, int]]:
        return [(c.agreement.version, c.agreement.digest) for c in self.comps]

    def mixed_ticks(self) -> int:
        """Ticks recorded in which the companions did not all fly one configuration."""
        return sum(1 for _, d in self.history if len(set(d)) > 1)

    def param(self, sysid: int, name: str) -> float:
        return params.value(self.comps[sysid - 1].setup, params.find(name))


def param_set(target: int, name: str, value: float, compid: int = 191):
    return mav.MAVLink_param_set_message(target, compid, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32)


def distances(states) -> np.ndarray:
    import itertools

    return np.array([np.linalg.norm(states[i, :3] - states[j, :3])
                     for i, j in itertools.combinations(range(len(states)), 2)])
