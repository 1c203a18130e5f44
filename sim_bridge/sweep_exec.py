"""Where a sweep's tasks run: in this process, on a local Dask cluster, or on a scheduler.

- ``workers=0``: in this process, one task after another, no Dask (for debugging: plain
  tracebacks, pdb, profilers);
- ``workers=N`` (default: the number of CPUs): a local Dask cluster of N worker processes
  with one thread each, listening on 127.0.0.1 only, without a dashboard;
- ``scheduler="tcp://HOST:PORT"``: an existing Dask cluster (its workers need this
  package installed; the scenario travels with the tasks, files are not read there).

Rows are the same whichever runs them: every run is seeded on its own and rows are sorted
by (grid point, seed). Every wait is bounded: connecting (``connect_timeout_s``), the
whole sweep (``timeout_s``), closing. A failure raises :class:`SweepRunError` with a
one-line message.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
import traceback
from typing import cast

from flightcore.errors import RunError

from . import sweep

CLOSE_TIMEOUT_S = 10.0


class SweepRunError(RunError):
    """The sweep could not run (scheduler unreachable, a run failed, timeout). Exit 1."""


class SweepStopped(Exception):
    """A stop signal during the sweep (SIGTERM; SIGINT arrives as KeyboardInterrupt): the
    runs finished so far are kept (:func:`execute`)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


class Progress:
    """A rich progress bar on a terminal, else a plain line every ``every_s`` seconds."""

    def __init__(self, total: int, stream=None, every_s: float = 5.0):
        self.total, self.done = total, 0
        self.stream = stream if stream is not None else sys.stderr
        self.every_s = every_s
        self.t0 = self._last = time.perf_counter()
        self._bar = None
        if getattr(self.stream, "isatty", lambda: False)():
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress as Bar, TimeElapsedColumn, \
                TimeRemainingColumn

            self._bar = Bar("sweep", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                            TimeRemainingColumn(), console=Console(file=self.stream), transient=False)
            self._bar.start()
            self._task = self._bar.add_task("runs", total=total)

    def advance(self, n: int) -> None:
        self.done += n
        if self._bar is not None:
            self._bar.update(self._task, completed=self.done)
            return
        now = time.perf_counter()
        if now - self._last >= self.every_s or self.done >= self.total:
            self._last = now
            print(f"sweep: {self.done}/{self.total} runs ({self.done / max(self.total, 1):.0%}) "
                  f"in {now - self.t0:.1f} s", file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def _in_process(plan: sweep.Plan, progress: Progress, timeout_s: float):
    t_end = time.perf_counter() + timeout_s
    for task in plan.tasks:
        if time.perf_counter() > t_end:
            raise SweepRunError(f"the sweep did not finish within --timeout {timeout_s:g} s")
        out = sweep.run_task(plan.raw, plan.spec, plan.points, task)
        yield out
        progress.advance(len(task.runs))  # (once its rows are kept: a stop keeps every run it counted)


def _local_cluster(workers: int, connect_timeout_s: float):
    """A local cluster whose processes ignore SIGINT: a terminal's Ctrl-C reaches the whole
    process group, and the sweep (this process) stops them itself, keeping the runs done
    (:func:`execute`), where each worker would otherwise die printing its traceback. They
    inherit the ignored signal (Python keeps an ignored SIGINT at start-up); a Ctrl-C while
    they start is ignored here too. Their logs say only what is critical: a worker still in a
    cancelled task when the cluster closes logs a lost scheduler as an error with its
    traceback, and a run that fails reaches this process as the task's exception anyway."""
    from distributed import LocalCluster

    in_main = threading.current_thread() is threading.main_thread()
    before = signal.signal(signal.SIGINT, signal.SIG_IGN) if in_main else None
    try:
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                            dashboard_address=None, silence_logs=logging.CRITICAL,
                            worker_dashboard_address=None, timeout=connect_timeout_s)
    finally:
        if in_main:
            signal.signal(signal.SIGINT, before)


def _dask(plan: sweep.Plan, progress: Progress, workers: int, scheduler: str | None,
          timeout_s: float, connect_timeout_s: float):
    from distributed import Client, as_completed

    cluster = client = None
    try:
        if scheduler:
            client = Client(scheduler, timeout=connect_timeout_s)
            client.wait_for_workers(1, timeout=connect_timeout_s)
            threads = None
        else:
            cluster = _local_cluster(workers, connect_timeout_s)
            client = Client(cluster, timeout=connect_timeout_s)
            threads = max(1, (os.cpu_count() or 1) // workers)
    except (OSError, TimeoutError) as exc:
        if client is not None:
            client.close(timeout=CLOSE_TIMEOUT_S)
        if cluster is not None:
            cluster.close(timeout=CLOSE_TIMEOUT_S)
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if scheduler and client is not None:
            raise SweepRunError(f"the Dask scheduler at {scheduler} has no workers after "
                                f"{connect_timeout_s:g} s") from exc
        if scheduler:
            raise SweepRunError(f"cannot reach the Dask scheduler at {scheduler} within "
                                f"{connect_timeout_s:g} s: {first}") from exc
        raise SweepRunError(f"cannot start a local Dask cluster of {workers} workers within "
                            f"{connect_timeout_s:g} s: {first}") from exc
    try:
        raw_f = client.scatter(plan.raw, broadcast=True, timeout=connect_timeout_s)
        futs = [client.submit(sweep.run_task, raw_f, plan.spec, plan.points, task, threads, pure=False)
                for task in plan.tasks]
        try:
            for fut in as_completed(futs, timeout=timeout_s):
                out = fut.result(timeout=timeout_s)
                yield out
                progress.advance(len(out[0]))  # (once its rows are kept: a stop keeps every run it counted)
        except TimeoutError as exc:
            raise SweepRunError(f"the sweep did not finish within --timeout {timeout_s:g} s") from exc
        finally:
            client.cancel(futs)
    finally:
        client.close(timeout=CLOSE_TIMEOUT_S)
        if cluster is not None:
            cluster.close(timeout=CLOSE_TIMEOUT_S)


def execute(plan: sweep.Plan, workers: int | None = None, scheduler: str | None = None,
            timeout_s: float = 24 * 3600.0, connect_timeout_s: float = 10.0, stream=None) -> tuple[list[dict], dict]:
    """Run every task; return (metrics per row, in plan.rows order; timing/executor info).

    Stopped by SIGINT (KeyboardInterrupt) or :class:`SweepStopped`: the tasks still out are
    cancelled and the cluster closed, and the rows of the runs not finished are None;
    ``info["stopped"]`` names the signal and counts the runs done (absent otherwise)."""
    workers = (os.cpu_count() or 1) if workers is None else workers
    kind = "scheduler" if scheduler else ("in-process" if workers == 0 else "local-dask")
    progress = Progress(len(plan.rows), stream)
    rows: list[dict | None] = [None] * len(plan.rows)
    busy = 0.0
    stopped: int | None = None
    t0 = time.perf_counter()
    source = (_in_process(plan, progress, timeout_s) if kind == "in-process"
              else _dask(plan, progress, workers, scheduler, timeout_s, connect_timeout_s))
    try:
        try:
            for results, wall in source:
                busy += wall
                for r, m in results:
                    rows[r] = m
        except (KeyboardInterrupt, SweepStopped) as exc:
            stopped = exc.signum if isinstance(exc, SweepStopped) else signal.SIGINT
        finally:
            source.close()  # (a stop between two results: its cancel and close run now)
    except SweepRunError:
        raise
    except Exception as exc:  # a run failed on a worker: one line, the cause kept
        first = str(exc).splitlines()[0] if str(exc) else ""
        if kind == "in-process":  # --workers 0 is for debugging: the run's own traceback too
            traceback.print_exception(exc, file=stream if stream is not None else sys.stderr)
        raise SweepRunError(f"a sweep run failed: {type(exc).__name__}: {first}") from exc
    finally:
        progress.close()
    run_s = time.perf_counter() - t0
    done = sum(r is not None for r in rows)  # (every run but for a stopped sweep)
    info: dict = {"executor": {"kind": kind, "workers": None if scheduler else workers, "scheduler": scheduler},
                  "timing": {"validate_s": plan.validate_s, "run_s": run_s, "task_wall_s_total": busy,
                             "runs": done, "runs_per_s": done / run_s if run_s > 0 else None,
                             "tasks": len(plan.tasks), "groups": len(plan.groups)}}
    if stopped is not None:
        info["stopped"] = {"signal": signal.Signals(stopped).name, "runs_done": done}
        return cast(list[dict], rows), info  # (None where a run did not finish)
    return cast(list[dict], rows), info  # every task filled its rows
