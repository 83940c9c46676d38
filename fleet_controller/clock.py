"""The Clock seam: sim time in seconds since the start of the operation period.

The fast simulator keeps its own virtual time; the asyncio runtime uses a
:class:`ScaledClock` (sim time runs ``speedup`` times faster than the wall clock), which
the embedded emulator shares so that vehicles and controller agree on "now".
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from typing import Protocol

__all__ = ["Clock", "ScaledClock"]


class Clock(Protocol):
    """What the runtime needs from time."""

    speedup: float

    def now(self) -> float:  # pragma: no cover - protocol
        """Sim seconds since the start of the operation period."""
        ...

    async def sleep_until(self, t_s: float) -> None:  # pragma: no cover - protocol
        """Return once ``now() >= t_s``."""
        ...


class ScaledClock:
    """Sim time = ``speedup`` x (wall time since ``origin``) + ``offset_s``.

    Parameters
    ----------
    speedup : float
        Sim seconds per wall second (> 0).
    origin : float, optional
        Reading of ``time_fn`` at sim time ``offset_s``; default: now.
    offset_s : float, default 0
        Sim time at ``origin`` (e.g. where a restarted FC resumes).
    time_fn : callable, default ``time.monotonic``
        The wall clock; ``time.time`` for clocks shared across processes.
    """

    def __init__(
        self,
        speedup: float = 1.0,
        *,
        origin: float | None = None,
        offset_s: float = 0.0,
        time_fn: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (isinstance(speedup, int | float) and math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup must be a finite number > 0, got {speedup!r}")
        self.speedup = float(speedup)
        self.time_fn = time_fn
        self.origin = time_fn() if origin is None else float(origin)
        self.offset_s = float(offset_s)

    def __repr__(self) -> str:
        return f"ScaledClock(speedup={self.speedup:g}, now={self.now():.1f})"

    def now(self) -> float:
        """Sim seconds."""
        return (self.time_fn() - self.origin) * self.speedup + self.offset_s

    def wall_delay(self, t_s: float) -> float:
        """Wall seconds until sim time ``t_s`` (0 if passed)."""
        return max(0.0, (t_s - self.now()) / self.speedup)

    async def sleep_until(self, t_s: float) -> None:
        """Sleep until sim time ``t_s``."""
        while True:
            delay = self.wall_delay(t_s)
            if delay <= 0.0:
                return
            await asyncio.sleep(delay)
