"""Compile the numba kernels the tests use, once, into the disk cache (flightcore._compile).

``make test`` runs this beside ruff and mypy, so the test workers load the kernels instead
of each compiling them at once; the tests' session fixture calls :func:`warm` too (a cache
load when this ran first). Run: ``python tests/warm_jit.py [batch|rest]``: the batch
kernel and its CSV writers, or everything else (the law, the SI fleet step, the companion's
step), or (no argument) both; ``make test`` runs the two halves side by side, one per core
(they compile nothing in common but a few small helpers)."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


PARTS = ("batch", "rest")


def warm(parts: tuple[str, ...] = PARTS) -> None:
    """Compile (or load) the kernels of ``parts`` (:data:`PARTS`); nothing when the maths runs
    as plain Python."""
    from flightcore._compile import JIT_ENABLED

    if not JIT_ENABLED:
        return
    import numpy as np

    from flightcore import law, scenario, step
    from flightcore.params import LawParams
    from companion.config import Setup
    from companion.vehicle import Companion
    from sim_bridge import batch, dynamics, output

    if "batch" in parts:
        result = batch.simulate(scenario.load("paper-cyclic", ["duration=0.05"]).resolve())
        with tempfile.TemporaryDirectory() as d:  # the CSV formatters (sim_bridge/csvfast.py)
            output.write_run(Path(d), result)
    if "rest" in parts:
        out = np.zeros(4)
        law.vehicle_law(np.zeros(12), np.zeros(4), 1.0, 0.0, 0.0, 0.0, 0.0, LawParams().packed(), out)
        law.accumulate_pair_error(np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4), 1.0, np.zeros(4))
        dynamics.integrate_fleet(np.zeros((1, 12)), np.zeros((1, 4)), 1, 0.001, dynamics.MODEL_PAPER,
                                 np.zeros(dynamics.N_VEHICLE), np.zeros((1, 3)))
        Companion(1, Setup.load("paper-cyclic")).warm_up()  # the companion's step, as its process loads it
        # the law step's functions as tests call them from Python (tests/test_avoidance.py,
        # tests/test_integral.py): inlined into the kernel and the companion's step, each
        # compiles whole on its own when called so (this half has the time; the batch one is longer)
        integral = (np.zeros(12), np.zeros(4), 1.0, 0.0, 0.0, 0.0, 0.0, LawParams().packed(), out,
                    np.zeros(law.IS_LEN), 0, 0.01, True, np.zeros(3))
        law.vehicle_law_integral(*integral)
        law.vehicle_law_avoid(*integral, 0.0, 0.0, 0.0)  # pull_max left out, and given: two signatures
        law.vehicle_law_avoid(*integral, 0.0, 0.0, 0.0, 0.0)
        m = scenario.load("paper-cyclic").resolve()
        fp, ids, table = step.fleet_params(m, 1.0, False), np.array([1, 2], dtype=np.int64), step.new_table(2)
        step.avoidance(0, 0.0, np.zeros(4), np.zeros(3), ids, table, 0, 2, fp, np.zeros(4), np.zeros(3))
        indptr, indices, _ = m.csr()
        step.vehicle_step(0, 0.0, m.initial_states[0].copy(), np.zeros(4), 1.0, 0, m.slots, indptr, indices, ids,
                          table, 0, 2, step.new_mode(0), fp, m.law.packed(), np.zeros(4),
                          np.zeros(3 * m.n, dtype=np.int64), np.zeros(4), np.zeros(4), np.zeros(4))


if __name__ == "__main__":
    args = sys.argv[1:]
    if len(args) > 1 or (args and args[0] not in PARTS):
        sys.exit(f"usage: python tests/warm_jit.py [{'|'.join(PARTS)}] (got {' '.join(args)!r})")
    warm(tuple(args) or PARTS)
