"""Just-in-time compilation of the pure maths, with a disk cache.

The control law and the dynamics are written once, in a numpy subset that numba can
compile. ``jit`` compiles them with numba when it is installed and
``QUADFORMATION_NO_JIT`` is not set; otherwise the same functions run as plain Python.
Either way the maths is the same source: the companion, the batch engine and the tests
all call these functions.

Compiled code is cached on disk. numba keys a cached function by its own file only, so a
kernel cached before an edit of a function it calls in another module would run the old
callee. The cache therefore lives in a directory named by a hash of every source file
with compiled code (:data:`CACHE_DIR`; ``NUMBA_CACHE_DIR`` overrides it): an edit
anywhere starts a fresh cache.
"""

from __future__ import annotations

import hashlib
import os
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

_ROOT = Path(__file__).resolve().parent.parent
# every module with compiled code (a test checks the list against the tree)
_SOURCES = sorted((_ROOT / "flightcore").glob("*.py")) + [
    _ROOT / "sim_bridge" / name for name in ("csvfast.py", "dynamics.py", "kernel.py")]


def _writable(d: Path) -> bool:
    """Can this process create ``d`` and write a file in it?"""
    try:
        d.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=d):
            return True
    except OSError:
        return False


def _cache_dir() -> str:
    """The cache directory for this tree's sources: under ``$XDG_CACHE_HOME`` (or
    ``~/.cache``), else under the temporary directory when that cannot be written (a
    service user without a home); "" (no disk cache: compiled in every process) when
    neither can."""
    h = hashlib.sha256()
    for p in _SOURCES:
        try:
            h.update(p.name.encode() + p.read_bytes())
        except OSError:  # pragma: no cover - a partial install: numba's default cache
            return ""
    tail = Path("quadformation") / "numba" / h.hexdigest()[:16]
    try:
        home = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    except RuntimeError:  # no home directory to expand
        home = None
    tmp = Path(tempfile.gettempdir()) / f"quadformation-{os.getuid() if hasattr(os, 'getuid') else 0}"
    for base in ([home] if home is not None else []) + [tmp]:
        if _writable(base / tail):
            return str(base / tail)
    return ""


_numba: Any
try:  # numba is a declared dependency, but the maths must not depend on it
    if os.environ.get("QUADFORMATION_NO_JIT"):
        raise ImportError
    import numba as _numba
except ImportError:  # pragma: no cover - exercised with QUADFORMATION_NO_JIT=1
    _numba = None


def _skip_blas_probe() -> None:
    """Spare this process numba's BLAS probe (0.25-0.3 s of CPU at start-up).

    A process's first compile or cache load imports ``numba.np.arraymath``, whose probe
    for a BLAS imports ``scipy.linalg`` whole: about a fifth of a companion's start-up CPU,
    paid by every process of a fleet. Its answer only chooses the inner product of compiled
    ``np.correlate`` / ``np.convolve`` (BLAS or numba's own loop), which nothing here calls
    (tests/test_step_parity.py checks the sources); compiled ``np.dot`` and ``np.linalg``
    ask for BLAS themselves when they compile. So arraymath is imported now with
    ``scipy.linalg`` hidden, and ``scipy.linalg`` is visible again right after: whoever
    imports it (scipy.spatial) gets it as usual, and compiled linear algebra still works
    (tests/test_step_parity.py). Only while this is the process's one thread: another one
    could be importing scipy.linalg meanwhile (a Dask worker's task threads, a test
    runner's), and would be refused; such processes run numba's probe as usual."""
    if "scipy.linalg" in sys.modules or "numba.np.arraymath" in sys.modules:
        return  # already paid, or already probed
    if threading.active_count() > 1:
        return
    sys.modules["scipy.linalg"] = None  # type: ignore[assignment]  # "import scipy.linalg" raises ImportError
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        if "scipy.linalg" in sys.modules and sys.modules["scipy.linalg"] is None:
            del sys.modules["scipy.linalg"]


if _numba is not None:
    _skip_blas_probe()

CACHE_DIR = os.environ.get("NUMBA_CACHE_DIR") or _cache_dir()
if _numba is not None and CACHE_DIR and not os.environ.get("NUMBA_CACHE_DIR"):
    _numba.config.CACHE_DIR = CACHE_DIR

JIT_ENABLED = _numba is not None


def jit(fn=None, *, parallel: bool = False, nrt: bool | None = None, fma: bool = False, inline: bool = False):
    """Compile ``fn`` with ``numba.njit(cache=True)`` if available.

    Functions that allocate no array are compiled without numba's reference counting
    (``nrt=False``, the default unless ``parallel``): with it, every array argument costs
    a pair of atomic counter updates per call, about 15 ns (measured), more than most of
    the step's helpers do. A function that allocates (or returns) an array needs
    ``nrt=True``. ``fma=True`` lets LLVM fuse multiply-adds (``fastmath={"contract"}``:
    one rounding instead of two, never less accurate) for the physics' arithmetic.
    ``inline=True`` inlines ``fn`` into its compiled callers (numba's ``inline="always"``;
    LLVM leaves a large callee a call): for a function on scalars whose callers need it in
    their loop for the compiler to vectorise it, and for the law step's functions and the
    batch kernel's per-vehicle helpers (``fault_flags``, the radio's deliveries), which a
    kernel calls per vehicle: a call copies every array argument's pointer, shape and
    strides, and those copies cost the batch kernel more than the law's arithmetic
    (docs/performance.md, Batch engine). Called from Python, such a function is compiled on
    its own as any other."""
    use_nrt = parallel if nrt is None else nrt
    fastmath = {"contract"} if fma else False

    def wrap(f):
        if _numba is None:
            return f
        return _numba.njit(cache=bool(CACHE_DIR), parallel=parallel, nogil=True, _nrt=use_nrt,
                           fastmath=fastmath, inline="always" if inline else "never")(f)

    if fn is None:
        return wrap
    return wrap(fn)


prange: Any = _numba.prange if _numba is not None else range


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
