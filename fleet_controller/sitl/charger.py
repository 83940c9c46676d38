"""A ground charger for SITL copters: the paper's charging curve on a real autopilot.

SITL batteries never charge (ArduPilot reads 100 % again only after a restart; PX4's SIH
battery jumps to 100 % at every disarm). While a copter is landed and disarmed at its FC
(within ``radius_m`` of it), :class:`Charger` applies the closed-form charging curve of
:mod:`energy` (``SoC(t) = 100 - (100 - SoC_0) exp(-t / T_c)``) in the copter's own sim time
(its ``time_boot_ms``), on a MAVLink connection of its own, so it never competes with the
agent's link:

- **ArduPilot**: TCP SERIAL1 (``5762 + 10 i``). The charge is set with
  ``MAV_CMD_BATTERY_RESET`` (param1 battery mask 1, param2 remaining percent), which
  ArduPilot applies at once. In flight ArduPilot integrates the copter's own current against
  ``BATT_CAPACITY``, which the launcher scales by the hidden SoH.
- **PX4**: PX4 does not handle MAV_CMD_BATTERY_RESET (UNSUPPORTED) and its simulated battery
  resets to 100 % at disarm, so the launcher starts PX4 with ``SIM_BAT_ENABLE 0`` and the
  charger *is* the battery: it sends BATTERY_STATUS as a smart battery (the vehicle's system
  id, component ``MAV_COMP_ID_BATTERY``) to PX4's GCS UDP port ``18570 + N``, draining at
  the paper's hover rate for the hidden SoH while airborne and charging on the ground at
  the FC. PX4 reports that charge to every link and runs its battery failsafes on it.

The agents see only what the autopilot reports. The charger sends no HEARTBEAT, so it
never counts as a ground station for the GCS-loss failsafes.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from energy import DEFAULT_PARAMS, EnergyParams, discharge_rate_pct_s, soc_after_charging
from energy.geo import ground_distance_m

__all__ = ["ChargedVehicle", "Charger", "ChargerStatus"]

log = logging.getLogger("fleet_controller.sitl.charger")

M = mavlink2
CHARGER_SYSID = 253  # not 255 (MAV_GCS_SYSID): the charger is no ground station
CHARGER_COMPID = 191
_AIRBORNE = frozenset(
    {M.MAV_LANDED_STATE_IN_AIR, M.MAV_LANDED_STATE_TAKEOFF, M.MAV_LANDED_STATE_LANDING}
)
#: what the charger reads; everything else a link streams is switched off
_WANTED = frozenset(
    {
        M.MAVLINK_MSG_ID_HEARTBEAT,
        M.MAVLINK_MSG_ID_SYS_STATUS,
        M.MAVLINK_MSG_ID_SYSTEM_TIME,
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        M.MAVLINK_MSG_ID_BATTERY_STATUS,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        M.MAVLINK_MSG_ID_HOME_POSITION,
        M.MAVLINK_MSG_ID_COMMAND_ACK,
        M.MAVLINK_MSG_ID_PARAM_VALUE,
        M.MAVLINK_MSG_ID_STATUSTEXT,
    }
)
_STREAMS_HZ = {  # sim-time rates (ArduPilot counts stream rates in sim time)
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
}
_PX4_CELLS = 4  # BAT1_N_CELLS of the SIH quad
_PX4_CELL_V = (3.5, 4.05)  # empty, full (BAT1_V_EMPTY / BAT1_V_CHARGED defaults)


@dataclass(frozen=True, slots=True, kw_only=True)
class ChargedVehicle:
    """One SITL copter the charger looks after.

    Parameters
    ----------
    index : int
        Position in the fleet (the agent's UAV id).
    sysid : int
        MAVLink system id of the autopilot.
    autopilot : {"ardupilot", "px4"}
        Which way the charge is applied.
    host, port : str, int
        The charger's own link: ArduPilot SERIAL1 (TCP), PX4 GCS port (UDP).
    fc_lat_deg, fc_lon_deg : float
        Where the charger stands (the copter's home at launch).
    soh : float
        The battery's hidden state of health (PX4: sets the drain rate).
    capacity_mah : float
        ArduPilot's ``BATT_CAPACITY``, to turn consumed mAh into a SoC.
    initial_soc_percent : float, default 100
        Charge at launch.
    """

    index: int
    sysid: int
    autopilot: str
    host: str
    port: int
    fc_lat_deg: float
    fc_lon_deg: float
    soh: float
    capacity_mah: float = 0.0
    initial_soc_percent: float = 100.0

    def __post_init__(self) -> None:
        if self.autopilot not in ("ardupilot", "px4"):
            raise ValueError(f"autopilot must be 'ardupilot' or 'px4', got {self.autopilot!r}")
        if not 0.0 < self.soh <= 1.0:
            raise ValueError(f"soh must be in (0, 1], got {self.soh!r}")
        if self.autopilot == "ardupilot" and not self.capacity_mah > 0:
            raise ValueError(f"capacity_mah must be > 0 for ArduPilot, got {self.capacity_mah!r}")
        if not 0.0 <= self.initial_soc_percent <= 100.0:
            raise ValueError(
                f"initial_soc_percent must be in [0, 100], got {self.initial_soc_percent!r}"
            )


@dataclass(slots=True)
class ChargerStatus:
    """What the charger knows of one copter (for the CLI, tests and logs)."""

    armed: bool | None = None
    landed_state: int | None = None
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    time_s: float | None = None  #: the copter's sim time (time_boot_ms)
    soc_percent: float = math.nan  #: the charge as the charger sees (ArduPilot) or sets it (PX4)
    soc_time_s: float | None = None  #: the copter's sim time ``soc_percent`` refers to
    #: ``(soc_time_s, soc_percent)`` set in one step (safe to read from another thread)
    soc_sample: tuple[float, float] | None = None
    charging: bool = False
    resets_sent: int = 0
    messages: int = 0
    params: dict[str, float] = field(default_factory=dict)


class _Conn:
    """One MAVLink connection of the charger (asyncio; TCP with reconnects, or UDP)."""

    def __init__(self, vehicle: ChargedVehicle, on_message: Any) -> None:
        self.v = vehicle
        self._on_message = on_message
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.mav = mavlink2.MAVLink(self, srcSystem=CHARGER_SYSID, srcComponent=CHARGER_COMPID)
        self.battery = mavlink2.MAVLink(self, srcSystem=vehicle.sysid, srcComponent=180)
        self._writer: asyncio.StreamWriter | None = None
        self._udp: asyncio.DatagramTransport | None = None
        self.connected = asyncio.Event()

    # the pymavlink encoders' "file"
    def write(self, buf: bytes) -> None:
        try:
            if self._udp is not None:
                self._udp.sendto(buf, (self.v.host, self.v.port))
            elif self._writer is not None and not self._writer.is_closing():
                self._writer.write(buf)
        except OSError as exc:  # the autopilot went away: the loop reconnects
            log.debug("copter %d: send failed: %s", self.v.index, exc)

    def feed(self, data: bytes) -> None:
        try:
            msgs = self.parser.parse_buffer(data) or []
        except Exception:  # a broken frame must not stop the charger
            return
        for msg in msgs:
            try:
                self._on_message(msg)
            except Exception:
                log.exception("copter %d: bad message %s", self.v.index, msg)

    async def run(self) -> None:
        if self.v.autopilot == "px4":
            await self._run_udp()
        else:
            await self._run_tcp()

    async def _run_tcp(self) -> None:
        while True:
            try:
                reader, writer = await asyncio.open_connection(self.v.host, self.v.port)
            except OSError:
                await asyncio.sleep(0.5)
                continue
            self._writer = writer
            self.parser = mavlink2.MAVLink(None)
            self.connected.set()
            try:
                while data := await reader.read(65536):
                    self.feed(data)
            except OSError:
                pass
            finally:
                self.connected.clear()
                self._writer = None
                writer.close()
                with contextlib.suppress(OSError):
                    await writer.wait_closed()
            await asyncio.sleep(0.5)

    async def _run_udp(self) -> None:
        loop = asyncio.get_running_loop()
        conn = self

        class _Proto(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
                conn.feed(data)

            def error_received(self, exc: Exception) -> None:
                pass  # nobody listens yet

        transport, _ = await loop.create_datagram_endpoint(_Proto, local_addr=("127.0.0.1", 0))
        self._udp = transport  # type: ignore[assignment]
        self.connected.set()
        try:
            await asyncio.Event().wait()
        finally:
            transport.close()
            self._udp = None


class Charger:
    """The ground charger of a SITL fleet (an async context manager owning its tasks).

    Parameters
    ----------
    vehicles : sequence of ChargedVehicle
        The copters, each with the charger's own link to it.
    energy : EnergyParams
        The paper's constants (charger power and efficiency, capacity, power model).
    radius_m : float, default 25
        How close to its FC a landed, disarmed copter must be to charge.
    speedup : float, default 1
        The SITL speedup; only sets how often the PX4 battery is sent (PX4 wants one
        within 5 sim s).
    """

    def __init__(
        self,
        vehicles: Sequence[ChargedVehicle],
        *,
        energy: EnergyParams = DEFAULT_PARAMS,
        radius_m: float = 25.0,
        speedup: float = 1.0,
    ) -> None:
        if not (math.isfinite(radius_m) and radius_m > 0):
            raise ValueError(f"radius_m must be finite and > 0, got {radius_m!r}")
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup must be finite and > 0, got {speedup!r}")
        self.vehicles = tuple(vehicles)
        self.energy = energy
        self.radius_m = float(radius_m)
        self.speedup = float(speedup)
        self.status = [
            ChargerStatus(soc_percent=v.initial_soc_percent if v.autopilot == "px4" else math.nan)
            for v in self.vehicles
        ]
        self._conns = [_Conn(v, self._handler(i)) for i, v in enumerate(self.vehicles)]
        self._session: list[tuple[float, float] | None] = [None] * len(self.vehicles)
        self._last_sent: list[float] = [-math.inf] * len(self.vehicles)
        self._silenced: list[dict[int, float]] = [{} for _ in self.vehicles]
        self._param_waiters: list[dict[str, list[asyncio.Future[float]]]] = [
            {} for _ in self.vehicles
        ]
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task[None]] = []

    def __repr__(self) -> str:
        return f"Charger({len(self.vehicles)} copters, radius_m={self.radius_m:g})"

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> Charger:
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        for i, conn in enumerate(self._conns):
            self._tasks.append(self._tg.create_task(conn.run(), name=f"sitl.charger[{i}].link"))
            self._tasks.append(self._tg.create_task(self._loop(i), name=f"sitl.charger[{i}].loop"))
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        assert self._tg is not None
        for task in self._tasks:
            task.cancel()
        exc_type = exc_info[0] if exc_info else None
        passed = exc_info if exc_type is asyncio.CancelledError else (None, None, None)
        try:
            await self._tg.__aexit__(*passed)  # type: ignore[arg-type]
        finally:
            self._tg = None
            self._tasks = []

    # ------------------------------------------------------------------ queries

    async def param(self, index: int, name: str, *, timeout_s: float = 5.0) -> float:
        """Read parameter ``name`` of copter ``index`` over the charger's link."""
        conn, v = self._conns[index], self.vehicles[index]
        fut: asyncio.Future[float] = asyncio.get_running_loop().create_future()
        self._param_waiters[index].setdefault(name, []).append(fut)
        async with asyncio.timeout(timeout_s):
            await conn.connected.wait()
            while not fut.done():
                conn.mav.param_request_read_send(v.sysid, 1, name.encode(), -1)
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(0.5):
                        await asyncio.shield(fut)
        return fut.result()

    async def reset_soc(self, index: int, soc_percent: float) -> None:
        """Set copter ``index``'s charge now (ArduPilot: MAV_CMD_BATTERY_RESET; PX4: the
        emulated battery), e.g. to start a trial below 100 %."""
        if not (math.isfinite(soc_percent) and 0.0 <= soc_percent <= 100.0):
            raise ValueError(f"soc_percent must be in [0, 100], got {soc_percent!r}")
        v, st, conn = self.vehicles[index], self.status[index], self._conns[index]
        self._session[index] = None
        if v.autopilot == "px4":
            st.soc_percent = float(soc_percent)
            return
        await conn.connected.wait()
        conn.mav.command_long_send(
            v.sysid, 1, M.MAV_CMD_BATTERY_RESET, 0, 1, float(soc_percent), 0, 0, 0, 0, 0
        )
        st.soc_percent = float(soc_percent)
        st.resets_sent += 1

    async def wait_heartbeat(self, index: int, *, timeout_s: float = 60.0) -> None:
        """Until copter ``index`` has sent a HEARTBEAT on the charger's link."""
        async with asyncio.timeout(timeout_s):
            while self.status[index].armed is None:
                await asyncio.sleep(0.05)

    # ------------------------------------------------------------------ receive

    def _handler(self, i: int) -> Any:
        def on_message(msg: Any) -> None:
            v, st = self.vehicles[i], self.status[i]
            msg_id = msg.get_msgId()
            if msg_id < 0 or msg.get_srcSystem() != v.sysid:
                return
            st.messages += 1
            if msg_id not in _WANTED:
                self._silence(i, msg_id)
                return
            t_ms = getattr(msg, "time_boot_ms", None)
            if t_ms is not None:
                st.time_s = max(st.time_s or 0.0, t_ms / 1000.0)
            if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
                if msg.get_srcComponent() == 1 and msg.autopilot != M.MAV_AUTOPILOT_INVALID:
                    st.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            elif msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
                st.landed_state = int(msg.landed_state)
            elif msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
                st.lat_deg, st.lon_deg = msg.lat * 1e-7, msg.lon * 1e-7
            elif msg_id == M.MAVLINK_MSG_ID_BATTERY_STATUS and v.autopilot == "ardupilot":
                if msg.get_srcComponent() == 1 and msg.current_consumed >= 0:
                    st.soc_percent = 100.0 * (1.0 - msg.current_consumed / v.capacity_mah)
                    st.soc_time_s = st.time_s
                    if st.time_s is not None:
                        st.soc_sample = (st.time_s, st.soc_percent)
            elif msg_id == M.MAVLINK_MSG_ID_PARAM_VALUE:
                name = msg.param_id.split("\x00", 1)[0]
                st.params[name] = float(msg.param_value)
                for fut in self._param_waiters[i].pop(name, []):
                    if not fut.done():
                        fut.set_result(float(msg.param_value))

        return on_message

    def _silence(self, i: int, msg_id: int) -> None:
        """Switch off a stream the charger does not need (PX4's GCS link streams ~30)."""
        now = time.monotonic()
        if now - self._silenced[i].get(msg_id, -math.inf) < 5.0:
            return
        self._silenced[i][msg_id] = now
        v, conn = self.vehicles[i], self._conns[i]
        conn.mav.command_long_send(
            v.sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, -1, 0, 0, 0, 0, 0
        )

    # ------------------------------------------------------------------ the charging loop

    async def _loop(self, i: int) -> None:
        v, conn, _st = self.vehicles[i], self._conns[i], self.status[i]
        period = min(0.25, 2.0 / self.speedup)  # PX4 wants a battery within 5 sim s
        asked_streams = -math.inf
        while True:
            await conn.connected.wait()
            now = time.monotonic()
            if now - asked_streams > 10.0:  # ask again after reconnects and reboots
                asked_streams = now
                for msg_id, hz in _STREAMS_HZ.items():
                    interval_us = 1e6 / hz
                    conn.mav.command_long_send(
                        v.sysid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval_us, 0, 0,
                        0, 0, 0,
                    )  # fmt: skip
            if v.autopilot == "px4":
                self._px4_battery(i)
            else:
                self._ardupilot_charge(i)
            await asyncio.sleep(period)

    def _at_fc(self, i: int) -> bool:
        v, st = self.vehicles[i], self.status[i]
        if math.isnan(st.lat_deg):
            return False
        d = ground_distance_m(v.fc_lat_deg, v.fc_lon_deg, st.lat_deg, st.lon_deg)
        return d <= self.radius_m

    def _on_charger(self, i: int) -> bool:
        st = self.status[i]
        return (
            st.armed is False and st.landed_state == M.MAV_LANDED_STATE_ON_GROUND and self._at_fc(i)
        )

    def _ardupilot_charge(self, i: int) -> None:
        v, st, conn = self.vehicles[i], self.status[i], self._conns[i]
        t = st.time_s
        on = self._on_charger(i) and t is not None and not math.isnan(st.soc_percent)
        st.charging = on and st.soc_percent < 99.995
        if not on or t is None:
            self._session[i] = None
            return
        session = self._session[i]
        if session is None or t < session[0]:  # a new session (or the copter rebooted)
            session = self._session[i] = (t, st.soc_percent)
            self._last_sent[i] = -math.inf
        t0, soc0 = session
        soc = float(soc_after_charging(soc0, t - t0, self.energy))
        if soc - self._last_sent[i] >= 0.01 and soc < 100.0:
            conn.mav.command_long_send(
                v.sysid, 1, M.MAV_CMD_BATTERY_RESET, 0, 1, soc, 0, 0, 0, 0, 0
            )
            self._last_sent[i] = soc
            st.resets_sent += 1

    def _px4_battery(self, i: int) -> None:
        v, st, conn = self.vehicles[i], self.status[i], self._conns[i]
        t = st.time_s
        session = self._session[i]
        if t is not None:
            if session is not None and t >= session[0]:
                dt = t - session[0]
                if st.landed_state in _AIRBORNE:
                    rate = float(discharge_rate_pct_s(0.0, v.soh, self.energy))
                    st.soc_percent = max(0.0, st.soc_percent - rate * dt)
                elif self._on_charger(i):
                    st.soc_percent = float(soc_after_charging(st.soc_percent, dt, self.energy))
            self._session[i] = (t, st.soc_percent)
            st.soc_time_s = t
            st.soc_sample = (t, st.soc_percent)
        st.charging = self._on_charger(i) and st.soc_percent < 100.0
        frac = min(max(st.soc_percent / 100.0, 0.0), 1.0)
        lo, hi = _PX4_CELL_V
        cell_mv = round(1000.0 * (lo + (hi - lo) * frac))
        conn.battery.battery_status_send(
            0,
            M.MAV_BATTERY_FUNCTION_ALL,
            M.MAV_BATTERY_TYPE_LIPO,
            32767,
            [cell_mv] * _PX4_CELLS + [65535] * (10 - _PX4_CELLS),
            -1,
            -1,
            -1,
            math.floor(st.soc_percent + 1e-9),
            0,
            M.MAV_BATTERY_CHARGE_STATE_CHARGING if st.charging else M.MAV_BATTERY_CHARGE_STATE_OK,
        )
        st.resets_sent += 1
