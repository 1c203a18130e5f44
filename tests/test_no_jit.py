"""The ``QUADFORMATION_NO_JIT=1`` path of flightcore/_compile.py: the same maths as plain Python.

* ``test_law_and_scenario_tests_pass_without_jit``: tests/test_law.py and
  tests/test_scenarios.py in a subprocess without numba, less their flights (:data:`LONG`,
  5-25 s each as plain Python, minutes in all; the rest of the suite flies them compiled,
  and the next test shows the plain kernel flies as the compiled one).
* ``test_the_kernel_without_jit_flies_as_compiled``: a tiny batch run (3 vehicles, 0.3 s,
  the radio link with loss, noise and SI wind) through sim_bridge/kernel.py as plain
  Python gives the compiled kernel's states and radio counters.

About 10 s on 2 shared cores.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from flightcore._compile import JIT_ENABLED

ROOT = Path(__file__).resolve().parents[1]
LONG = ("test_single_vehicle_converges_from_random_initial_states", "test_paper_checkpoints",
        "test_seeded_noise_is_reproducible_and_still_converges", "test_forced_unstable_complete_graph_diverges",
        "test_complete_six_unit_gains_refused_normalised_flies", "test_paper_attitude_and_torque_bounds_every_sample",
        "test_line_scenarios_converge", "test_yaw_experiment_scenario_tracks_the_steps",
        "test_pairwise_chain_offsets_file_flies")
TINY_SETS = ["duration=0.3", "radio.loss=0.2", "dynamics.model=si", "noise.position_m=0.01",
             "wind.gust_std_mps=0.3", "sim.runs=2"]
TINY = f"""
import json
from flightcore import _compile, scenario
from sim_bridge import batch
r = batch.simulate(scenario.load("paper-cyclic", {TINY_SETS!r}).resolve())
print(json.dumps({{"jit": _compile.JIT_ENABLED, "link": r.link, "states": r.states.tolist(),
                  "radio": r.radio.tolist()}}))
"""


def _no_jit(argv: list[str], timeout_s: float) -> subprocess.CompletedProcess:
    env = dict(os.environ, QUADFORMATION_NO_JIT="1")
    return subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s)


def test_law_and_scenario_tests_pass_without_jit():
    p = _no_jit([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_law.py",
                 "tests/test_scenarios.py", "-k", " and ".join(f"not {name}" for name in LONG)], 300)
    tail = p.stdout.strip().splitlines()[-1] if p.stdout.strip() else ""
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-1000:]
    assert " passed" in tail and "failed" not in tail and "skipped" not in tail, tail
    assert int(tail.split(" passed")[0].split()[-1]) >= 15, tail


def test_the_kernel_without_jit_flies_as_compiled():
    p = _no_jit([sys.executable, "-c", TINY], 300)
    assert p.returncode == 0, p.stderr[-3000:]
    plain = json.loads(p.stdout)
    assert plain["jit"] is False and plain["link"] == "radio"
    from flightcore import scenario
    from sim_bridge import batch

    r = batch.simulate(scenario.load("paper-cyclic", TINY_SETS).resolve())
    # the compiled physics may fuse multiply-adds (fastmath contract): a last-bit difference per step
    tol = 1e-9 if JIT_ENABLED else 0.0
    np.testing.assert_allclose(np.array(plain["states"]), r.states, rtol=0, atol=tol)
    assert np.array_equal(np.array(plain["radio"]), r.radio)  # the same frames got through
    assert r.radio.sum() > 0
