"""The Clock seam: sim time in seconds since the start of the operation period.

Implementations (each passes :func:`fleet_controller.testing.check_clock`):

- :class:`ScaledClock`: sim time runs ``speedup`` times faster than a wall clock
  (``time.monotonic`` in one process, ``time.time`` for clocks shared across processes).
  ``fleet run`` runs the embedded emulator on one ScaledClock from before the vehicles
  boot, and the controller on :meth:`ScaledClock.since` of it: the same clock, read from
  the instant the fleet was ready (as a real autopilot's boot time differs from a ground
  station's), so vehicles and controller never drift apart.
- :class:`PacedClock`: a ScaledClock that does not count the wall time its process was
  behind (descheduled, or its event loop backlogged): sim time never jumps by more than
  ``max_jump_s`` past the last beat of its pacer, so vehicles and controller in one
  process see the same sim-time gaps on a loaded machine as on an idle one, and the run
  takes longer instead. ArduPilot's and PX4's lockstep SITL do the same: a requested
  speedup the machine cannot give is not given. ``fleet run`` with the embedded emulator
  runs on one, and says when it fell behind.
- :class:`VirtualClock`: for tests, like trio's ``MockClock`` with autojump: an event loop
  whose time is virtual and jumps straight to the next timer whenever every task is
  waiting, so an hour of sim time with in-memory vehicles and bus runs in milliseconds,
  deterministically. Every asyncio timer (``asyncio.sleep``, ``wait_for``, ``timeout``) in
  that loop runs on the virtual time too. With real sockets, give it an
  ``autojump_threshold_s`` so that datagrams in flight are waited for before jumping.

What the runtime needs from a clock is :class:`Clock`: ``now()``, ``sleep_until(t)`` and
``speedup`` (sim seconds per wall second, to turn wall-clock budgets such as a bid window
into sim time and back).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import selectors
import time
from collections.abc import AsyncIterator, Callable, Coroutine
from typing import Any, Protocol, TypeVar

__all__ = ["Clock", "ClockView", "PacedClock", "ScaledClock", "VirtualClock"]

T = TypeVar("T")

log = logging.getLogger("fleet_controller.runtime")


class Clock(Protocol):
    """What the runtime needs from time."""

    #: Sim seconds per wall second (> 0).
    speedup: float

    def now(self) -> float:  # pragma: no cover - protocol
        """Sim seconds since the start of the operation period."""
        ...

    async def sleep_until(self, t_s: float) -> None:  # pragma: no cover - protocol
        """Return once ``now() >= t_s``."""
        ...


def _check_speedup(speedup: object) -> float:
    if isinstance(speedup, bool) or not isinstance(speedup, int | float):
        raise ValueError(f"speedup must be a finite number > 0, got {speedup!r}")
    if not (math.isfinite(speedup) and speedup > 0):
        raise ValueError(f"speedup must be a finite number > 0, got {speedup!r}")
    return float(speedup)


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
        self.speedup = _check_speedup(speedup)
        self.time_fn = time_fn
        self.origin = time_fn() if origin is None else float(origin)
        self.offset_s = float(offset_s)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(speedup={self.speedup:g}, now={self.now():.1f})"

    def now(self) -> float:
        """Sim seconds."""
        return (self.time_fn() - self.origin) * self.speedup + self.offset_s

    def wall_delay(self, t_s: float) -> float:
        """Wall seconds until sim time ``t_s`` (0 if passed)."""
        return max(0.0, (t_s - self.now()) / self.speedup)

    def shift(self, delta_s: float) -> None:
        """Move sim time by ``delta_s`` (align with another process's clock)."""
        self.offset_s += float(delta_s)

    async def sleep_until(self, t_s: float) -> None:
        """Sleep until sim time ``t_s``."""
        while True:
            delay = self.wall_delay(t_s)
            if delay <= 0.0:
                return
            await asyncio.sleep(delay)

    def since(self, epoch_s: float) -> ClockView:
        """This clock read from sim time ``epoch_s``: its ``now()`` is ``self.now() - epoch_s``.

        A view, not a copy: it has no time of its own, so :meth:`shift` or ``offset_s`` of
        either moves both.
        """
        return ClockView(self, epoch_s)


class ClockView:
    """A :class:`ScaledClock` seen from another epoch (see :meth:`ScaledClock.since`).

    ``now()`` is ``base.now() - epoch_s``; speedup, wall time and shifts are the base's.
    """

    __slots__ = ("base", "epoch_s")

    def __init__(self, base: ScaledClock, epoch_s: float) -> None:
        if isinstance(epoch_s, bool) or not isinstance(epoch_s, int | float):
            raise ValueError(f"epoch_s must be a finite number, got {epoch_s!r}")
        if not math.isfinite(epoch_s):
            raise ValueError(f"epoch_s must be a finite number, got {epoch_s!r}")
        self.base = base
        self.epoch_s = float(epoch_s)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.base!r}, epoch_s={self.epoch_s:.1f})"

    @property
    def speedup(self) -> float:
        """Sim seconds per wall second: the base's."""
        return self.base.speedup

    @property
    def time_fn(self) -> Callable[[], float]:
        """The base's wall clock."""
        return self.base.time_fn

    @property
    def offset_s(self) -> float:
        """Sim time of this view at the base's origin."""
        return self.base.offset_s - self.epoch_s

    @offset_s.setter
    def offset_s(self, value: float) -> None:
        self.base.offset_s = float(value) + self.epoch_s

    def now(self) -> float:
        """Sim seconds since the epoch."""
        return self.base.now() - self.epoch_s

    def wall_delay(self, t_s: float) -> float:
        """Wall seconds until this view's sim time ``t_s`` (0 if passed)."""
        return self.base.wall_delay(t_s + self.epoch_s)

    def shift(self, delta_s: float) -> None:
        """Move sim time by ``delta_s``: the base's, so every view of it moves."""
        self.base.shift(delta_s)

    def since(self, epoch_s: float) -> ClockView:
        """This view read from its own sim time ``epoch_s``."""
        return ClockView(self.base, self.epoch_s + float(epoch_s))

    async def sleep_until(self, t_s: float) -> None:
        """Sleep until this view's sim time ``t_s``."""
        await self.base.sleep_until(t_s + self.epoch_s)


class PacedClock(ScaledClock):
    """A :class:`ScaledClock` that holds sim time back while its process is behind.

    While :meth:`pacing` runs, a pacer task beats every ``max_jump_s / 2`` sim seconds
    (of wall time at ``speedup``), and ``now()`` never runs more than ``max_jump_s`` sim
    seconds past the last beat. When the pacer is late (the process was descheduled, or
    the event loop had a backlog of callbacks, or a long synchronous step ran), the wall
    time beyond that is not counted (:attr:`held_s`): the speedup the machine could not
    give is not given, instead of every task seeing sim time jump. Readings are monotonic.
    Outside :meth:`pacing` it is a plain ScaledClock (but for what it held back).

    Processes that must share one sim time (one ``origin`` on ``time.time``) share
    ``shared_held``, a ``multiprocessing.Value("d")``: what any one of them holds back,
    all of them do (each, monotonic, stands still until the held time has passed).

    Parameters
    ----------
    speedup : float
        Requested sim seconds per wall second (> 0).
    max_jump_s : float, default 2
        The most sim time that passes with the process behind (> 0). The pacer's period
        is half of it in wall time (at least 1 ms).
    shared_held : multiprocessing.Value, optional
        Wall seconds held back, shared by every process on this clock.
    origin, offset_s, time_fn
        As for :class:`ScaledClock`.
    """

    def __init__(
        self,
        speedup: float = 1.0,
        *,
        max_jump_s: float = 2.0,
        shared_held: Any = None,
        origin: float | None = None,
        offset_s: float = 0.0,
        time_fn: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(speedup, origin=origin, offset_s=offset_s, time_fn=time_fn)
        if isinstance(max_jump_s, bool) or not isinstance(max_jump_s, int | float):
            raise ValueError(f"max_jump_s must be a finite number > 0, got {max_jump_s!r}")
        if not (math.isfinite(max_jump_s) and max_jump_s > 0):
            raise ValueError(f"max_jump_s must be a finite number > 0, got {max_jump_s!r}")
        if shared_held is not None and not (
            hasattr(shared_held, "value") and callable(getattr(shared_held, "get_lock", None))
        ):
            raise ValueError(
                f"shared_held must be a multiprocessing.Value('d'), got {shared_held!r}"
            )
        self.max_jump_s = float(max_jump_s)
        #: Wall seconds between beats, and the most wall time one gap counts for.
        self.beat_wall_s = max(0.001, self.max_jump_s / self.speedup / 2.0)
        self._cap_wall_s = 2.0 * self.beat_wall_s
        self._shared = shared_held
        self._held = 0.0  # without shared_held
        #: What the warning of a run that fell behind suggests (see :meth:`pacing`).
        self.remedy = "a lower --speedup keeps up"
        #: How many of this process's beats found it behind.
        self.late_beats = 0
        self._beat_w = self.origin  # wall time of the last beat
        self._last = -math.inf  # the latest reading: readings never go back
        self._pacing = False

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(speedup={self.speedup:g}, now={self.now():.1f}, "
            f"held_s={self.held_s:.3f})"
        )

    @property
    def held_s(self) -> float:
        """Wall seconds not counted because the process (or one sharing it) was behind."""
        return float(self._shared.value) if self._shared is not None else self._held

    def now(self) -> float:
        """Sim seconds: at most ``max_jump_s`` past the last beat while pacing."""
        w = self.time_fn()
        if self._pacing and w - self._beat_w > self._cap_wall_s:
            w = self._beat_w + self._cap_wall_s
        t = (w - self.origin - self.held_s) * self.speedup + self.offset_s
        if t < self._last:
            return self._last
        self._last = t
        return t

    def shift(self, delta_s: float) -> None:
        """Move sim time by ``delta_s`` (readings after a shift back start from there)."""
        super().shift(delta_s)
        self._last += float(delta_s)

    def beat(self) -> None:
        """The pacer's beat: wall time past the cap since the last beat is not counted."""
        w = self.time_fn()
        gap = w - self._beat_w
        if self._pacing and gap > self._cap_wall_s:
            excess = gap - self._cap_wall_s
            if self._shared is None:
                self._held += excess
            else:
                with self._shared.get_lock():
                    self._shared.value += excess
            self.late_beats += 1
        self._beat_w = w

    @property
    def achieved_speedup(self) -> float:
        """Sim seconds per wall second since ``origin`` (``speedup`` if none passed)."""
        wall = self.time_fn() - self.origin
        return self.speedup if wall <= 0 else self.speedup * (wall - self.held_s) / wall

    @contextlib.asynccontextmanager
    async def pacing(self) -> AsyncIterator[PacedClock]:
        """Run the pacer in the current event loop for the duration of the block."""
        if self._pacing:
            raise RuntimeError(f"{self!r} is already pacing")
        self.beat()
        self._pacing = True
        start_w, start_held = self.time_fn(), self.held_s

        async def pace() -> None:
            while True:
                await asyncio.sleep(self.beat_wall_s)
                self.beat()

        task = asyncio.get_running_loop().create_task(pace(), name="clock pacer")
        try:
            yield self
        finally:
            task.cancel()  # not awaited: the block may be on its way out of a cancellation
            self.beat()
            self._pacing = False
            wall, held = self.time_fn() - start_w, self.held_s - start_held
            if wall > 0 and held > 0.05 * wall:
                log.warning(
                    "the process fell behind: sim time ran at %.0fx, not the %gx asked for "
                    "(held back %.1f s of %.1f s); %s",
                    self.speedup * (wall - held) / wall,
                    self.speedup,
                    held,
                    wall,
                    self.remedy,
                )


class _AutojumpSelector(selectors.DefaultSelector):
    """A selector that turns an idle wait into a jump of the virtual loop time."""

    def __init__(self, clock: VirtualClock) -> None:
        super().__init__()
        self._clock = clock

    def select(self, timeout: float | None = None) -> list[tuple[Any, int]]:
        threshold = self._clock.autojump_threshold_s
        if timeout is not None and timeout <= 0:
            return super().select(0)
        # Wait for real I/O for at most the threshold (0: just poll), then jump.
        real = threshold if timeout is None else min(timeout, threshold)
        events = super().select(real)
        if events:
            return events
        if timeout is None:
            if threshold > 0:
                return events  # nothing scheduled: keep waiting for I/O, threshold by threshold
            return super().select(None)  # nothing will ever happen in virtual time
        self._clock.advance(timeout)
        return events


class VirtualClock(ScaledClock):
    """Sim time on a virtual event-loop clock that jumps over idle waits (tests).

    Run a coroutine with :meth:`run` (or create the loop with :meth:`new_event_loop`). The
    loop's ``time()`` is virtual: it starts at 0 and only moves when every task is waiting
    for a timer, then straight to the earliest one, so the outcome does not depend on the
    machine's speed. ``speedup`` maps virtual wall seconds to sim seconds as for
    :class:`ScaledClock`.

    Parameters
    ----------
    speedup : float, default 1
        Sim seconds per (virtual) wall second.
    autojump_threshold_s : float, default 0
        Real seconds to wait for I/O before jumping (0 for purely in-memory tests; e.g.
        0.05 when real sockets are in play).
    """

    def __init__(self, speedup: float = 1.0, *, autojump_threshold_s: float = 0.0) -> None:
        if not (math.isfinite(autojump_threshold_s) and autojump_threshold_s >= 0):
            raise ValueError(
                f"autojump_threshold_s must be a finite number >= 0, got {autojump_threshold_s!r}"
            )
        self.autojump_threshold_s = float(autojump_threshold_s)
        self._virtual_s = 0.0
        self.jumps = 0
        super().__init__(speedup, origin=0.0, time_fn=self._loop_time)

    def _loop_time(self) -> float:
        return self._virtual_s

    def advance(self, wall_s: float) -> None:
        """Move the virtual wall clock forward by ``wall_s`` seconds (>= 0)."""
        if not (math.isfinite(wall_s) and wall_s >= 0):
            raise ValueError(f"advance wants a finite number of seconds >= 0, got {wall_s!r}")
        self._virtual_s += wall_s
        self.jumps += 1

    def new_event_loop(self) -> asyncio.AbstractEventLoop:
        """An event loop whose ``time()`` is this clock's virtual wall time."""
        clock = self

        class _VirtualLoop(asyncio.SelectorEventLoop):
            def time(self) -> float:
                return clock._virtual_s

        return _VirtualLoop(_AutojumpSelector(self))

    def run(self, coro: Coroutine[Any, Any, T]) -> T:
        """Run ``coro`` to completion on a new virtual-time loop."""
        with asyncio.Runner(loop_factory=self.new_event_loop) as runner:
            return runner.run(coro)
