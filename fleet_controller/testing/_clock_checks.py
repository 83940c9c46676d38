"""The Clock conformance suite: what every :class:`~fleet_controller.runtime.clock.Clock` does.

``check_clock(make_clock)`` runs each check on a fresh clock inside the event loop the
clock needs (``run``: ``asyncio.run`` by default, ``VirtualClock.run`` for a virtual one)
and raises ``AssertionError`` naming the check that failed. It asserts order and
progress, never how long anything took in real time.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable, Coroutine
from typing import Any

from fleet_controller.runtime.clock import Clock

__all__ = ["check_clock"]

MakeClock = Callable[[], Clock]
Run = Callable[[Coroutine[Any, Any, None]], Any]

#: Sim seconds the checks sleep for, in wall seconds of the clock (kept small for real clocks).
_WALL_S = 0.02


async def _speedup_is_a_positive_number(clock: Clock) -> None:
    s = clock.speedup
    assert isinstance(s, float) and math.isfinite(s) and s > 0, f"speedup {s!r}"


async def _now_never_goes_back(clock: Clock) -> None:
    last = clock.now()
    for _ in range(200):
        t = clock.now()
        assert t >= last, f"now() went from {last!r} back to {t!r}"
        last = t
    await asyncio.sleep(0)
    assert clock.now() >= last


async def _sleep_until_reaches_its_time(clock: Clock) -> None:
    target = clock.now() + _WALL_S * clock.speedup
    await clock.sleep_until(target)
    assert clock.now() >= target, f"woke at {clock.now()!r} before {target!r}"


async def _sleep_until_the_past_returns(clock: Clock) -> None:
    now = clock.now()
    await asyncio.wait_for(clock.sleep_until(now - 1e6), _WALL_S * 50)
    await asyncio.wait_for(clock.sleep_until(now), _WALL_S * 50)


async def _sleepers_wake_in_order(clock: Clock) -> None:
    order: list[int] = []
    base = clock.now()

    async def sleeper(k: int) -> None:
        await clock.sleep_until(base + (k + 1) * _WALL_S * clock.speedup / 4)
        order.append(k)

    await asyncio.gather(*(sleeper(k) for k in (3, 0, 2, 1)))
    assert order == [0, 1, 2, 3], f"woke in order {order}"


async def _asyncio_timers_follow_the_speedup(clock: Clock) -> None:
    before = clock.now()
    await asyncio.sleep(_WALL_S)
    moved = clock.now() - before
    assert moved >= _WALL_S * clock.speedup * (1 - 1e-3), (
        f"{_WALL_S} s of asyncio.sleep moved sim time by {moved!r} (speedup {clock.speedup})"
    )


async def _sleep_until_can_be_cancelled(clock: Clock) -> None:
    task = asyncio.create_task(clock.sleep_until(clock.now() + 1e9))
    await asyncio.sleep(0)
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    assert task.cancelled(), "sleep_until swallowed its cancellation"


CHECKS = (
    _speedup_is_a_positive_number,
    _now_never_goes_back,
    _sleep_until_reaches_its_time,
    _sleep_until_the_past_returns,
    _sleepers_wake_in_order,
    _asyncio_timers_follow_the_speedup,
    _sleep_until_can_be_cancelled,
)


def check_clock(make_clock: MakeClock, *, run: Callable[[Clock], Run] | None = None) -> None:
    """Run the Clock conformance suite.

    Args:
        make_clock: Returns a fresh clock for each check.
        run: Given the clock, the function that runs a coroutine in the loop it needs
            (default: ``clock.run`` if the clock has one, else ``asyncio.run``).

    Raises:
        AssertionError: a check failed; the message starts with the check's name.
    """
    for check in CHECKS:
        name = check.__name__.lstrip("_")
        clock = make_clock()
        runner = run(clock) if run is not None else getattr(clock, "run", asyncio.run)
        try:
            runner(check(clock))
        except AssertionError as exc:
            raise AssertionError(f"check_clock {name}: {exc}") from exc
        except TimeoutError:
            raise AssertionError(f"check_clock {name}: timed out") from None
