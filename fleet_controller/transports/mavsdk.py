"""The Vehicle seam on MAVSDK (the native ``mavsdk`` 4.x binding).

A second implementation of :class:`fleet_controller.core.vehicle.Vehicle`, beside the
pymavlink one: :class:`MavsdkNetwork` is one ``Mavsdk`` instance (a ground station) with
any number of connections, serving many systems; :class:`MavsdkVehicle` is one system on
it. Every call into MAVSDK uses the callback form (``*_async(callback)``), turned into an
asyncio future with ``loop.call_soon_threadsafe``, so no call holds an executor thread
(``mavsdk.asyncio`` runs each blocking call in the default executor: 30 unanswered arms
take five 2 s waves with its 6 workers). Two calls are run in the executor instead, in
their sync form, once per mission: ``Param.set_param_float`` (no callback form in 4.1)
and ``Action.set_takeoff_altitude`` (its ``_async`` form blocks the caller for the whole
PARAM_SET exchange: measured 3 s, which froze the event loop).

What comes from where:

- commands: MAVSDK's Action plugin (arm, takeoff with ``set_takeoff_altitude``, RTL, land,
  disarm), the Gripper plugin for the release, the Param plugin for ``SIM_PAYLOAD_KG``;
- the goto on PX4: ``Action.goto_location`` of MAVSDK 4.1 sends DO_REPOSITION in frame 0,
  which real PX4 (main 02e73e3b) refuses with result 9; here it is sent as COMMAND_INT in
  MAV_FRAME_GLOBAL_INT through MavlinkDirect (``send_command_async``, which retries and
  waits out IN_PROGRESS like Action). On ArduPilot ``goto_location`` is used;
- telemetry with the vehicle's own time: MAVSDK's Telemetry samples carry no timestamp,
  so position comes from GLOBAL_POSITION_INT and the emulator's precise SoC from
  NAMED_VALUE_FLOAT ``BATT_SOC`` through MavlinkDirect (time_boot_ms checked as in the
  pymavlink vehicle: :class:`~fleet_controller.transports.vehicle_base.VehicleTime`);
  the battery otherwise from Telemetry's battery (stamped with the latest vehicle time);
  landed state, home, connection from Telemetry/System; mode, armed and emergency from
  HEARTBEAT (so the mode names are the profile's, as with the pymavlink vehicle);
- missions (:class:`~fleet_controller.core.vehicle.MissionVehicle`): the upload through
  MissionRaw with the pymavlink vehicle's items (ArduPilot's home item 0, frames, the
  profile's unset yaw; item 0 marked current, which MAVSDK requires of exactly one item),
  the start through MissionRaw (DO_SET_MODE to the mission mode); the jump to a leg with
  DO_SET_MISSION_CURRENT, where it is UNSUPPORTED (PX4) the MISSION_SET_CURRENT message
  through MavlinkDirect until a MISSION_CURRENT shows it (MissionRaw's own
  ``set_current_mission_item`` refuses any index until this instance uploaded or
  downloaded the mission, so a restarted agent could not turn its vehicle home);
  MISSION_CURRENT and MISSION_ITEM_REACHED read through MavlinkDirect (MissionRaw's
  progress reports changes only, so a refresh could not tell a repeated MISSION_CURRENT
  from none).

Not possible through MAVSDK: MAVLink 2 signing (mavlink/MAVSDK#1060, "not planned"), so a
signing key is refused; command timeouts and retries are MAVSDK's own (0.5 s wall, 3
retries), not scaled to sim time like :class:`~fleet_controller.transports.mavlink.
MavlinkVehicle`'s.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from collections import Counter
from collections.abc import Callable, Sequence
from contextlib import AsyncExitStack
from typing import Any

from fleet_controller.core.errors import CommandRejected, ConfigError, LinkError, LinkTimeout
from fleet_controller.core.vehicle import (
    BatterySample,
    LandedState,
    PositionSample,
    Vehicle,
    VehicleStatus,
    Waypoint,
)
from fleet_controller.transports.mavlink.link import parse_url
from fleet_controller.transports.mavlink.profiles import (
    ARDUPILOT,
    MAV_FRAME_GLOBAL_INT,
    PX4,
    AutopilotProfile,
)
from fleet_controller.transports.mission_plan import (
    MissionLegs,
    MissionPlan,
    PlannedItem,
    current_after_reached,
    leg_seq,
    plan_mission,
)
from fleet_controller.transports.vehicle_base import (
    BackgroundTasks,
    TelemetryState,
    VehicleTime,
    command_rejected,
)

__all__ = [
    "MavsdkNetwork",
    "MavsdkVehicle",
    "mavsdk_url",
    "open_mavsdk_vehicle",
    "open_mavsdk_vehicles",
]

log = logging.getLogger("fleet_controller.transports.mavsdk")

MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
MAV_RESULT_TEMPORARILY_REJECTED = 1
CMD_DO_REPOSITION = 192
CMD_DO_SET_MISSION_CURRENT = 224
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
MSG_MISSION_CURRENT = 42
#: MISSION_SET_CURRENT / a refresh: sends and wall seconds each waits for MISSION_CURRENT
#: (MAVSDK's own command pacing: 0.5 s, 3 retries)
MISSION_TRIES, MISSION_TRY_S = 4, 0.5
_PAYLOAD_PARAM = "SIM_PAYLOAD_KG"
_LANDED = {
    1: LandedState.ON_GROUND,
    2: LandedState.IN_AIR,
    3: LandedState.TAKEOFF,
    4: LandedState.LANDING,
}
_AIRBORNE = frozenset({LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING})


def mavsdk_url(url: str) -> str:
    """The MAVSDK spelling of a link URL (``udpin:H:P`` -> ``udpin://H:P``, ``tcp:`` ->
    ``tcpout://``); ConfigError for a bad one."""
    scheme, host, port = parse_url(url)
    return {"udpin": "udpin", "udpout": "udpout", "tcp": "tcpout"}[scheme] + f"://{host}:{port}"


def _require_mavsdk() -> Any:
    try:
        import mavsdk
    except ModuleNotFoundError:  # pragma: no cover - depends on the install
        raise ConfigError(
            "--vehicle-backend mavsdk needs the 'mavsdk' 4.x package "
            "(pip install 'ready-bid-go[mavsdk]')"
        ) from None
    return mavsdk


class _Bridge:
    """Callbacks from MAVSDK's thread, delivered on the event loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.closed = False

    def call(self, fn: Callable[..., None], *args: Any) -> None:
        """Run ``fn(*args)`` on the loop (from any thread); dropped once closed."""
        if self.closed:
            return
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
            self.loop.call_soon_threadsafe(self._run, fn, args)

    def _run(self, fn: Callable[..., None], args: tuple[Any, ...]) -> None:
        if not self.closed:
            try:
                fn(*args)
            except Exception:  # one bad message must not stop the vehicle
                log.exception("error handling a MAVSDK callback")

    def future(self) -> tuple[asyncio.Future[Any], Callable[..., None]]:
        """A future and a thread-safe callback that resolves it with its first arg."""
        fut: asyncio.Future[Any] = self.loop.create_future()

        def resolve(*args: Any) -> None:
            def set_it() -> None:
                if not fut.done():
                    fut.set_result(args[0] if len(args) == 1 else args)

            with contextlib.suppress(RuntimeError):
                self.loop.call_soon_threadsafe(set_it)

        return fut, resolve


AUTOPILOT_TYPE_WAIT_S = 3.0
"""How long a discovered system may show no PX4/ArduPilot autopilot type (wall s)."""


class MavsdkNetwork:
    """One ``Mavsdk`` instance (ground station) on one or more connections.

    Parameters
    ----------
    urls : sequence of str
        Link URLs (``udpin:HOST:PORT``, ``tcp:HOST:PORT``, or MAVSDK's spelling).
    speedup : float, default 1
        Sim seconds per wall second of the vehicles (telemetry sanity checks).
    """

    def __init__(self, urls: Sequence[str], *, speedup: float = 1.0) -> None:
        self.urls = [mavsdk_url(u) if "://" not in u else u for u in urls]
        self.speedup = float(speedup)
        self._mavsdk: Any = None
        self._bridge: _Bridge | None = None
        self._new_system = asyncio.Event()
        self._claimed: set[int] = set()
        self._systems: dict[int, Any] = {}

    async def __aenter__(self) -> MavsdkNetwork:
        mavsdk = _require_mavsdk()
        self._bridge = _Bridge(asyncio.get_running_loop())
        cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        self._mavsdk = mavsdk.Mavsdk(cfg)
        try:
            for url in self.urls:
                result = self._mavsdk.add_any_connection(url)
                if result != mavsdk.ConnectionResult.SUCCESS:
                    raise LinkError(f"MAVSDK cannot open {url}: {result.name}")
            self._mavsdk.subscribe_on_new_system(lambda _: self._bridge.call(self._refresh))  # type: ignore[union-attr]
        except BaseException:
            self._mavsdk.destroy()
            raise
        self._refresh()
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._bridge is not None:
            self._bridge.closed = True
        if self._mavsdk is not None:
            await asyncio.get_running_loop().run_in_executor(None, self._mavsdk.destroy)
            self._mavsdk = None

    def _refresh(self) -> None:
        if self._mavsdk is None:
            return
        for system in self._mavsdk.get_systems():
            if system.has_autopilot():
                sysid = system.get_system_id()
                if sysid not in self._systems:
                    self._systems[sysid] = system
                    self._new_system.set()

    @property
    def sysids(self) -> list[int]:
        """System ids of the autopilots discovered."""
        return sorted(self._systems)

    async def _wait(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        try:
            async with asyncio.timeout(timeout_s):
                while not pred():
                    self._new_system.clear()
                    self._refresh()
                    if pred():
                        break
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(0.2):  # new_system misses late autopilots
                            await self._new_system.wait()
        except TimeoutError:
            return False
        return True

    async def discover(self, n: int, *, timeout_s: float = 10.0) -> list[int]:
        """Wait until ``n`` autopilots are known; their sorted system ids."""
        if not await self._wait(lambda: len(self._systems) >= n, timeout_s):
            raise LinkTimeout(
                f"found {len(self._systems)} of {n} vehicles (sysids {self.sysids}) on "
                f"{', '.join(self.urls)} in {timeout_s:g} s"
            )
        return self.sysids

    async def vehicle(
        self, sysid: int | None = None, *, uav_id: int | None = None, timeout_s: float = 10.0
    ) -> MavsdkVehicle:
        """A :class:`MavsdkVehicle` for ``sysid`` (None: the first unclaimed autopilot)."""

        def pick() -> int | None:
            if sysid is not None:
                return sysid if sysid in self._systems else None
            free = [s for s in sorted(self._systems) if s not in self._claimed]
            return free[0] if free else None

        if not await self._wait(lambda: pick() is not None, timeout_s):
            which = f"sysid {sysid}" if sysid is not None else "an unclaimed autopilot"
            raise LinkTimeout(
                f"MAVSDK on {', '.join(self.urls)}: no {which} in {timeout_s:g} s "
                f"(found sysids {self.sysids})"
            )
        found = pick()
        assert found is not None and self._bridge is not None
        self._claimed.add(found)
        return MavsdkVehicle(self, self._systems[found], found, uav_id=uav_id)


class MavsdkVehicle(MissionLegs, TelemetryState):
    """One system on a :class:`MavsdkNetwork`, a :class:`~fleet_controller.core.vehicle.
    Vehicle` (see the module docstring for what each part uses)."""

    def __init__(
        self, network: MavsdkNetwork, system: Any, sysid: int, *, uav_id: int | None = None
    ) -> None:
        super().__init__()
        self.network = network
        self.system = system
        self.sysid = sysid
        self._uav_id = uav_id
        assert network._bridge is not None
        self._bridge = network._bridge
        self._clock = VehicleTime(speedup=network.speedup)
        self._rejected: Counter[str] = Counter()
        self._profile: AutopilotProfile | None = None
        self._armed = False
        self._custom_mode: int | None = None
        self._system_status = 0
        self._landed = LandedState.UNKNOWN
        self._connected = False
        self._has_soc_value = False
        self._updated = asyncio.Event()
        self._loops = BackgroundTasks()
        self._plugins: dict[str, Any] = {}
        self._param_ok: bool | None = None
        self._mission_seq: int | None = None  # MISSION_CURRENT.seq
        self._mission_seen = 0  # MISSION_CURRENT messages heard
        self._plan: MissionPlan | None = None  # the mission we uploaded (or expect)
        self._mission_lock = asyncio.Lock()
        self._entered = False
        self._closed = False

    def __repr__(self) -> str:
        return f"MavsdkVehicle(sysid={self.sysid}, autopilot={self.autopilot!r})"

    @property
    def uav_id(self) -> int:
        """The fleet's id for this vehicle (default: its system id)."""
        return self._uav_id if self._uav_id is not None else self.sysid

    @property
    def autopilot(self) -> str:
        """``"px4"`` or ``"ardupilot"``."""
        return self._profile.name if self._profile is not None else "unknown"

    @property
    def rejected_samples(self) -> dict[str, int]:
        """Telemetry samples ignored by the sanity checks, by reason."""
        return dict(self._rejected)

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> MavsdkVehicle:
        if self._entered:
            raise RuntimeError("a MavsdkVehicle can be entered only once")
        self._entered = True
        mavsdk = _require_mavsdk()
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.gripper import Gripper
        from mavsdk.plugins.mavlink_direct import MavlinkDirect
        from mavsdk.plugins.mission_raw import MissionRaw
        from mavsdk.plugins.param import Param
        from mavsdk.plugins.telemetry import Telemetry

        # A system can be known (from a message with its id) before MAVSDK has read the
        # autopilot type from its HEARTBEAT: GENERIC for a moment, on a shared port.
        known = (mavsdk.Autopilot.PX4, mavsdk.Autopilot.ARDUPILOT)
        kind = self.system.autopilot_type()
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(AUTOPILOT_TYPE_WAIT_S):
                while kind not in known:
                    await asyncio.sleep(0.05)
                    kind = self.system.autopilot_type()
        if kind == mavsdk.Autopilot.PX4:
            self._profile = PX4
        elif kind == mavsdk.Autopilot.ARDUPILOT:
            self._profile = ARDUPILOT
        else:
            raise LinkError(
                f"sysid {self.sysid}: MAVSDK sees autopilot {kind!r}, not PX4/ArduPilot"
            )
        sys_ = self.system
        p = self._plugins
        p["action"], p["telemetry"] = Action(sys_), Telemetry(sys_)
        p["direct"], p["param"], p["gripper"] = MavlinkDirect(sys_), Param(sys_), Gripper(sys_)
        p["mission"] = MissionRaw(sys_)
        b, direct, tel = self._bridge, p["direct"], p["telemetry"]
        self._connected = bool(sys_.is_connected())
        sys_.subscribe_is_connected(lambda c, _ud: b.call(self._on_connected, c))
        for name, handler in (
            ("HEARTBEAT", self._on_heartbeat),
            ("GLOBAL_POSITION_INT", self._on_position),
            ("NAMED_VALUE_FLOAT", self._on_named_value),
            ("SYSTEM_TIME", self._on_system_time),
            ("MISSION_CURRENT", self._on_mission_current),
            ("MISSION_ITEM_REACHED", self._on_mission_reached),
        ):
            direct.subscribe_message(name, lambda m, _ud, h=handler: b.call(self._direct, h, m))
        tel.subscribe_battery(lambda bat, _ud: b.call(self._on_battery, bat))
        tel.subscribe_landed_state(lambda s, _ud: b.call(self._on_landed, s))
        tel.subscribe_home(lambda h, _ud: b.call(self._on_home, h))
        await self._loops.start({f"mavsdk[{self.sysid}].rates": self._request_rates()})
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._closed = True
        self._close_telemetry()
        try:
            await self._loops.stop(*exc)
        finally:
            for plugin in self._plugins.values():
                with contextlib.suppress(Exception):
                    plugin.destroy()
            self._plugins.clear()
            self.network._claimed.discard(self.sysid)

    async def _request_rates(self) -> None:
        """Position and battery streams (raised with the speedup, as the pymavlink
        vehicle does), best effort; the vehicle's defaults stay if refused."""
        fast = max(5.0, min(10.0, self.network.speedup / 30.0))
        tel = self._plugins["telemetry"]
        for setter in (tel.set_rate_position_async, tel.set_rate_battery_async):
            fut, cb = self._bridge.future()
            setter(fast, lambda r, _ud, cb=cb: cb(r))
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(5.0):
                    await fut
        with contextlib.suppress(LinkError, TimeoutError):
            await self._command_long(CMD_SET_MESSAGE_INTERVAL, 251.0, 1e6 / fast)
        await asyncio.Event().wait()  # keep the task (it owns nothing else)

    # ------------------------------------------------------------------ telemetry in

    @staticmethod
    def _fields(msg: Any) -> dict[str, Any]:
        try:
            data = json.loads(msg.fields_json)
        except ValueError:
            return {}
        return data if isinstance(data, dict) else {}

    def _direct(self, handler: Callable[[dict[str, Any]], None], msg: Any) -> None:
        if self._closed or msg.system_id != self.sysid or msg.component_id != 1:
            return
        fields = self._fields(msg)
        if fields:
            handler(fields)
            self._updated.set()

    def _reject(self, reason: str, what: str) -> None:
        self._rejected[reason] += 1
        n = self._rejected[reason]
        if n & (n - 1) == 0:
            log.warning("sysid %s: ignored %s (%s, %d so far)", self.sysid, what, reason, n)

    def _time(self, fields: dict[str, Any], what: str) -> float | None:
        raw = fields.get("time_boot_ms")
        if not isinstance(raw, int) or not 0 <= raw < 2**32:
            self._reject("bad_value", f"{what} time {raw!r}")
            return None
        t = self._clock.seconds(raw)
        if t is None:
            self._reject(self._clock.rejected or "time_jump", f"{what} at {raw} ms")
        return t

    def _on_connected(self, connected: bool) -> None:
        if connected and not self._connected:
            self._clock.expect_new_timeline()
        self._connected = bool(connected)
        self._status_changed()
        self._updated.set()

    def _on_heartbeat(self, f: dict[str, Any]) -> None:
        with contextlib.suppress(TypeError, ValueError):
            self._armed = bool(int(f.get("base_mode", 0)) & 128)
            self._custom_mode = int(f.get("custom_mode", 0))
            self._system_status = int(f.get("system_status", 0))
        self._status_changed()

    def _on_position(self, f: dict[str, Any]) -> None:
        try:
            lat, lon = int(f["lat"]), int(f["lon"])
            alt, rel = float(f["alt"]), float(f["relative_alt"])
            speed = math.hypot(float(f.get("vx", 0)), float(f.get("vy", 0))) / 100.0
        except (KeyError, TypeError, ValueError):
            self._reject("bad_value", "GLOBAL_POSITION_INT")
            return
        if not (abs(lat) <= 900_000_000 and abs(lon) <= 1_800_000_000):
            self._reject("bad_value", f"position {lat}, {lon}")
            return
        t = self._time(f, "GLOBAL_POSITION_INT")
        if t is not None:
            self._publish_position(
                PositionSample(
                    lat_deg=lat * 1e-7,
                    lon_deg=lon * 1e-7,
                    alt_amsl_m=alt / 1000.0,
                    relative_alt_m=rel / 1000.0,
                    time_s=t,
                    ground_speed_m_s=speed,
                )
            )

    def _on_named_value(self, f: dict[str, Any]) -> None:
        name = str(f.get("name", "")).split("\x00", 1)[0]
        if name != "BATT_SOC":
            return
        t = self._time(f, "BATT_SOC")
        if t is not None:
            self._has_soc_value = True
            with contextlib.suppress(TypeError, ValueError):
                self._publish_soc(float(f.get("value", math.nan)), t)

    def _on_system_time(self, f: dict[str, Any]) -> None:
        self._time(f, "SYSTEM_TIME")

    def _on_mission_current(self, f: dict[str, Any]) -> None:
        with contextlib.suppress(KeyError, TypeError, ValueError):
            self._mission_seq = int(f["seq"])
            self._mission_seen += 1

    def _on_mission_reached(self, f: dict[str, Any]) -> None:
        # ArduPilot sends MISSION_CURRENT only in its streams, but says every item reached:
        # the vehicle is on the next one (as the pymavlink vehicle reads it)
        try:
            seq = int(f["seq"])
        except (KeyError, TypeError, ValueError):
            return
        nxt = current_after_reached(self._plan, seq, self._mission_seq)
        if nxt is not None:
            self._mission_seq = nxt

    def _on_battery(self, bat: Any) -> None:
        if self._has_soc_value:
            return
        latest = self._clock.latest_s
        if latest is None or (self._battery is not None and latest <= self._battery.time_s):
            return
        self._publish_soc(float(bat.remaining_percent), latest, bat)

    def _publish_soc(self, soc: float, t: float, bat: Any = None) -> None:
        if not (math.isfinite(soc) and 0.0 <= soc <= 100.0):
            self._reject("bad_value", f"SoC {soc}")
            return
        last = self._battery
        if last is not None and self._landed in _AIRBORNE and soc > last.soc_percent + 2.0:
            self._reject("soc_rise_in_air", f"SoC {soc:g} % after {last.soc_percent:g} %")
            return
        volts = float(bat.voltage_v) if bat is not None else math.nan
        amps = float(bat.current_battery_a) if bat is not None else math.nan
        self._publish_battery_sample(
            BatterySample(soc_percent=soc, time_s=t, voltage_v=volts, current_a=amps)
        )
        self._updated.set()

    def _on_landed(self, state: Any) -> None:
        landed = _LANDED.get(int(state))
        if landed is not None:
            self._landed = landed
            self._status_changed()
            self._updated.set()

    def _on_home(self, h: Any) -> None:
        values = (float(h.latitude_deg), float(h.longitude_deg), float(h.absolute_altitude_m))
        if all(math.isfinite(v) for v in values):
            self._home = values
            self._updated.set()

    # ------------------------------------------------------------------ Vehicle: state

    @property
    def status(self) -> VehicleStatus:
        """Armed, mode (the profile's names), landed state, connection."""
        p = self._profile
        mode = (
            p.mode_name(self._custom_mode)
            if p is not None and self._custom_mode is not None
            else "unknown"
        )
        return VehicleStatus(
            armed=self._armed,
            mode=mode,
            landed=self._landed,
            connected=self._connected,
            emergency=self._system_status == 6,  # MAV_STATE_EMERGENCY
            failsafe=self._system_status == 5,  # MAV_STATE_CRITICAL
        )

    def _not_ready(self) -> list[str]:
        missing = []
        if not self._connected:
            missing.append("connection")
        if self._home is None:
            missing.append("home position")
        if self._position is None:
            missing.append("position")
        if self._battery is None:
            missing.append("battery")
        if self._custom_mode is None:
            missing.append("heartbeat")
        return missing

    async def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Connected, home, position, battery and a HEARTBEAT; else LinkTimeout."""
        self._ensure_open()
        try:
            async with asyncio.timeout(timeout_s):
                while self._not_ready():
                    self._updated.clear()
                    await self._updated.wait()
        except TimeoutError:
            raise LinkTimeout(
                f"sysid {self.sysid} (MAVSDK) not ready after {timeout_s} s: missing "
                + ", ".join(self._not_ready())
            ) from None

    # ------------------------------------------------------------------ Vehicle: commands

    def _ensure_open(self) -> None:
        if not self._loops.running or self._closed:
            raise LinkError(f"vehicle {self.sysid} is not open (use 'async with')")

    async def _action(self, what: str, start: Callable[[Callable[..., None]], None]) -> None:
        """Run one ``*_async(callback)`` call; map its result to our errors."""
        self._ensure_open()
        fut, resolve = self._bridge.future()
        start(lambda result, _ud=None: resolve(result))
        try:
            async with asyncio.timeout(30.0):  # MAVSDK answers within ~2 s; against hangs
                result = await fut
        except TimeoutError:
            raise LinkTimeout(f"sysid {self.sysid}: MAVSDK {what} never answered") from None
        _raise_for(self.sysid, what, result)

    async def arm(self) -> None:
        """Action.arm (MAVSDK switches ArduPilot to GUIDED/LOITER as it needs)."""
        await self._action("arm", self._plugins["action"].arm_async)
        self._armed = True
        self._status_changed()

    async def disarm(self) -> None:
        """Action.disarm (on the ground)."""
        await self._action("disarm", self._plugins["action"].disarm_async)

    async def takeoff(self, relative_alt_m: float) -> None:
        """Action.set_takeoff_altitude, then Action.takeoff."""
        if not (math.isfinite(relative_alt_m) and relative_alt_m > 0):
            raise ValueError(f"relative_alt_m must be finite and > 0, got {relative_alt_m!r}")
        action = self._plugins["action"]
        from mavsdk.plugins.action import ActionError

        self._ensure_open()
        # set_takeoff_altitude_async blocks its caller for the whole PARAM_SET exchange
        # (measured: 3 s with no answer), so it runs in the executor, in its sync form
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(None, action.set_takeoff_altitude, float(relative_alt_m))
        except ActionError as exc:
            _raise_for(self.sysid, "set_takeoff_altitude", exc.result)
        await self._action("takeoff", action.takeoff_async)

    async def goto(self, lat_deg: float, lon_deg: float, relative_alt_m: float) -> None:
        """DO_REPOSITION to the point at ``relative_alt_m`` above home (see the module
        docstring: PX4 through MavlinkDirect in GLOBAL_INT, ArduPilot goto_location)."""
        if not (-90 <= lat_deg <= 90 and -180 <= lon_deg <= 180 and math.isfinite(relative_alt_m)):
            raise ValueError(f"bad target {(lat_deg, lon_deg, relative_alt_m)!r}")
        amsl = self.home[2] + relative_alt_m
        if self._profile is ARDUPILOT:
            action = self._plugins["action"]
            await self._action(
                "goto_location",
                lambda cb: action.goto_location_async(lat_deg, lon_deg, amsl, math.nan, cb),
            )
            return
        await self._command_int(
            CMD_DO_REPOSITION,
            MAV_FRAME_GLOBAL_INT,
            (-1.0, 1.0, 0.0, 0.0),  # yaw 0 (north): MavlinkDirect's JSON cannot carry NaN
            (round(lat_deg * 1e7), round(lon_deg * 1e7), amsl),
        )

    async def return_to_launch(self) -> None:
        """Action.return_to_launch."""
        await self._action("return_to_launch", self._plugins["action"].return_to_launch_async)

    async def land(self) -> None:
        """Action.land."""
        await self._action("land", self._plugins["action"].land_async)

    async def release_payload(self) -> None:
        """Gripper.release(1) (MAV_CMD_DO_GRIPPER)."""
        gripper = self._plugins["gripper"]
        await self._action("gripper release", lambda cb: gripper.release_async(1, cb))

    async def load_payload(self, mass_kg: float) -> None:
        """Param.set_param_float(SIM_PAYLOAD_KG) (in the executor: 4.1 has no callback
        form); a vehicle without it (real hardware) is skipped with a warning."""
        if not (math.isfinite(mass_kg) and mass_kg >= 0):
            raise ValueError(f"mass_kg must be finite and >= 0, got {mass_kg!r}")
        self._ensure_open()
        if self._param_ok is False:
            return
        from mavsdk.plugins.param import ParamError

        param = self._plugins["param"]
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(None, param.set_param_float, _PAYLOAD_PARAM, float(mass_kg))
        except ParamError as exc:
            if not self._connected:
                raise LinkTimeout(f"sysid {self.sysid}: {_PAYLOAD_PARAM}: {exc}") from None
            log.warning("sysid %s: %s not set (%s): payload not simulated", self.sysid,
                        _PAYLOAD_PARAM, exc)  # fmt: skip
            self._param_ok = False
            return
        self._param_ok = True

    async def set_telemetry_rate(self, kind: str, rate_hz: float) -> None:
        """Telemetry.set_rate_position / set_rate_battery / set_rate_landed_state
        (``position``, ``battery``, ``status``: the landed state, EXTENDED_SYS_STATE; the
        HEARTBEAT's rate is the vehicle's own)."""
        if not (math.isfinite(rate_hz) and rate_hz >= 0):
            raise ValueError(f"rate_hz must be finite and >= 0, got {rate_hz!r}")
        tel = self._plugins.get("telemetry")
        setters = {
            "position": "set_rate_position_async",
            "battery": "set_rate_battery_async",
            "status": "set_rate_landed_state_async",
        }
        if kind not in setters:
            raise ValueError(f"kind must be one of {sorted(setters)}, got {kind!r}")
        self._ensure_open()
        setter = getattr(tel, setters[kind])
        fut, resolve = self._bridge.future()
        setter(float(rate_hz), lambda r, _ud: resolve(r))
        async with asyncio.timeout(10.0):
            result = await fut
        if getattr(result, "name", "") != "SUCCESS":
            raise command_rejected(f"sysid {self.sysid}: set rate {kind}", 511, 2)

    # ------------------------------------------------------------------ missions

    def _mission_items(self, plan: MissionPlan) -> list[Any]:
        """MissionRaw items for ``plan`` (the pymavlink vehicle's items), item 0 current
        (MAVSDK refuses an upload without exactly one current item; both autopilots start
        from what the upload then sets)."""
        return [_mission_item(seq, it) for seq, it in enumerate(plan.items)]

    async def upload_mission(self, waypoints: Sequence[Waypoint]) -> None:
        """Upload ``waypoints`` as the vehicle's mission (MissionRaw: MISSION_COUNT, an
        item per request, MISSION_ACK, with MAVSDK's resends) and make its first leg the
        current item (PX4 keeps the item it ended its last mission on across an upload).
        A refusal raises CommandRejected; silence raises LinkTimeout."""
        self._ensure_open()
        if not waypoints:
            raise ValueError("a mission needs at least one waypoint")
        assert self._profile is not None
        plan = plan_mission(self._profile, self.home, waypoints)
        items = self._mission_items(plan)
        mission = self._plugins["mission"]
        async with self._mission_lock:
            await self._action("mission upload", lambda cb: mission.upload_mission_async(items, cb))
            self._mission_seq = None  # the next MISSION_CURRENT says
            self._plan = plan
        await self.set_mission_index(0)

    async def start_mission(self) -> None:
        """Fly the mission from its current leg: MissionRaw's start (DO_SET_MODE to the
        mission mode: ArduPilot AUTO, PX4 AUTO.MISSION)."""
        self._ensure_open()
        await self._action("start mission", self._plugins["mission"].start_mission_async)
        prof = self._profile
        assert prof is not None
        self._custom_mode = prof.modes[prof.mission_mode]  # the next HEARTBEAT confirms
        self._status_changed()

    async def set_mission_index(self, index: int) -> None:
        """Go on with leg ``index`` at once: DO_SET_MISSION_CURRENT (ArduPilot), or, where
        that command is UNSUPPORTED (PX4), the MISSION_SET_CURRENT message until a
        MISSION_CURRENT shows it."""
        if index < 0:
            raise ValueError(f"index must be >= 0, got {index!r}")
        self._ensure_open()
        assert self._profile is not None
        seq = leg_seq(self._plan, index, self._profile.mission_offset)
        try:
            await self._command_long(CMD_DO_SET_MISSION_CURRENT, float(seq))
        except CommandRejected as exc:
            if getattr(exc, "result", None) != MAV_RESULT_UNSUPPORTED:
                raise
            await self._set_current_message(seq)
        self._mission_seq = seq

    async def _set_current_message(self, seq: int) -> None:
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        fields = {"target_system": self.sysid, "target_component": 1, "seq": seq}
        msg = MavlinkMessage(message_name="MISSION_SET_CURRENT", system_id=0, component_id=0,
                             target_system_id=self.sysid, target_component_id=1,
                             fields_json=json.dumps(fields))  # fmt: skip
        direct = self._plugins["direct"]
        for _ in range(MISSION_TRIES):
            seen = self._mission_seen
            direct.send_message(msg)  # queued at once (no callback form)
            if await self._mission_current_after(
                seen, MISSION_TRY_S, lambda: self._mission_seq == seq
            ):
                return
        raise LinkTimeout(f"sysid {self.sysid}: MISSION_SET_CURRENT {seq} not confirmed")

    async def _mission_current_after(
        self, seen: int, wait_s: float, pred: Callable[[], bool] = lambda: True
    ) -> bool:
        """Whether a MISSION_CURRENT (with ``pred``) came after the ``seen``-th, waiting up
        to ``wait_s`` wall seconds."""
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(wait_s):
                while not (self._mission_seen != seen and pred()) and not self._closed:
                    self._updated.clear()
                    await self._updated.wait()
        return self._mission_seen != seen and pred()

    async def refresh_mission_index(self) -> int | None:
        """REQUEST_MESSAGE MISSION_CURRENT and wait for it (MAVSDK's command pacing)."""
        self._ensure_open()
        seen = self._mission_seen
        with contextlib.suppress(LinkError):
            await self._command_long(CMD_REQUEST_MESSAGE, float(MSG_MISSION_CURRENT))
        if await self._mission_current_after(seen, MISSION_TRIES * MISSION_TRY_S):
            return self.mission_index
        return None

    # ------------------------------------------------------------------ raw commands

    async def _send_command(self, name: str, fields: dict[str, Any]) -> None:
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        self._ensure_open()
        msg = MavlinkMessage(
            message_name=name,
            system_id=0,
            component_id=0,
            target_system_id=self.sysid,
            target_component_id=1,
            fields_json=json.dumps(fields),
        )
        fut, resolve = self._bridge.future()
        self._plugins["direct"].send_command_async(msg, lambda r, ack, _ud: resolve((r, ack)))
        try:
            async with asyncio.timeout(30.0):
                result, ack = await fut
        except TimeoutError:
            raise LinkTimeout(f"sysid {self.sysid}: MAVSDK {name} never answered") from None
        command = int(fields["command"])
        if getattr(result, "name", "") != "SUCCESS":
            raise LinkTimeout(f"sysid {self.sysid}: no COMMAND_ACK for {command}: {result!r}")
        mav_result = int(self._fields(ack).get("result", MAV_RESULT_FAILED))
        if mav_result != 0:
            raise command_rejected(f"sysid {self.sysid}: command {command}", command, mav_result)

    async def _command_long(self, command: int, *params: float) -> None:
        p = [*params, *([0.0] * (7 - len(params)))]
        fields = {"target_system": self.sysid, "target_component": 1, "command": command,
                  "confirmation": 0, **{f"param{i + 1}": v for i, v in enumerate(p)}}  # fmt: skip
        await self._send_command("COMMAND_LONG", fields)

    async def _command_int(
        self,
        command: int,
        frame: int,
        params: tuple[float, float, float, float],
        xyz: tuple[int, int, float],
    ) -> None:
        fields: dict[str, Any] = {
            "target_system": self.sysid,
            "target_component": 1,
            "frame": frame,
            "command": command,
            "current": 0,
            "autocontinue": 0,
            **{f"param{i + 1}": v for i, v in enumerate(params)},
            "x": xyz[0],
            "y": xyz[1],
            "z": xyz[2],
        }
        await self._send_command("COMMAND_INT", fields)


def _mission_item(seq: int, it: PlannedItem) -> Any:
    """A MissionRaw item: MISSION_ITEM_INT's fields (autocontinue)."""
    from mavsdk.plugins.mission_raw import MissionItem

    p1, p2, p3, p4 = it.params
    return MissionItem(seq=seq, frame=it.frame, command=it.command, current=int(seq == 0),
                       autocontinue=1, param1=p1, param2=p2, param3=p3, param4=p4,
                       x=it.x, y=it.y, z=it.z, mission_type=0)  # fmt: skip


def _raise_for(sysid: int, what: str, result: Any) -> None:
    """Map an ActionResult/GripperResult to LinkTimeout / CommandRejected."""
    name = getattr(result, "name", str(result))
    if name == "SUCCESS":
        return
    if name in ("TIMEOUT", "NO_SYSTEM", "CONNECTION_ERROR"):
        raise LinkTimeout(f"sysid {sysid}: MAVSDK {what}: {name}")
    mav = {
        "BUSY": MAV_RESULT_TEMPORARILY_REJECTED,
        "UNSUPPORTED": MAV_RESULT_UNSUPPORTED,
        "FAILED": MAV_RESULT_FAILED,
    }.get(name, MAV_RESULT_DENIED)
    raise command_rejected(f"sysid {sysid}: MAVSDK {what} ({name})", None, mav)


async def open_mavsdk_vehicles(
    stack: AsyncExitStack, urls: Sequence[str], n: int, *, speedup: float = 1.0
) -> list[Vehicle]:
    """``n`` MAVSDK vehicles on one network over ``urls``, entered (on ``stack``) and
    ready, in sysid order (what ``fleet run --vehicle-backend mavsdk`` flies)."""
    net = await stack.enter_async_context(MavsdkNetwork(urls, speedup=speedup))
    sysids = (await net.discover(n, timeout_s=15.0))[:n]
    vehicles: list[Vehicle] = []
    for i, sysid in enumerate(sysids):
        v = await net.vehicle(sysid, uav_id=i)
        vehicles.append(await stack.enter_async_context(v))
    await asyncio.gather(*(v.wait_ready(timeout_s=120.0) for v in vehicles))
    return vehicles


async def open_mavsdk_vehicle(
    stack: AsyncExitStack,
    url: str,
    sysid: int | None,
    *,
    uav_id: int,
    speedup: float = 1.0,
) -> Vehicle:
    """One MAVSDK vehicle (``fleet agent --vehicle-backend mavsdk``), entered, not yet
    waited for."""
    net = await stack.enter_async_context(MavsdkNetwork([url], speedup=speedup))
    v = await net.vehicle(sysid, uav_id=uav_id, timeout_s=30.0)
    return await stack.enter_async_context(v)
