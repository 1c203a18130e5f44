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
    from warm_jit import warm

    warm()
    yield
