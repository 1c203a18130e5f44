"""Compile the numba kernels the tests use, once, into the disk cache (flightcore._compile).

``make test`` runs this beside ruff and mypy, so the test workers load the kernels instead
of each compiling them at once; the tests' session fixture calls :func:`warm` too (a cache
load when this ran first). Run: ``python tests/warm_jit.py``."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def warm() -> None:
    """Compile (or load) every kernel below; nothing when the maths runs as plain Python."""
    from flightcore._compile import JIT_ENABLED

    if not JIT_ENABLED:
        return
    import numpy as np

    from flightcore import law, scenario
    from flightcore.params import LawParams
    from companion.config import Setup
    from companion.vehicle import Companion
    from sim_bridge import batch, dynamics, output

    out = np.zeros(4)
    law.vehicle_law(np.zeros(12), np.zeros(4), 1.0, 0.0, 0.0, 0.0, 0.0, LawParams().packed(), out)
    law.accumulate_pair_error(np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4), 1.0, np.zeros(4))
    dynamics.integrate_fleet(np.zeros((1, 12)), np.zeros((1, 4)), 1, 0.001, dynamics.MODEL_PAPER,
                             np.zeros(dynamics.N_VEHICLE), np.zeros((1, 3)))
    result = batch.simulate(scenario.load("paper-cyclic", ["duration=0.05"]).resolve())
    with tempfile.TemporaryDirectory() as d:  # the CSV formatters (sim_bridge/csvfast.py)
        output.write_run(Path(d), result)
    Companion(1, Setup.load("paper-cyclic")).warm_up()  # the companion's step, as its process loads it


if __name__ == "__main__":
    warm()
