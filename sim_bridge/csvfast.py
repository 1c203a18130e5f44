"""CSV rows formatted in compiled code, byte for byte as ``np.savetxt`` writes them.

``np.savetxt(fh, rows, fmt=["%.4f", "%d", "%.6g", ...], delimiter=",")`` formats each
number with Python's ``%`` (about 0.8 us a number, 7 s for a million rows of eleven);
:func:`format_rows` does the same in a numba kernel (tens of ns a number). The kernel
rounds ``x * 10^k`` to an integer: that product carries one rounding error, so when it
lies within that error of a tie (``... .5``) the decimal result could differ from the
correctly rounded one, and such rows (and non-finite ``%d``, numbers beyond 1e27 or below
1e-17 in magnitude, fixed-point numbers beyond 1e12) are formatted by Python's ``%``
instead. Either way the bytes equal ``savetxt``'s (``tests/test_csvfast.py``).

Formats understood: ``%.Nf`` (N <= 9), ``%d``, ``%.Ng`` (1 <= N <= 17).
"""

from __future__ import annotations

import math
import re

import numpy as np

from flightcore._compile import JIT_ENABLED, jit

KIND_FIXED, KIND_INT, KIND_GENERAL = 0, 1, 2
FIELD_BYTES = 28  # room for any field this module writes itself
_FMT = re.compile(r"^%\.(\d+)([fg])$")


def parse_formats(fmt: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """["%.4f", "%d", "%.6g"] -> (kinds, precisions)."""
    kinds, precs = [], []
    for f in fmt:
        if f == "%d":
            kinds.append(KIND_INT)
            precs.append(0)
            continue
        m = _FMT.match(f)
        if not m:
            raise ValueError(f"format {f!r} is not one of %.Nf, %d, %.Ng")
        p = int(m.group(1))
        if m.group(2) == "f" and p <= 9:
            kinds.append(KIND_FIXED)
        elif m.group(2) == "g" and 1 <= p <= 17:
            kinds.append(KIND_GENERAL)
        else:
            raise ValueError(f"format {f!r}: precision {p} is out of range")
        precs.append(p)
    return np.array(kinds, dtype=np.int64), np.array(precs, dtype=np.int64)


_POW10 = np.array([10.0 ** k for k in range(23)])  # exact doubles


@jit
def _pow10(k):
    return _POW10[k]


@jit
def _round_scaled(a, k):
    """(round-half-even(a * 10^k), ok): ok is False when a tie could be misjudged."""
    if k > 22 or k < -22:
        return 0, False
    if k >= 0:
        y = a * _pow10(k)
    else:
        y = a / _pow10(-k)
    fl = math.floor(y)
    frac = y - fl
    if abs(frac - 0.5) <= y * 4.5e-16 + 1e-300:
        return 0, False
    m = int(fl)
    if frac > 0.5:
        m += 1
    return m, True


@jit
def _put_uint(buf, pos, v, width):
    """Decimal digits of v >= 0, zero-padded to ``width``; returns the new position."""
    n = 1
    t = v
    while t >= 10:
        t //= 10
        n += 1
    if n < width:
        n = width
    for q in range(n - 1, -1, -1):
        buf[pos + q] = 48 + v % 10
        v //= 10
    return pos + n


@jit
def _put_word(buf, pos, w0, w1, w2):
    buf[pos] = w0
    buf[pos + 1] = w1
    buf[pos + 2] = w2
    return pos + 3


@jit
def _put_sign(buf, pos, x):
    """'nan', or the sign of ``x`` and 'inf'; returns (new position, done, |x|)."""
    if x != x:
        return _put_word(buf, pos, 110, 97, 110), True, 0.0  # nan
    if math.copysign(1.0, x) < 0:
        buf[pos] = 45
        pos += 1
    a = abs(x)
    if a == math.inf:
        return _put_word(buf, pos, 105, 110, 102), True, a
    return pos, False, a


@jit
def _put_general(buf, pos, x, p, digits):
    """Python's '%.{p}g' % x (``digits``: scratch of 17 bytes); returns (new position, ok)."""
    pos, done, a = _put_sign(buf, pos, x)
    if done:
        return pos, True
    if a == 0.0:
        buf[pos] = 48
        return pos + 1, True
    if a < 1e-17 or a >= 1e27:
        return pos, False
    e = int(math.floor(math.log10(a)))
    lo = 1
    for _ in range(p - 1):
        lo *= 10
    hi = lo * 10
    m = 0
    for _ in range(3):
        m, ok = _round_scaled(a, p - 1 - e)
        if not ok:
            return pos, False
        if m >= hi:
            e += 1
        elif m < lo:
            e -= 1
        else:
            break
    if m < lo or m >= hi:
        return pos, False
    t = m
    for q in range(p - 1, -1, -1):
        digits[q] = 48 + t % 10
        t //= 10
    last = p - 1  # trailing zeros are not printed
    while last > 0 and digits[last] == 48:
        last -= 1
    if -4 <= e < p:
        if e >= 0:
            for q in range(e + 1):
                buf[pos] = digits[q]
                pos += 1
            if last > e:
                buf[pos] = 46
                pos += 1
                for q in range(e + 1, last + 1):
                    buf[pos] = digits[q]
                    pos += 1
        else:
            buf[pos] = 48
            buf[pos + 1] = 46
            pos += 2
            for _ in range(-e - 1):
                buf[pos] = 48
                pos += 1
            for q in range(last + 1):
                buf[pos] = digits[q]
                pos += 1
        return pos, True
    buf[pos] = digits[0]
    pos += 1
    if last > 0:
        buf[pos] = 46
        pos += 1
        for q in range(1, last + 1):
            buf[pos] = digits[q]
            pos += 1
    buf[pos] = 101
    buf[pos + 1] = 45 if e < 0 else 43
    return _put_uint(buf, pos + 2, abs(e), 2), True


@jit
def _put_fixed(buf, pos, x, p):
    """Python's '%.{p}f' % x; returns (new position, ok)."""
    pos, done, a = _put_sign(buf, pos, x)
    if done:
        return pos, True
    if a >= 1e12:
        return pos, False
    m, ok = _round_scaled(a, p)
    if not ok:
        return pos, False
    scale = 1
    for _ in range(p):
        scale *= 10
    pos = _put_uint(buf, pos, m // scale, 1)
    if p > 0:
        buf[pos] = 46
        pos = _put_uint(buf, pos + 1, m % scale, p)
    return pos, True


@jit(nrt=True)
def _format_kernel(rows, kinds, precs, buf, ends, bad):
    """Write every row into ``buf``; ends[r] is the end offset of row r, bad[r] = 1 where
    the row must be formatted by Python instead (its bytes are then left out)."""
    pos = 0
    digits = np.empty(17, dtype=np.uint8)
    n_rows, n_cols = rows.shape
    for r in range(n_rows):
        start = pos
        ok = True
        for c in range(n_cols):
            if c > 0:
                buf[pos] = 44
                pos += 1
            x = rows[r, c]
            k = kinds[c]
            if k == 1:
                if not (abs(x) < 9.2e18):
                    ok = False
                    break
                v = int(x)  # '%d' % x truncates toward zero
                if v < 0:
                    buf[pos] = 45
                    pos += 1
                    v = -v
                pos = _put_uint(buf, pos, v, 1)
            elif k == 0:
                pos, ok = _put_fixed(buf, pos, x, precs[c])
            else:
                pos, ok = _put_general(buf, pos, x, precs[c], digits)
            if not ok:
                break
        if ok:
            buf[pos] = 10
            pos += 1
        else:
            pos = start
            bad[r] = 1
        ends[r] = pos
    return pos


def format_rows(rows: np.ndarray, fmt: list[str]) -> bytes:
    """The bytes ``np.savetxt(fh, rows, fmt=fmt, delimiter=",")`` writes (no header)."""
    rows = np.ascontiguousarray(rows, dtype=float)
    if rows.ndim != 2 or rows.shape[1] != len(fmt):
        raise ValueError(f"rows of shape {rows.shape} do not match {len(fmt)} formats")
    kinds, precs = parse_formats(fmt)
    line = ",".join(fmt) + "\n"
    if not JIT_ENABLED:  # plain Python: the same bytes, at Python's speed
        return "".join(line % tuple(r) for r in rows.tolist()).encode("ascii")
    n = rows.shape[0]
    buf = np.empty(n * rows.shape[1] * FIELD_BYTES, dtype=np.uint8)
    ends = np.empty(n, dtype=np.int64)
    bad = np.zeros(n, dtype=np.uint8)
    total = _format_kernel(rows, kinds, precs, buf, ends, bad)
    if not bad.any():
        return buf[:total].tobytes()
    parts, prev = [], 0
    for r in np.nonzero(bad)[0]:
        parts.append(buf[prev:ends[r]].tobytes())
        parts.append((line % tuple(rows[r].tolist())).encode("ascii"))
        prev = ends[r]
    parts.append(buf[prev:total].tobytes())
    return b"".join(parts)


def write_rows(fh, rows: np.ndarray, fmt: list[str], chunk_rows: int = 1 << 16) -> None:
    """Write ``rows`` to the binary file ``fh`` in chunks (a buffer of at most
    ``chunk_rows x columns x FIELD_BYTES`` bytes: 20 MB for eleven columns)."""
    for a in range(0, rows.shape[0], chunk_rows):
        fh.write(format_rows(rows[a:a + chunk_rows], fmt))
