"""Helpers for the tests that fly real SITL (``-m sitl``): a launcher running in a thread of
its own and a blocking pymavlink ground station that keeps the copter's sim time."""

from __future__ import annotations

import asyncio
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import pytest

os.environ.setdefault("MAVLINK20", "1")  # for pymavlink.mavutil in these tests only

from fleet_controller.core.vehicle import LandedState, Waypoint
from fleet_controller.sitl import SitlConfig, SitlFleet, find_binary, port_free, ports_of
from fleet_controller.testing import distance_m, offset_m
from fleet_controller.transports.mavlink import LinkConfig, MavlinkVehicle

ACCEPTED, TEMP, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
NAN = float("nan")
#: what PX4's offboard link streams unprompted that these tests do not read
PX4_NOISE = (4, 29, 30, 31, 32, 36, 42, 74, 83, 85, 105, 111, 132, 141, 230, 241, 331, 436,
             12901, 12902)  # fmt: skip


def binary_or_skip(autopilot: str) -> str:
    """The SITL binary from ``$ARDUCOPTER`` / ``$PX4_SITL``; skip the test without one."""
    var = "ARDUCOPTER" if autopilot == "ardupilot" else "PX4_SITL"
    if not os.environ.get(var):
        pytest.skip(f"${var} is not set (path to the {autopilot} SITL binary)")
    binary = find_binary(autopilot)
    if binary is None:
        pytest.skip(f"${var}={os.environ[var]!r} is not an executable file")
    return binary


def free_instances(autopilot: str, n: int) -> int:
    """The first instance >= 5 (PX4 >= 5, <= 9) whose ports are all free, else skip.

    Each pytest-xdist worker searches a block of its own: two workers probing at the same
    moment both found instance 5 free, and one SITL then failed to bind SERIAL0 ("bind
    failed on port 5810"). ArduPilot: gw0 from 5, gw1 from 105, ... PX4 has only instances
    0-9 with an offboard port of their own (14540 + N; above 9 all send to 14549), so its
    5-9 are shared out: with 2 workers gw0 has 5-6 and gw1 7-9.
    """
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw")
    w = int(worker) if worker.isdigit() else 0
    if autopilot == "px4":
        workers = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
        start, top = 5 + 5 * w // workers, 5 + 5 * (w + 1) // workers - n
    else:
        start = 5 + 100 * w
        top = start + 55
    for first in range(start, top + 1):
        ports = [p for k in range(n) for p in ports_of(autopilot, first + k)]
        if all(port_free(proto, port) for proto, port, _ in ports):
            return first
    pytest.skip(f"no {n} {autopilot} SITL instances with free ports")


class SitlThread:
    """A :class:`SitlFleet` entered in a thread with its own event loop (for blocking tests).

    ``call(coro_fn)`` runs ``coro_fn(fleet)`` on that loop and returns its result.
    """

    def __init__(self, config: SitlConfig) -> None:
        self.config = config
        self.fleet: SitlFleet | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._main, name="sitl-launcher", daemon=True)

    def __enter__(self) -> SitlThread:
        self.started_wall_s = time.monotonic()
        self._thread.start()
        self._ready.wait(300)
        if self._error is not None:
            raise self._error
        assert self.fleet is not None
        return self

    def __exit__(self, *exc: object) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(60)

    def call(self, fn: Callable[[SitlFleet], Any], timeout: float = 60.0) -> Any:
        assert self._loop is not None and self.fleet is not None
        fut = asyncio.run_coroutine_threadsafe(fn(self.fleet), self._loop)
        return fut.result(timeout)

    def _main(self) -> None:
        async def body() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            try:
                async with SitlFleet(self.config) as fleet:
                    self.fleet = fleet
                    self._ready.set()
                    await self._stop.wait()
            except BaseException as exc:  # reported to the test thread
                self._error = exc
                self._ready.set()

        asyncio.run(body())


class Gcs:
    """A blocking pymavlink ground station that keeps the copter's sim time (``t``)."""

    def __init__(self, url: str, sysid: int, *, source_system: int = 250) -> None:
        from pymavlink import mavutil

        self.m = mavutil.mavlink_connection(url, source_system=source_system, source_component=190)
        self.sysid = sysid
        self.t = 0.0
        self.last: dict[str, Any] = {}
        self.texts: list[tuple[float, str]] = []

    def close(self) -> None:
        self.m.close()

    def _note(self, msg: Any) -> bool:
        if msg.get_type() == "BAD_DATA" or msg.get_srcSystem() != self.sysid:
            return False
        tb = getattr(msg, "time_boot_ms", None)
        if tb is not None and msg.get_type() != "HEARTBEAT":
            self.t = max(self.t, tb / 1000.0)
        if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() != 1:
            return False
        self.last[msg.get_type()] = msg
        if msg.get_type() == "STATUSTEXT":
            self.texts.append((self.t, msg.text))
        return True

    def wait(self, types: Any, cond: Callable[[Any], bool] = lambda m: True, timeout: float = 30.0):
        """The next message of ``types`` satisfying ``cond`` (None on timeout)."""
        types = [types] if isinstance(types, str) else list(types)
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = self.m.recv_match(blocking=True, timeout=min(left, 0.2))
            if msg is None or not self._note(msg):
                continue
            if msg.get_type() in types and cond(msg):
                return msg
        return None

    def idle(self, wall_s: float) -> None:
        """Read (and note) everything for ``wall_s`` seconds."""
        self.wait([], timeout=wall_s)

    def until_sim(self, sim_s: float, *, timeout: float = 120.0) -> None:
        """Read until the copter's own clock has advanced by ``sim_s``."""
        t_end = self.t + sim_s
        self.wait("SYSTEM_TIME", lambda m: self.t >= t_end, timeout=timeout)

    def command(self, command: int, *params: float, timeout: float = 3.0) -> int | None:
        """COMMAND_LONG, sent up to 3 times until its COMMAND_ACK; the result (None: none)."""
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(3):
            self.m.mav.command_long_send(self.sysid, 1, command, attempt, *p)
            ack = self.wait("COMMAND_ACK", lambda a: a.command == command, timeout=timeout / 3)
            if ack is not None:
                return int(ack.result)
        return None

    def command_int(self, command: int, frame: int, p1_4, x: int, y: int, z: float) -> int | None:
        """COMMAND_INT, sent up to 3 times until its COMMAND_ACK; the result (None: none)."""
        for _ in range(3):
            self.m.mav.command_int_send(self.sysid, 1, frame, command, 0, 0, *p1_4, x, y, z)
            ack = self.wait("COMMAND_ACK", lambda a: a.command == command, timeout=1.0)
            if ack is not None:
                return int(ack.result)
        return None

    def quiet(self, keep: dict[int, float]) -> None:
        """Switch off every stream but ``keep`` (PX4 streams ~30 messages at up to 50 Hz;
        a Python reader under load would drop ACKs among them)."""
        for msg_id in PX4_NOISE:
            self.command(511, msg_id, -1)
        self.streams(keep)

    def streams(self, rates_hz: dict[int, float]) -> None:
        for msg_id, hz in rates_hz.items():
            assert self.command(511, msg_id, 1e6 / hz) == ACCEPTED, msg_id

    def heartbeat(self) -> Any:
        return self.wait("HEARTBEAT", timeout=10)

    def armed(self) -> bool:
        hb = self.last.get("HEARTBEAT")
        return bool(hb is not None and hb.base_mode & 128)

    def wait_disarmed(self, timeout: float = 60.0) -> Any:
        return self.wait("HEARTBEAT", lambda h: not h.base_mode & 128, timeout=timeout)

    def wait_armed(self, timeout: float = 10.0) -> Any:
        return self.wait("HEARTBEAT", lambda h: h.base_mode & 128, timeout=timeout)

    def rel_alt_m(self) -> float:
        g = self.last.get("GLOBAL_POSITION_INT")
        return float("nan") if g is None else g.relative_alt / 1000.0

    def arm_when_ready(self, *, guided: bool, timeout: float = 120.0) -> float:
        """Arm (GUIDED first for ArduPilot) as soon as the autopilot accepts; its sim time."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if guided:
                assert self.command(176, 1, 4) == ACCEPTED
            if self.command(400, 1) == ACCEPTED:
                self.wait_armed()
                return self.t
            self.idle(0.5)
        raise AssertionError(f"the copter never accepted arming; it said {self.texts[-8:]}")


async def fly_mission(url: str, speedup: float) -> dict[str, object]:
    """:func:`fly_mission_on` a pymavlink vehicle on ``url``."""
    async with MavlinkVehicle.from_url(url, link_config=LinkConfig(speedup=speedup)) as v:
        return await fly_mission_on(v)


async def fly_mission_on(v: Any) -> dict[str, object]:
    """The delivery as a mission on the open vehicle ``v`` (a MissionVehicle): upload
    (customer, home, land), take off, start, turn home half way (an abort) with
    ``set_mission_index(1)``, and let it land by itself."""
    seen: dict[str, object] = {}
    await v.wait_ready(120)
    h = v.home
    far = offset_m(h[0], h[1], 160.0, 0.0)
    await v.upload_mission(
        [Waypoint(*far, 12.0), Waypoint(h[0], h[1], 3.0), Waypoint(h[0], h[1], 0.0, land=True)]
    )
    seen["index_after_upload"] = await v.refresh_mission_index()
    await climb_and_start(v)
    legs_out = []
    async with asyncio.timeout(120):
        while distance_m(v.position.lat_deg, v.position.lon_deg, h[0], h[1]) < 80.0:
            if v.mission_index not in legs_out:
                legs_out.append(v.mission_index)
            await asyncio.sleep(0.1)
    seen["legs_out"] = legs_out
    seen["mode_out"] = v.status.mode
    seen["index_out"] = v.mission_index
    await v.set_mission_index(1)  # an abort: home now
    farthest, legs = 0.0, []
    async with asyncio.timeout(240):
        while v.status.armed or v.status.landed is not LandedState.ON_GROUND:
            p = v.position
            farthest = max(farthest, distance_m(p.lat_deg, p.lon_deg, h[0], h[1]))
            if v.mission_index not in legs:
                legs.append(v.mission_index)
            await asyncio.sleep(0.1)
    seen["legs_home"] = legs
    p = v.position
    seen["farthest_m"] = farthest
    seen["landed_from_home_m"] = distance_m(p.lat_deg, p.lon_deg, h[0], h[1])
    seen["mode_after"] = v.status.mode
    seen["index_after"] = await v.refresh_mission_index()
    return seen


#: What each real autopilot was seen to say of its mission in :func:`fly_mission` (SITL,
#: this machine); the emulator's personality must say the same.
MISSION_FACTS: dict[str, dict[str, object]] = {
    # PX4 sends MISSION_CURRENT at every change and stays on its last item after landing
    "px4": {"index_after_upload": 0, "mode_out": "AUTO.MISSION", "index_out": 0,
            "mode_after": "AUTO.MISSION", "index_after": 2},
    # ArduPilot: MISSION_CURRENT only on request (the legs come from the upload's
    # DO_SET_MISSION_CURRENT and MISSION_ITEM_REACHED), back to its first item at disarming
    "ardupilot": {"index_after_upload": 0, "mode_out": "AUTO", "index_out": 0,
                  "mode_after": "AUTO", "index_after": 0},
}  # fmt: skip


def check_mission(autopilot: str, seen: dict[str, object]) -> None:
    """:func:`fly_mission` went as on the real autopilot."""
    assert float(seen["farthest_m"]) < 120.0, seen  # type: ignore[arg-type]  # turned
    assert float(seen["landed_from_home_m"]) < 5.0, seen  # type: ignore[arg-type]
    assert seen["legs_home"][-1] == 2, seen  # type: ignore[index]  # told it was landing
    for key, want in MISSION_FACTS[autopilot].items():
        assert seen[key] == want, (key, seen)


async def replan_in_flight(url: str, speedup: float) -> dict[str, object]:
    """A mission replaced in flight (the agent's turn point): out to 160 m, then at 40 m a
    new mission whose first leg is 80 m out; the vehicle must turn there by itself."""
    seen: dict[str, object] = {}
    async with MavlinkVehicle.from_url(url, link_config=LinkConfig(speedup=speedup)) as v:
        await v.wait_ready(120)
        h = v.home
        home_legs = [Waypoint(h[0], h[1], 3.0), Waypoint(h[0], h[1], 0.0, land=True)]
        await v.upload_mission([Waypoint(*offset_m(h[0], h[1], 160.0, 0.0), 12.0), *home_legs])
        await climb_and_start(v)
        async with asyncio.timeout(120):
            while distance_m(v.position.lat_deg, v.position.lon_deg, h[0], h[1]) < 40.0:
                await asyncio.sleep(0.1)
        await v.upload_mission([Waypoint(*offset_m(h[0], h[1], 80.0, 0.0), 12.0), *home_legs])
        seen["mode_replanned"] = v.status.mode
        farthest = 0.0

        async def sample() -> None:
            nonlocal farthest
            p = v.position
            farthest = max(farthest, distance_m(p.lat_deg, p.lon_deg, h[0], h[1]))

        seen["landed_from_home_m"] = await until_landed(v, sample)
        seen["farthest_m"] = farthest
    return seen


def check_replan(seen: dict[str, object]) -> None:
    """:func:`replan_in_flight` turned at the new first leg and landed at home."""
    assert 70.0 < float(seen["farthest_m"]) < 100.0, seen  # type: ignore[arg-type]
    assert float(seen["landed_from_home_m"]) < 5.0, seen  # type: ignore[arg-type]


async def fly_delivery(url: str, speedup: float) -> dict[str, object]:
    """The agent's delivery as a mission, flown to its end: the customer 250 m out with the
    parcel's release there (DO_GRIPPER), home descending to 2 m, land. Where and how high
    each leg began (MISSION_CURRENT on request), and where it landed."""
    seen: dict[str, object] = {}
    async with MavlinkVehicle.from_url(url, link_config=LinkConfig(speedup=speedup)) as v:
        await v.wait_ready(120)
        h = v.home
        far = offset_m(h[0], h[1], 250.0, 0.0)
        await v.upload_mission(
            [
                Waypoint(*far, 12.0, release=True),
                Waypoint(h[0], h[1], 2.0),
                Waypoint(h[0], h[1], 0.0, land=True),
            ]
        )
        await climb_and_start(v)
        legs: dict[int, tuple[float, float]] = {}

        async def sample() -> None:
            leg = await v.refresh_mission_index()
            p = v.position
            if leg is not None and leg not in legs:
                legs[leg] = (distance_m(p.lat_deg, p.lon_deg, h[0], h[1]), p.relative_alt_m)

        seen["landed_from_home_m"] = await until_landed(v, sample)
        seen["legs"] = legs
    return seen


async def until_landed(v: Any, sample: Any, timeout_s: float = 240.0) -> float:
    """Call ``sample()`` every 0.1 s until the vehicle is on the ground and disarmed; how far
    from home (m) it came down."""
    async with asyncio.timeout(timeout_s):
        while v.status.armed or v.status.landed is not LandedState.ON_GROUND:
            await sample()
            await asyncio.sleep(0.1)
    p, h = v.position, v.home
    return distance_m(p.lat_deg, p.lon_deg, h[0], h[1])


def check_delivery(seen: dict[str, object]) -> None:
    """:func:`fly_delivery` flew every leg, as ArduCopter SITL does: home from the customer
    (leg 1, descending on the way), then down from 2 m over home (leg 2)."""
    legs: Any = seen["legs"]
    assert list(legs) == [0, 1, 2], seen
    assert legs[1][0] > 200.0, seen  # the way home began at the customer
    # the landing, over home (as sampled: ~1 sim s apart) and from the home leg's 2 m
    assert legs[2][0] < 20.0 and legs[2][1] < 3.5, seen
    assert float(seen["landed_from_home_m"]) < 5.0, seen  # type: ignore[arg-type]


async def climb_and_start(v: Any) -> None:
    """Arm, take off to 12 m, and start the uploaded mission once there."""
    await v.arm()
    await v.takeoff(12.0)
    async with asyncio.timeout(120):
        while v.position is None or v.position.relative_alt_m < 11.0:
            await asyncio.sleep(0.2)
    await v.start_mission()
