"""What the MAVLink vehicle and the fake share, without importing pymavlink.

:class:`SampleFanout` hands telemetry samples to any number of async iterators; it is
shared by :class:`fleet_controller.mavlink.MavlinkVehicle` and
:class:`fleet_controller.testing.FakeVehicle`. Each ``subscribe()`` gets its own bounded
buffer (the oldest sample is dropped when a slow consumer falls behind, so a stalled agent
never grows memory), and ``close()`` ends every iterator. :func:`command_rejected` builds
the :class:`~fleet_controller.CommandRejected` both raise.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import AsyncIterator, Coroutine
from typing import Any, Generic, TypeVar

from fleet_controller._exceptions import CommandRejected
from fleet_controller.vehicles import BatterySample, PositionSample, VehicleStatus

__all__ = [
    "MAV_RESULT_NAMES",
    "BackgroundTasks",
    "SampleFanout",
    "TelemetryState",
    "command_rejected",
]

MAV_RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}


def command_rejected(what: str, command: int | None, result: int) -> CommandRejected:
    """A CommandRejected naming the refusal, with ``.command`` (MAV_CMD) and ``.result``
    (MAV_RESULT) attributes for callers that branch on them."""
    exc = CommandRejected(f"{what}: {MAV_RESULT_NAMES.get(result, str(result))}")
    exc.command = command  # type: ignore[attr-defined]
    exc.result = result  # type: ignore[attr-defined]
    return exc


T = TypeVar("T")


class _Subscriber(Generic[T]):
    __slots__ = ("buffer", "wakeup")

    def __init__(self, maxlen: int) -> None:
        self.buffer: deque[T] = deque(maxlen=maxlen)
        self.wakeup = asyncio.Event()


class SampleFanout(Generic[T]):
    """Publish samples to every live subscriber; ``close()`` ends them all.

    Parameters
    ----------
    maxlen : int, default 256
        Samples kept per subscriber; older ones are dropped first.
    """

    def __init__(self, maxlen: int = 256) -> None:
        self._maxlen = maxlen
        self._subscribers: set[_Subscriber[T]] = set()
        self._closed = False

    @property
    def closed(self) -> bool:
        """True once :meth:`close` was called."""
        return self._closed

    @property
    def n_subscribers(self) -> int:
        """Iterators currently running (tests check that they clean up)."""
        return len(self._subscribers)

    def publish(self, sample: T) -> None:
        """Hand ``sample`` to every subscriber (no-op once closed)."""
        if self._closed:
            return
        for sub in self._subscribers:
            sub.buffer.append(sample)
            sub.wakeup.set()

    def close(self) -> None:
        """End every iterator once it has drained what it was given."""
        self._closed = True
        for sub in self._subscribers:
            sub.wakeup.set()

    async def subscribe(self) -> AsyncIterator[T]:
        """Every sample published from now on, until :meth:`close`."""
        sub: _Subscriber[T] = _Subscriber(self._maxlen)
        self._subscribers.add(sub)
        try:
            while True:
                while sub.buffer:
                    yield sub.buffer.popleft()
                if self._closed:
                    return
                sub.wakeup.clear()
                await sub.wakeup.wait()
        finally:
            self._subscribers.discard(sub)


class BackgroundTasks:
    """Named background loops in one TaskGroup, owned by an async context manager.

    ``await start({"name": coro, ...})`` in ``__aenter__``, ``await stop(*exc_info)`` in
    ``__aexit__``: the loops are cancelled and awaited, a cancellation of the body is
    passed through, and any other error of the body propagates by itself.
    """

    def __init__(self) -> None:
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task[None]] = []

    @property
    def running(self) -> bool:
        """True between :meth:`start` and :meth:`stop`."""
        return self._tg is not None

    async def start(self, loops: dict[str, Coroutine[Any, Any, None]]) -> None:
        """Enter the TaskGroup and start ``loops`` (name -> coroutine)."""
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        self._tasks = [self._tg.create_task(coro, name=name) for name, coro in loops.items()]

    async def stop(self, *exc_info: object) -> None:
        """Cancel the loops and leave the TaskGroup."""
        for task in self._tasks:
            task.cancel()
        exc_type = exc_info[0] if exc_info else None
        passed = exc_info if exc_type is asyncio.CancelledError else (None, None, None)
        tg, self._tg = self._tg, None
        if tg is not None:
            await tg.__aexit__(*passed)  # type: ignore[arg-type]


class TelemetryState:
    """Latest samples and their iterators: the telemetry half of the Vehicle protocol."""

    def __init__(self) -> None:
        self._battery: BatterySample | None = None
        self._position: PositionSample | None = None
        self._battery_out: SampleFanout[BatterySample] = SampleFanout()
        self._position_out: SampleFanout[PositionSample] = SampleFanout()
        self._status_out: SampleFanout[VehicleStatus] = SampleFanout()
        self._last_status: VehicleStatus | None = None

    @property
    def battery(self) -> BatterySample | None:
        """The latest battery sample."""
        return self._battery

    @property
    def position(self) -> PositionSample | None:
        """The latest position sample."""
        return self._position

    @property
    def status(self) -> VehicleStatus:  # pragma: no cover - overridden
        """The latest status."""
        raise NotImplementedError

    def battery_samples(self) -> AsyncIterator[BatterySample]:
        """Every new battery sample (strictly increasing ``time_s``) until the vehicle closes."""
        return self._battery_out.subscribe()

    def position_samples(self) -> AsyncIterator[PositionSample]:
        """Every new position sample (strictly increasing ``time_s``) until the vehicle closes."""
        return self._position_out.subscribe()

    def status_updates(self) -> AsyncIterator[VehicleStatus]:
        """Every change of :attr:`status` (e.g. ``connected`` dropping) until closed.

        An extension of the Vehicle protocol (proposed for it).
        """
        return self._status_out.subscribe()

    def _publish_position(self, sample: PositionSample) -> bool:
        """Keep and publish ``sample`` unless it is not newer than the latest one."""
        if self._position is not None and sample.time_s <= self._position.time_s:
            return False
        self._position = sample
        self._position_out.publish(sample)
        return True

    def _publish_battery_sample(self, sample: BatterySample) -> bool:
        """Keep and publish ``sample`` unless it is not newer than the latest one."""
        if self._battery is not None and sample.time_s <= self._battery.time_s:
            return False
        self._battery = sample
        self._battery_out.publish(sample)
        return True

    def _status_changed(self) -> None:
        status = self.status
        if status != self._last_status:
            self._last_status = status
            self._status_out.publish(status)

    def _close_telemetry(self) -> None:
        for fanout in (self._battery_out, self._position_out, self._status_out):
            fanout.close()
