import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


def pytest_configure(config):
    os.environ.setdefault("MAVLINK20", "1")


@pytest.fixture(scope="session", autouse=True)
def warm_jit_cache():
    """Compile the numba kernels once, in this process, before any test starts a subprocess.

    numba caches compiled code on disk (flightcore._compile.CACHE_DIR), so companions and bridges started by the
    tests load it instead of each compiling for several seconds on a fresh clone (which
    would eat into their start-up timeouts)."""
    import numpy as np

    from flightcore import law, scenario
    from flightcore.params import LawParams
    from sim_bridge import batch, dynamics

    out = np.zeros(4)
    law.vehicle_law(np.zeros(12), np.zeros(4), 1.0, 0.0, 0.0, 0.0, 0.0, LawParams().packed(), out)
    law.accumulate_pair_error(np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4), 1.0, np.zeros(4))
    dynamics.integrate_fleet(np.zeros((1, 12)), np.zeros((1, 4)), 1, 0.001, dynamics.MODEL_PAPER,
                             np.zeros(dynamics.N_VEHICLE), np.zeros((1, 3)))
    batch.simulate(scenario.load("paper-cyclic", ["duration=0.05"]).resolve())
    yield
