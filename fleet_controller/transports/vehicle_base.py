"""What the MAVLink vehicle, the MAVSDK vehicle and the fake share, without importing
pymavlink.

:class:`SampleFanout` hands telemetry samples to any number of async iterators; it is
shared by :class:`fleet_controller.transports.mavlink.MavlinkVehicle` and
:class:`fleet_controller.testing.FakeVehicle`. Each ``subscribe()`` gets its own bounded
buffer (the oldest sample is dropped when a slow consumer falls behind, so a stalled agent
never grows memory), and ``close()`` ends every iterator. :func:`command_rejected` builds
the :class:`~fleet_controller.CommandRejected` both raise.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import AsyncIterator, Coroutine
from typing import Any, Generic, TypeVar

from fleet_controller.core.errors import CommandRejected, LinkError
from fleet_controller.core.vehicle import BatterySample, PositionSample, VehicleStatus

__all__ = [
    "MAV_RESULT_NAMES",
    "BackgroundTasks",
    "SampleFanout",
    "TelemetryState",
    "VehicleTime",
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
        self._home: tuple[float, float, float] | None = None  # set by the subclass

    @property
    def home(self) -> tuple[float, float, float]:
        """``(lat_deg, lon_deg, alt_amsl_m)`` of home (known after ``wait_ready``)."""
        if self._home is None:
            who = getattr(self, "sysid", None)
            raise LinkError(f"sysid {who}: home position not known yet (wait_ready)")
        return self._home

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


class VehicleTime:
    """time_boot_ms (uint32, wraps every 49.7 days) -> monotonic vehicle seconds, checked.

    :meth:`seconds` returns None for a stamp that cannot be the vehicle's; the reason is in
    :attr:`rejected`. A frame is never received before it is sent, so for a vehicle whose
    clock runs ``speedup`` times the wall clock, ``vehicle time - speedup x wall time of
    arrival`` (its *lead*) never exceeds the lead of the least delayed frame so far; a
    stamp whose lead is more than a slack (``max_jump_s`` plus one wall second of vehicle
    time) above the best lead seen is a jump ahead (``time_jump``). The best lead ratchets
    up with every accepted stamp, so a vehicle clock that runs a little faster than
    ``speedup`` is followed. A stamp more than the slack behind the latest is
    ``time_backwards``. ``switch_after`` consecutive rejected stamps that agree with each
    other, with no good stamp in between, are a new timeline (the vehicle rebooted, or its
    clock was reset): it is adopted with an offset that keeps the returned times
    monotonic. After :meth:`expect_new_timeline` (a heartbeat gap) the first stamp that
    would be rejected is adopted at once.
    """

    __slots__ = (
        "_cand",
        "_last_raw",
        "_last_wall",
        "_lead",
        "_lenient",
        "_offset_ms",
        "_shift_s",
        "_switch_after",
        "max_jump_s",
        "rejected",
        "speedup",
    )

    def __init__(self, *, speedup: float = 1.0, max_jump_s: float = 60.0, switch_after: int = 5):
        self._last_raw: int | None = None
        self._last_wall = 0.0
        self._offset_ms = 0
        self._shift_s = 0.0
        self._cand: list[Any] | None = None  # [first_raw, last_raw, count, last_wall]
        self._switch_after = switch_after
        self._lenient = False
        self._lead = -math.inf
        self.speedup = speedup
        self.max_jump_s = max_jump_s
        self.rejected: str | None = None

    def _now(self, raw_ms: int) -> float:
        return (raw_ms + self._offset_ms) / 1000.0 + self._shift_s

    @property
    def _slack_s(self) -> float:
        return self.max_jump_s + self.speedup

    def _allowed_ahead_s(self, wall_s: float, since_wall: float) -> float:
        return max(0.0, wall_s - since_wall) * 2.0 * self.speedup + self._slack_s

    def expect_new_timeline(self) -> None:
        """Adopt the next stamp that does not fit as a new timeline (after a reboot)."""
        self._lenient = True

    def seconds(self, raw_ms: int, wall_s: float | None = None) -> float | None:
        """Vehicle seconds of ``raw_ms`` (None: rejected, see :attr:`rejected`).

        A slightly older stamp (reordering) maps below the latest one; the caller drops
        samples that are not newer.
        """
        wall = time.monotonic() if wall_s is None else wall_s
        self.rejected = None
        last = self._last_raw
        if last is None:
            self._last_raw, self._last_wall = raw_ms, wall
            self._lead = self._now(raw_ms) - wall * self.speedup
            return self._now(raw_ms)
        d = raw_ms - last
        offset = self._offset_ms
        if d < -(2**31):  # wrapped forward
            d += 2**32
            offset += 2**32
        elif d > 2**31:  # a straggler from before the wrap
            d -= 2**32
            offset -= 2**32
        t = (raw_ms + offset) / 1000.0 + self._shift_s
        lead = t - wall * self.speedup
        if lead > self._lead + self._slack_s:
            return self._reject("time_jump", raw_ms, wall)
        if -d / 1000.0 > self._slack_s:
            return self._reject("time_backwards", raw_ms, wall)
        self._cand = None
        self._lenient = False
        self._lead = max(self._lead, lead)
        if d > 0:
            self._offset_ms = offset
            self._last_raw, self._last_wall = raw_ms, wall
        return t

    def _reject(self, reason: str, raw_ms: int, wall: float) -> float | None:
        cand = self._cand
        if (
            cand is not None
            and 0 < (raw_ms - cand[1]) % 2**32 < 2**31
            and (raw_ms - cand[1]) % 2**32 / 1000.0 <= self._allowed_ahead_s(wall, cand[3])
        ):
            cand[1], cand[3] = raw_ms, wall
            cand[2] += 1
        else:
            cand = self._cand = [raw_ms, raw_ms, 1, wall]
        if cand[2] >= self._switch_after or self._lenient:
            self._adopt(raw_ms, wall)
            return self._now(raw_ms)
        self.rejected = reason
        return None

    def _adopt(self, raw_ms: int, wall: float) -> None:
        """Continue from ``raw_ms`` as a new timeline, later than anything returned."""
        latest = self.latest_s
        assert latest is not None
        elapsed = max(0.0, wall - self._last_wall) * self.speedup
        self._offset_ms = 0
        self._shift_s = latest + max(elapsed, 1e-3) - raw_ms / 1000.0
        self._last_raw, self._last_wall = raw_ms, wall
        self._lead = self._now(raw_ms) - wall * self.speedup
        self._cand = None
        self._lenient = False

    @property
    def latest_s(self) -> float | None:
        """The newest vehicle time accepted."""
        return None if self._last_raw is None else self._now(self._last_raw)
