"""Optional ahead-of-time compilation of the pure maths.

The control law and the dynamics are written once, in a numpy subset that numba can
compile. ``jit`` compiles them with numba when it is installed and
``QUADFORMATION_NO_JIT`` is not set; otherwise the same functions run as plain Python.
Either way the maths is the same source: the companion, the batch engine and the tests
all call these functions.
"""

from __future__ import annotations

import os

try:  # numba is a declared dependency, but the maths must not depend on it
    if os.environ.get("QUADFORMATION_NO_JIT"):
        raise ImportError
    import numba as _numba
except ImportError:  # pragma: no cover - exercised with QUADFORMATION_NO_JIT=1
    _numba = None

JIT_ENABLED = _numba is not None


def jit(fn=None, *, parallel: bool = False):
    """Compile ``fn`` with ``numba.njit(cache=True, fastmath=False)`` if available."""

    def wrap(f):
        if _numba is None:
            return f
        return _numba.njit(cache=True, parallel=parallel, nogil=True)(f)

    if fn is None:
        return wrap
    return wrap(fn)


if _numba is not None:
    prange = _numba.prange
else:  # pragma: no cover
    prange = range


class threads:
    """Context manager: run compiled parallel kernels with ``n`` threads (no-op without numba).

    Small fleets run faster on one thread: a parallel region's barrier costs more than the
    work, and far more when the machine is loaded (other processes, a SITL stack)."""

    def __init__(self, n: int | None):
        self.n = n
        self._old = None

    def __enter__(self):
        if _numba is not None and self.n is not None:
            self._old = _numba.get_num_threads()
            _numba.set_num_threads(max(1, min(int(self.n), _numba.config.NUMBA_NUM_THREADS)))
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            _numba.set_num_threads(self._old)
        return False
