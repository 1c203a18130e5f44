"""One per-vehicle law step: the batch kernel and the companion give the same inputs.

The kernel (``sim_bridge/kernel.py``) is run one control period at a time over the radio
link with loss and faults; a :class:`companion.vehicle.Companion` for one vehicle is fed
what that vehicle had: its own state from the autopilot and, as MAVLink broadcasts, every
neighbour state the kernel delivered to it, when it delivered it. Its command must equal
the kernel's input for that vehicle at every period, through losses, a vehicle never
heard, a vehicle lost mid-run (contraction) and a lost leader (hold), up to the float32
rounding of MAVLink fields.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion import messages
from companion.config import Setup
from companion.model import Port
from companion.vehicle import Companion
from flightcore import step
from mavio.codec import FrameCodec
from sim_bridge import batch, kernel

ATOL = 1e-5  # float32 positions and velocities on the wire (measured: about 1e-7)


class Replay:
    """Feeds a Companion the autopilot states and radio deliveries one kernel vehicle saw."""

    def __init__(self, setup, sysid):
        self.c = Companion(sysid, setup)
        self.i = sysid - 1
        self.fc = FrameCodec(sysid, 1)
        self.peers = {j: FrameCodec(j, 191) for j in range(1, setup.mission.n + 1)}

    def state(self, t_ms, s):
        self.c.receive(Port.AUTOPILOT, self.fc.relay(messages.attitude(t_ms, s)))
        self.c.receive(Port.AUTOPILOT, self.fc.relay(messages.local_position(t_ms, s)))

    def broadcast(self, sysid, t_ms, s, lpn, att):
        if lpn:
            self.c.receive(Port.RADIO, self.peers[sysid].relay(messages.local_position(t_ms, s)))
        if att:
            self.c.receive(Port.RADIO, self.peers[sysid].relay(messages.attitude(t_ms, s)))


def _compare(overrides, sysid, ticks, expect=None, avoid=None, fence=None):
    """Run both, return the per-period largest |companion - kernel| input difference and
    the companion (for checks on its mode). ``avoid`` (a list) receives the companion's
    avoidance weight at every period."""
    setup = Setup.load("paper-cyclic", overrides)
    m = setup.mission
    rep = Replay(setup, sysid)
    i = sysid - 1
    seen = {}
    worst = 0.0
    orig = kernel.advance
    diffs = []

    def spy(*a):
        nonlocal worst
        states_before = a[0].copy()
        table = a[16]
        wptr, wids = a[14], a[15]
        before = table[0, wptr[i]:wptr[i + 1]].copy()
        tick = a[5]
        t_ms = int(round(tick * 10))
        # the companion's step at this period, from its table as of the last period
        rep.state(t_ms, states_before[0, i])
        if avoid is not None:
            avoid.append(float(rep.c.faults.mode[step.MD_AVOID]))
        if fence is not None:
            fence.append(float(rep.c.faults.mode[step.MD_FENCE]))
        r = orig(*a)
        kernel_u = a[1][0, i].copy()
        d = float(np.abs(rep.c.command - kernel_u).max())
        diffs.append((tick, d))
        worst = max(worst, d)
        # what the kernel delivered to vehicle i at this period
        after = table[0, wptr[i]:wptr[i + 1]]
        meas = a[2][0]
        for k, j in enumerate(wids[wptr[i]:wptr[i + 1]]):
            lpn = after[k, step.NB_TPOS] != before[k, step.NB_TPOS] and not np.isnan(after[k, step.NB_TPOS])
            att = after[k, step.NB_TATT] != before[k, step.NB_TATT] and not np.isnan(after[k, step.NB_TATT])
            if lpn or att:
                seen[j] = seen.get(j, 0) + 1
                rep.broadcast(int(j) + 1, t_ms, meas[j], lpn, att)
        return r

    kernel.advance = spy
    try:
        batch.simulate(m, duration=ticks * 0.01, chunk_s=0.01, record=False)
    finally:
        kernel.advance = orig
    return worst, rep.c, seen, diffs


@pytest.mark.parametrize("sysid", [1, 2])
def test_lossy_radio_same_inputs(sysid):
    worst, c, seen, _ = _compare(["radio.loss=0.3", "radio.burst_p_good_to_bad=0.1",
                                  "radio.burst_p_bad_to_good=0.3", "radio.burst_loss_bad=1.0"], sysid, 400)
    assert len(seen) == 2 and min(seen.values()) > 20  # both neighbours were heard, lossily
    assert c.cm_vehicles == (3 if sysid == 1 else 0)
    assert worst < ATOL


def test_neighbours_never_heard_and_lost_same_inputs():
    """4 vehicles on a cycle: vehicle 3's companion is gone from the start (never heard) and
    vehicle 4's from t = 1.5 s (lost); vehicle 2 hears 3, so its row is contracted to 4,
    then to 1."""
    ov = ["vehicles.count=4", "formation.shape='polygon'",
          "vehicles.initial_positions=[[3,2,0],[1,0.5,0],[-1,-2,0],[0,-3,0]]",
          "faults=[{vehicle=3, t=0.0, kind='companion-lost'}, {vehicle=4, t=1.5, kind='companion-lost'}]"]
    worst, c, seen, diffs = _compare(ov, 2, 400)
    assert 2 not in seen and 3 in seen  # 0-based: vehicle 3 never heard, vehicle 4 heard
    assert c.row == [0]  # 3 and 4 both contracted out: vehicle 2 hears vehicle 1
    assert worst < ATOL, max(diffs, key=lambda x: x[1])


def test_lost_leader_hold_same_inputs():
    """The leader falls radio-silent at t = 1 s: follower 2 holds where it was."""
    worst, c, seen, _ = _compare(["faults=[{vehicle=1, t=1.0, kind='radio-silent'}]"], 2, 350)
    assert c.hold_reason == "leader 1 lost"
    assert worst < ATOL


def test_failover_same_inputs():
    worst, c, seen, _ = _compare(["companion.leader_failover=true",
                                  "faults=[{vehicle=1, t=1.0, kind='radio-silent'}]"], 2, 350)
    assert c.acting_leader == 2 and c.hold_reason is None
    assert worst < ATOL


def test_integral_action_in_wind_same_inputs():
    """The SI model in a 3 m/s wind with 1 m/s gusts, the integral action on (the defaults:
    the disturbance observer, and the position-error integrators with k_I = 0.1 here), over
    a lossy radio: the companion carries the same integral state from period to period as
    the kernel, so its commands stay equal. Checked where the terms matter: by the end the
    observer holds a wind estimate of the size the drag gives."""
    ov = ["dynamics.model='si'", "wind.mean_mps=[3.0, 0.0, 0.0]", "wind.gust_std_mps=1.0",
          "law.integral_gain=0.1", "topology.kind='chain'", "radio.loss=0.2"]
    worst, c, seen, diffs = _compare(ov, 2, 500)
    assert len(seen) == 2
    state = c.integral_state
    from flightcore import law
    # drag 0.05 N/(m/s) on 0.5 kg in 3 m/s: 0.3 m/s^2 = 0.031 g along +x, and gusts on top
    assert 0.01 < state[law.IS_DX] < 0.06
    assert abs(state[law.IS_XX]) > 0  # the position-error integrator moved too
    assert worst < ATOL, max(diffs, key=lambda x: x[1])


@pytest.mark.parametrize("sysid", [2, 3])
def test_collision_avoidance_same_inputs(sysid):
    """paper-cyclic's take-off, where vehicles 2 and 3 cross (the avoidance, on by default,
    pushes them apart for seconds), over a lossy radio: the companion computes the push
    from what it heard (dead-reckoned broadcasts), the kernel from the same neighbour
    table, and their commands stay equal while it acts."""
    weights: list[float] = []
    worst, c, seen, diffs = _compare(["radio.loss=0.2"], sysid, 800, avoid=weights)
    assert len(seen) == 2
    active = [w for w in weights if w > 0.0]
    assert len(active) > 50 and max(active) > 0.5  # it pushed, hard, for more than 0.5 s
    assert worst < ATOL, max(diffs, key=lambda x: x[1])


@pytest.mark.parametrize("sysid", [1, 3])
def test_geofence_same_inputs(sysid):
    """paper-cyclic's take-off inside a tight box ([geofence], margin 1 m): vehicles 1 and 3
    start within the margin, and the fence term acts while they climb, over a lossy radio;
    the companion's commands equal the kernel's while it does."""
    ov = ["radio.loss=0.2", "geofence.enable=true", "geofence.x_min=-1.6", "geofence.x_max=5.1",
          "geofence.y_min=-3", "geofence.y_max=3", "geofence.margin=1",
          "reference.waypoints=[{t=0.0, x=3.0, y=0.0}]"]
    weights: list[float] = []
    worst, c, seen, diffs = _compare(ov, sysid, 600, fence=weights)
    active = [w for w in weights if w > 0.0]
    assert len(active) > 50 and max(active) > 0.2, (len(active), max(weights))
    assert worst < ATOL, max(diffs, key=lambda x: x[1])


def test_every_module_with_compiled_code_keys_the_compile_cache():
    """flightcore._compile names its cache by a hash of the sources with compiled code, so
    an edit of a callee cannot leave a stale caller in numba's cache."""
    import ast
    from pathlib import Path

    from flightcore import _compile

    root = Path(_compile.__file__).resolve().parent.parent
    listed = {p.resolve() for p in _compile._SOURCES}
    users = []
    for pkg in ("flightcore", "sim_bridge", "companion", "mavio", "groundstation"):
        for path in (root / pkg).rglob("*.py"):
            tree = ast.parse(path.read_text())
            uses = any(isinstance(n, ast.ImportFrom) and n.module and n.module.endswith("_compile")
                       and any(a.name == "jit" for a in n.names) for n in ast.walk(tree))
            if uses:
                users.append(path)
                assert path.resolve() in listed, f"{path} compiles with jit but is not in _compile._SOURCES"
    # the search finds the compiled modules it is about (none found would check nothing)
    assert {"flightcore/law.py", "flightcore/step.py", "sim_bridge/dynamics.py", "sim_bridge/kernel.py"} <= {
        p.relative_to(root).as_posix() for p in users}, users


def test_no_compiled_source_uses_what_numbas_blas_probe_chooses():
    """flightcore._compile spares numba's BLAS probe, whose answer chooses the inner product
    of compiled np.correlate / np.convolve (BLAS or numba's loop: the last bits may differ
    between processes that ran the probe and those that did not): nothing compiled uses them."""
    from flightcore import _compile

    for path in _compile._SOURCES:
        text = path.read_text()
        assert "correlate(" not in text and "convolve(" not in text, path



BLAS_PROBE = """
import sys
import numpy as np
from flightcore import law
print(law.wrap_pi(7.0), "scipy.linalg" in sys.modules)  # the compiled law, loaded
import numba
import scipy.linalg

@numba.njit
def solve(a, b):  # numba's linear algebra (BLAS/LAPACK through scipy) still compiles
    return np.linalg.solve(a, b)

x = solve(np.array([[2.0, 0.0], [0.0, 4.0]]), np.array([2.0, 2.0]))
print(x[0], x[1], scipy.linalg.det(2.0 * np.eye(2)))
"""


def test_loading_the_compiled_law_does_not_import_scipy_linalg_and_linalg_still_works():
    """flightcore._compile spares each process numba's BLAS probe (the import of
    scipy.linalg, 0.25-0.3 s of CPU at every companion's start): after the compiled law is
    loaded scipy.linalg is not imported; it imports as usual afterwards, and a compiled
    np.linalg.solve still gives the right answer."""
    import os
    import subprocess
    import sys

    from flightcore._compile import JIT_ENABLED

    if not JIT_ENABLED:
        pytest.skip("numba is off here (QUADFORMATION_NO_JIT)")
    env = {k: v for k, v in os.environ.items() if k != "QUADFORMATION_NO_JIT"}
    p = subprocess.run([sys.executable, "-c", BLAS_PROBE], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    first, second = p.stdout.splitlines()
    wrapped, linalg_loaded = first.split()
    assert abs(float(wrapped) - (7.0 - 2 * np.pi)) < 1e-12 and linalg_loaded == "False", first
    x0, x1, det = (float(v) for v in second.split())
    assert abs(x0 - 1.0) < 1e-12 and abs(x1 - 0.5) < 1e-12 and abs(det - 4.0) < 1e-12, second


CACHE_PROBE = """
from flightcore import _compile, law
print(repr(_compile.CACHE_DIR), law.wrap_pi(7.0))
"""


def test_an_unwritable_cache_home_falls_back_to_the_temporary_directory(tmp_path):
    """A user whose cache home cannot be written (a service account without a home: here
    XDG_CACHE_HOME names a file, in which no one, root included, can make a directory)
    gets the compile cache under the temporary directory instead of failing at import."""
    import math
    import os
    import subprocess
    import sys

    from flightcore._compile import JIT_ENABLED

    blocker = tmp_path / "not-a-directory"
    blocker.write_text("")
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "QUADFORMATION_NO_JIT")}
    env.update(XDG_CACHE_HOME=str(blocker), TMPDIR=str(tmp))
    p = subprocess.run([sys.executable, "-c", CACHE_PROBE], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    cache, value = p.stdout.split()
    assert abs(float(value) - (7.0 - 2 * math.pi)) < 1e-12
    if JIT_ENABLED:
        assert cache.strip("'").startswith(str(tmp / "quadformation-")), (cache, tmp)
        assert any((tmp).rglob("*.nbi")), "nothing was cached there"


def test_no_writable_cache_directory_means_no_disk_cache(monkeypatch):
    """Neither the cache home nor the temporary directory writable: no cache directory, and
    jit compiles without a disk cache (numba would refuse ``cache=True`` with nowhere to write)."""
    from flightcore import _compile

    monkeypatch.setattr(_compile, "_writable", lambda d: False)
    assert _compile._cache_dir() == ""
    if _compile.JIT_ENABLED:
        monkeypatch.setattr(_compile, "CACHE_DIR", "")
        from numba.core.caching import NullCache

        f = _compile.jit(_twice)
        assert isinstance(f._cache, NullCache)  # compiled in this process only
        assert f(1.5) == 3.0


def _twice(x):
    return 2.0 * x
