"""The conformance suite of the Vehicle seam (like trio's ``check_*`` stream suites).

``await check_vehicle(make_vehicle)`` flies one delivery with any
:class:`~fleet_controller.core.vehicle.Vehicle` implementation and checks what the agent
runtime relies on: readiness, early commands that move nothing, arming, takeoff, a goto
~500 m away, payload, battery falling in flight and rising on the charger, RTL landing at
home and disarming, telemetry iterators with strictly increasing ``time_s`` that end when
the vehicle closes, no sample of a genuine flight rejected by the sanity checks
(``rejected_samples``), and (given a way to silence the vehicle) heartbeat loss and
unanswered commands.

Every wait has a generous timeout against hangs only; nothing asserts on wall time.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import AbstractAsyncContextManager
from dataclasses import dataclass, field
from typing import Any, TypeVar

from fleet_controller.core.errors import CommandRejected, LinkError, LinkTimeout
from fleet_controller.core.vehicle import LandedState, Vehicle

__all__ = ["CheckReport", "check_vehicle", "distance_m", "offset_m"]

T = TypeVar("T")
_M_PER_DEG = math.radians(1.0) * 6378137.0


def offset_m(lat_deg: float, lon_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
    """The point ``north_m``/``east_m`` away (local flat-earth frame)."""
    return (
        lat_deg + north_m / _M_PER_DEG,
        lon_deg + east_m / (_M_PER_DEG * math.cos(math.radians(lat_deg))),
    )


def distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Horizontal distance between two nearby points (local flat-earth frame)."""
    dn = (lat2 - lat1) * _M_PER_DEG
    de = (lon2 - lon1) * _M_PER_DEG * math.cos(math.radians(lat1))
    return math.hypot(dn, de)


@dataclass(slots=True)
class CheckReport:
    """What :func:`check_vehicle` observed (for extra assertions by the caller)."""

    soc_before_flight: float = math.nan
    soc_at_target: float = math.nan
    soc_landed: float = math.nan
    soc_charged: float = math.nan
    battery_times_s: list[float] = field(default_factory=list)
    position_times_s: list[float] = field(default_factory=list)


class _Failure(AssertionError):
    pass


def _require(cond: bool, what: str) -> None:
    if not cond:
        raise _Failure(what)


async def _first(it: AsyncIterator[T], pred: Callable[[T], bool], timeout_s: float, what: str) -> T:
    """The first item of ``it`` satisfying ``pred`` (closes the iterator)."""
    try:
        async with asyncio.timeout(timeout_s), contextlib.aclosing(it) as items:  # type: ignore[type-var]
            async for item in items:
                if pred(item):
                    return item
    except TimeoutError:
        raise _Failure(f"timed out waiting for {what}") from None
    raise _Failure(f"telemetry ended while waiting for {what}")


async def _until(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    try:
        async with asyncio.timeout(timeout_s):
            while not pred():
                await asyncio.sleep(0.01)
    except TimeoutError:
        raise _Failure(f"timed out waiting for {what}") from None


async def _raises(exc_type: type[BaseException], call: Awaitable[Any], what: str) -> BaseException:
    try:
        await call
    except exc_type as exc:
        return exc
    raise _Failure(f"{what}: expected {exc_type.__name__}")


async def _collect(it: AsyncIterator[Any], out: list[float]) -> None:
    async with contextlib.aclosing(it) as items:  # type: ignore[type-var]
        async for sample in items:
            out.append(sample.time_s)


async def check_vehicle(
    make_vehicle: Callable[[], AbstractAsyncContextManager[Vehicle]],
    *,
    distance_m_: float = 500.0,
    alt_m: float = 10.0,
    payload_kg: float = 2.0,
    arrive_tolerance_m: float = 5.0,
    expect_charging: bool = True,
    silence: Callable[[Vehicle], Any] | None = None,
    timeout_s: float = 60.0,
) -> CheckReport:
    """Fly one delivery with the vehicle ``make_vehicle()`` yields and check the seam.

    Parameters
    ----------
    make_vehicle : callable
        Returns an async context manager yielding an *entered* vehicle, on the ground at
        home, disarmed.
    distance_m_ : float, default 500
        Distance of the goto target (north-east of home).
    alt_m : float, default 10
        Cruise altitude above home.
    payload_kg : float, default 2
        Parcel loaded before the flight and released at the target.
    arrive_tolerance_m : float, default 5
        How close the reported position must come to a target.
    expect_charging : bool, default True
        Check that the SoC rises once landed and disarmed at home (false for SITL,
        which does not charge).
    silence : callable or None
        ``silence(vehicle)`` (sync or async) makes the vehicle stop heartbeats and stop
        answering; then the suite checks ``status.connected`` turns False and a command
        raises LinkTimeout.
    timeout_s : float, default 60
        Upper bound of every wait (against hangs only).

    Returns
    -------
    CheckReport
        SoC values and sample times it saw.
    """
    report = CheckReport()
    async with asyncio.TaskGroup() as tg:
        async with make_vehicle() as v:
            await v.wait_ready(timeout_s)
            home_lat, home_lon, home_alt = v.home
            _require(math.isfinite(home_alt), "home altitude is finite")
            _require(v.battery is not None and v.position is not None, "samples when ready")
            _require(v.status.connected and not v.status.armed, "connected, disarmed at start")
            _require(v.autopilot in ("px4", "ardupilot"), f"autopilot name {v.autopilot!r}")
            _require(dict(v.rejected_samples) == {}, "no implausible samples at start")
            collectors = [
                tg.create_task(_collect(v.battery_samples(), report.battery_times_s)),
                tg.create_task(_collect(v.position_samples(), report.position_times_s)),
            ]
            await _fly(v, report, home_lat, home_lon, distance_m_, alt_m, payload_kg,
                       arrive_tolerance_m, expect_charging, timeout_s)  # fmt: skip
            # a genuine flight has nothing implausible in it (no false alarms)
            _require(dict(v.rejected_samples) == {}, f"no samples rejected: {v.rejected_samples}")
            if silence is not None:
                await _check_silence(v, silence, timeout_s)
        # the vehicle is closed: its telemetry iterators must end by themselves
        try:
            async with asyncio.timeout(timeout_s):
                await asyncio.gather(*collectors)
        except TimeoutError:
            raise _Failure("telemetry iterators did not end when the vehicle closed") from None

    for name, times in (("battery", report.battery_times_s), ("position", report.position_times_s)):
        _require(len(times) >= 3, f"{name} samples arrived during the flight ({len(times)})")
        _require(
            all(b > a for a, b in itertools.pairwise(times)),
            f"{name} time_s strictly increasing",
        )
    return report


async def _fly(
    v: Vehicle,
    report: CheckReport,
    home_lat: float,
    home_lon: float,
    distance: float,
    alt_m: float,
    payload_kg: float,
    tol_m: float,
    expect_charging: bool,
    timeout_s: float,
) -> None:
    # Commands out of order move nothing, refused or not: real PX4 ACKs a take-off while
    # disarmed and real ArduPilot a goto on the ground, and neither leaves the ground.
    for what, coro in (
        ("takeoff while disarmed", v.takeoff(alt_m)),
        ("goto on the ground", v.goto(home_lat, home_lon, alt_m)),
    ):
        try:
            await coro
        except CommandRejected:
            pass
        except LinkError as exc:
            raise _Failure(f"{what}: {type(exc).__name__}: {exc}") from exc
    for _ in range(3):
        p = await _first(v.position_samples(), lambda p: True, timeout_s, "a position sample")
        _require(p.relative_alt_m < 0.5, f"still on the ground after the early commands ({p!r})")
    _require(not v.status.armed, "still disarmed after the early commands")

    await v.load_payload(payload_kg)
    battery = v.battery
    assert battery is not None
    report.soc_before_flight = battery.soc_percent
    await v.arm()
    await _until(lambda: v.status.armed, timeout_s, "armed status")
    await v.takeoff(alt_m)
    await _first(
        v.position_samples(),
        lambda p: abs(p.relative_alt_m - alt_m) < 1.0,
        timeout_s,
        "takeoff altitude",
    )
    lat, lon = offset_m(home_lat, home_lon, distance / math.sqrt(2), distance / math.sqrt(2))
    await v.goto(lat, lon, alt_m)
    await _first(
        v.position_samples(),
        lambda p: (
            distance_m(p.lat_deg, p.lon_deg, lat, lon) < tol_m
            and abs(p.relative_alt_m - alt_m) < 1.0
        ),
        timeout_s,
        "the goto target",
    )
    t_arrived = _latest_time(v)
    at_target = await _first(
        v.battery_samples(), lambda b: b.time_s >= t_arrived, timeout_s, "battery at target"
    )
    report.soc_at_target = at_target.soc_percent
    _require(at_target.soc_percent < report.soc_before_flight, "battery falls while flying")
    await v.release_payload()

    await v.return_to_launch()
    await _until(
        lambda: not v.status.armed and v.status.landed == LandedState.ON_GROUND,
        timeout_s,
        "landed and disarmed after RTL",
    )
    landed = await _first(
        v.position_samples(), lambda p: p.relative_alt_m < 0.5, timeout_s, "on the ground"
    )
    _require(
        distance_m(landed.lat_deg, landed.lon_deg, home_lat, home_lon) < tol_m, "RTL lands at home"
    )
    t_landed = landed.time_s
    after = await _first(
        v.battery_samples(), lambda b: b.time_s >= t_landed, timeout_s, "battery after landing"
    )
    report.soc_landed = after.soc_percent
    _require(after.soc_percent < report.soc_at_target, "battery kept falling on the way back")
    if expect_charging:
        charged = await _first(
            v.battery_samples(),
            lambda b: b.soc_percent > after.soc_percent,
            timeout_s,
            "battery rising on the charger",
        )
        report.soc_charged = charged.soc_percent


def _latest_time(v: Vehicle) -> float:
    p = v.position
    assert p is not None
    return p.time_s


async def _check_silence(v: Vehicle, silence: Callable[[Vehicle], Any], timeout_s: float) -> None:
    result = silence(v)
    if asyncio.iscoroutine(result):
        await result
    await _until(lambda: not v.status.connected, timeout_s, "connected turning False")
    exc = await _raises(LinkError, v.arm(), "arm of a silent vehicle")
    _require(isinstance(exc, LinkTimeout), f"LinkTimeout, got {type(exc).__name__}: {exc}")
