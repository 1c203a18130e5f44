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
