"""What the command-line programs (``sim-bridge``, ``companion``, ``groundstation``) share:
the argparse parser and the edge that maps the error taxonomy to exit statuses.

:func:`run_command` calls a command and turns a :class:`~flightcore.errors.UsageError`
into one line ``PROG: error: MESSAGE`` and exit 2, a :class:`~flightcore.errors.RunError`
into the same line and exit 1 (flightcore/errors.py lists both families). Nothing else is
caught: an internal error exits 1 with its traceback, so a bug never passes for a usage
error. :class:`Parser` is argparse's parser with its own format and exit 2.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from typing import Callable, NoReturn

from flightcore.errors import EXIT_FAIL, EXIT_OK, EXIT_USAGE, QuadformationError, exit_status

__all__ = ["EXIT_FAIL", "EXIT_OK", "EXIT_USAGE", "Parser", "error_line", "leave", "run_command"]

class Parser(argparse.ArgumentParser):
    """argparse's parser; a bad flag exits 2 with argparse's usage line and message."""

    def error(self, message: str) -> NoReturn:
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def error_line(prog: str, message: object) -> None:
    """``PROG: error: MESSAGE`` on stderr, flushed (a parent process may be reading it)."""
    print(f"{prog}: error: {message}", file=sys.stderr, flush=True)


def run_command(prog: str, command: Callable[..., int], *args) -> int:
    """``command(*args)``; our usage errors exit 2 and run failures 1, with one line each."""
    try:
        return command(*args)
    except QuadformationError as exc:
        status = exit_status(exc)
        if status is None:  # neither kind: a bug in how the error was declared
            raise
        error_line(prog, exc)
        return status


def leave(status: int | None) -> NoReturn:
    """End this process with ``status`` now: flush the logs and the standard streams, then
    ``os._exit``, without Python's teardown of the interpreter.

    That teardown costs a process that has loaded the compiled law 0.2-0.3 s of CPU
    (destroying numba's and llvmlite's objects, module by module), and a fleet's processes
    pay it together when a run stops (20 companions: about 3 s of the stop on two cores).
    Only for the entry points of processes that have closed their files and links and
    stopped what they started when their command returns: the companion, the bridge
    (``sim-bridge serve``), ``sim-bridge batch`` and ``sim-bridge up`` (its exit handlers
    only back up its own stop, for a return that never comes). ``sweep`` may hold a Dask
    cluster and the others need no speed here: they end the normal way. So does a process run under
    a profiler or a tracer (``python -m cProfile -o ...``, coverage), which writes its
    results at the interpreter's exit."""
    if sys.getprofile() is not None or sys.gettrace() is not None:
        sys.exit(status)
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more to say on it
            pass
    os._exit(EXIT_OK if status is None else int(status))
