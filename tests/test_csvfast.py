"""The compiled CSV formatter writes exactly the bytes np.savetxt writes."""

from __future__ import annotations

import io

import numpy as np
import pytest

from sim_bridge import csvfast, output

FMT = ["%.4f", "%d"] + ["%.6g"] * 9
TRICKY = [0.0, -0.0, np.nan, -np.nan, np.inf, -np.inf, 1234565.0, 999999.5, 9.999995e-5, 1e-5, 1e-4,
          99999.95, 0.5, 1.5, 2.5, 123456.5, 1e6, 1e5, 9999995.0, 1e-17, 1e27, 5e-324, 1.7e308, 0.03125,
          0.00005, 100000.0, 0.0001, 0.00012345649999999999, 0.1 + 0.2, -123.456789, 2.0 ** 60, 3.0e-320]


def savetxt_bytes(rows, fmt):
    buf = io.BytesIO()
    np.savetxt(buf, rows, fmt=fmt, delimiter=",")
    return buf.getvalue()


def rows_of(values, rng):
    v = np.asarray(values, dtype=float)
    v = np.resize(v, (len(v) + 8) // 9 * 9).reshape(-1, 9)
    rows = np.empty((len(v), 11))
    rows[:, 2:] = v
    rows[:, 0] = rng.choice(np.concatenate([np.arange(200) * 0.05, [0.03125, 0.00005, -0.00001, -0.0,
                                                                   123.45675, 1e13, np.nan]]), len(v))
    rows[:, 1] = rng.integers(-5, 100_000, len(v))
    return rows


@pytest.mark.parametrize("seed", [0, 1])
def test_random_magnitudes_and_special_values_match_savetxt(seed):
    rng = np.random.default_rng(seed)
    vals = np.concatenate([rng.normal(size=40_000) * 10.0 ** rng.integers(-25, 30, 40_000),
                           rng.normal(size=20_000), rng.integers(-10**6, 10**6, 5000) / 8.0, TRICKY])
    rng.shuffle(vals)
    rows = rows_of(vals, rng)
    assert csvfast.format_rows(rows, FMT) == savetxt_bytes(rows, FMT)


def test_ties_and_exact_decimals_fall_back_to_python():
    rows = rows_of(TRICKY * 3, np.random.default_rng(2))
    assert csvfast.format_rows(rows, FMT) == savetxt_bytes(rows, FMT)
    other = ["%.3f", "%d", "%.1g", "%.17g", "%.0f", "%.9f", "%.10g", "%.2g", "%.6g", "%.6g", "%.6g"]
    assert csvfast.format_rows(rows, other) == savetxt_bytes(rows, other)


def test_run_files_equal_savetxt(tmp_path):
    rng = np.random.default_rng(4)
    t = np.arange(50) * 0.05
    states = rng.normal(size=(50, 7, 12)) * 3
    rows = output.trajectory_rows(t, states)
    output._write_csv(tmp_path / "trajectory.csv", output.TRAJECTORY_COLUMNS, rows)
    want = (",".join(output.TRAJECTORY_COLUMNS) + "\n").encode() + savetxt_bytes(rows, FMT)
    assert (tmp_path / "trajectory.csv").read_bytes() == want
    assert not (tmp_path / "trajectory.csv.part").exists()


def test_bad_formats_are_refused():
    with pytest.raises(ValueError, match="%s"):
        csvfast.format_rows(np.zeros((1, 1)), ["%s"])
    with pytest.raises(ValueError, match="do not match"):
        csvfast.format_rows(np.zeros((1, 2)), ["%d"])
