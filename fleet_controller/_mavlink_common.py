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
from collections.abc import AsyncIterator
from typing import Generic, TypeVar

from fleet_controller._exceptions import CommandRejected

__all__ = ["MAV_RESULT_NAMES", "SampleFanout", "command_rejected"]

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
