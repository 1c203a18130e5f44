"""Helpers for the ground-station tests: preloaded in-memory sources and waiting in Pilot."""

from __future__ import annotations

import asyncio
import contextlib
import time

from groundstation.source import MemorySource
from groundstation.synthetic import SyntheticFleet

T0 = 1_700_000_000.0  # the in-memory source's frozen clock (UNIX s)


def loaded_source(n: int = 3, seconds: float = 5.0, silent_after: dict | None = None, clock=None,
                  fleet: SyntheticFleet | None = None) -> tuple[MemorySource, SyntheticFleet, int]:
    """A MemorySource holding ``seconds`` of ``n`` synthetic vehicles, the last sample at the
    source's clock T0. ``silent_after``: sysid -> simulated time after which it says nothing."""
    src = MemorySource(T0, clock=clock)
    fleet = fleet or SyntheticFleet(n)
    count = 0
    steps = int(round(seconds * fleet.rate_hz))
    for k in range(steps + 1):
        t = k / fleet.rate_hz
        fleet.silent = {s for s, ts in (silent_after or {}).items() if t > ts}
        msgs = fleet.messages_at(t)
        src.push_many([(T0 - seconds + t, m) for m in msgs])
        count += len(msgs)
    fleet.silent = set()
    return src, fleet, count


async def wait_until(pilot, cond, timeout_s: float = 5.0, what: str = "condition") -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await pilot.pause(0.02)


async def settle(pilot, app, messages: int) -> None:
    """Wait until the app has ingested ``messages`` messages, then redraw."""
    await wait_until(pilot, lambda: app.model.messages >= messages, what=f"{messages} messages ingested")
    app.refresh_views()
    await pilot.pause()
    await asyncio.sleep(0)


@contextlib.asynccontextmanager
async def settled(app, messages: int, size: tuple[int, int]):
    """``app`` running headless at ``size`` with its first ``messages`` ingested and drawn
    (:func:`settle`); yields its Pilot."""
    async with app.run_test(size=size) as pilot:
        await settle(pilot, app, messages)
        yield pilot


def run_async(fn):
    """Run an ``async def`` test with asyncio.run (the project has no asyncio pytest plugin)."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        return asyncio.run(fn(*args, **kwargs))

    return wrapper
