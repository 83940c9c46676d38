"""The emulated fleet: vehicles, links, the shared scaled clock and the background loops.

``async with EmulatedFleet(config) as fleet`` binds the UDP sockets (or listens on the TCP
serial ports) and starts two named tasks in a TaskGroup owned by the fleet:

* ``mav_sim[fleet].telemetry_loop`` sends every vehicle's streams from one heap of due
  times (wall clock, random phase per vehicle and message, drift-free ``due += period``);
* ``mav_sim[fleet].physics_loop`` advances vehicles whose state changes with time at 10 Hz
  wall (timers, failsafes and injected faults fire at their exact sim time, see
  ``_vehicle``) and checks the GCS-loss failsafe.

Physics is exact between calls, so telemetry and commands always see the state at the
current sim time whatever the speedup. Sim time comes from the fleet's own scaled clock or
from a clock shared with the controller (``EmulatedFleet(config, clock=...)``).
"""

from __future__ import annotations

import asyncio
import heapq
import math
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from mav_sim._config import EmulatorConfig
from mav_sim._link import Link, Tlog, mavlink2, setup_signing
from mav_sim._mission import MAX_ITEMS, MissionItem, MissionUpload
from mav_sim._profiles import PROFILES
from mav_sim._tcp import FanOut, TcpSerial
from mav_sim._vehicle import INJECTIONS, EmulatedVehicle, VehicleState

__all__ = ["EmulatedFleet", "Endpoint", "SimClock"]

M = mavlink2
MSG_HEARTBEAT = M.MAVLINK_MSG_ID_HEARTBEAT
MSG_BATTERY_STATUS = M.MAVLINK_MSG_ID_BATTERY_STATUS
MSG_AUTOPILOT_VERSION = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
MSG_NAMED_VALUE_FLOAT = M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT

_TICK_S = 0.002  # telemetry due within this much of now goes out in the same wake-up
_PHYSICS_PERIOD_S = 0.1


@dataclass(frozen=True, slots=True, kw_only=True)
class Endpoint:
    """What a client connects to for some vehicles.

    UDP: ``pymavlink_url`` and ``mavsdk_url`` listen on the port the vehicles send to.
    TCP (``tcp_port``): they connect to SERIAL0; ``serial1_url`` is the second port.
    """

    port: int
    sysids: tuple[int, ...]
    pymavlink_url: str
    mavsdk_url: str
    serial1_url: str | None = None


class SimClock(Protocol):
    """A clock the emulator can share with a controller: ``now()`` in sim seconds and its
    ``speedup`` (sim seconds per wall second), like ``fleet_controller``'s ScaledClock."""

    speedup: float

    def now(self) -> float:  # pragma: no cover - protocol
        """Sim seconds."""
        ...


class _OwnClock:
    """Sim time = speedup x wall time since start (monotonic)."""

    __slots__ = ("speedup", "t0")

    def __init__(self, speedup: float) -> None:
        self.speedup = speedup
        self.t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self.t0) * self.speedup


class _Clock:
    """The fleet's view of time: sim seconds from ``clock``, wall seconds from the event
    loop the fleet runs in (``time.monotonic`` for asyncio's loops; a virtual-time loop's
    own time, so that telemetry rates follow it too)."""

    __slots__ = ("clock", "loop")

    def __init__(self, clock: SimClock) -> None:
        self.clock = clock
        self.loop: asyncio.AbstractEventLoop | None = None

    @property
    def speedup(self) -> float:
        return float(self.clock.speedup)

    def wall_s(self) -> float:
        return time.monotonic() if self.loop is None else self.loop.time()

    def sim_s(self) -> float:
        return float(self.clock.now())


class EmulatedFleet:
    """Many emulated multicopters in one asyncio process (an async context manager).

    Attributes
    ----------
    vehicles : list of EmulatedVehicle
        Ground truth (``vehicles[i].state()`` for a snapshot). Tests and the simulation
        may read it; controllers must talk MAVLink.
    endpoints : list of Endpoint
        One per link (one per vehicle, or one shared).

    Parameters
    ----------
    config : EmulatorConfig
        What to emulate.
    clock : SimClock or None
        Where sim time comes from (``now()``, ``speedup``), e.g. the controller's clock so
        that both agree on "now"; default: the fleet's own clock, ``config.speedup`` x the
        wall time since the fleet was made. Telemetry rates follow the event loop's time
        (wall time, or a test loop's virtual time).
    """

    def __init__(self, config: EmulatorConfig, *, clock: SimClock | None = None) -> None:
        if not isinstance(config, EmulatorConfig):
            raise TypeError(f"config must be an EmulatorConfig, got {config!r}")
        if clock is not None and not (
            callable(getattr(clock, "now", None)) and hasattr(clock, "speedup")
        ):
            raise TypeError(f"clock must have now() and speedup, got {clock!r}")
        self.config = config
        self.vehicles: list[EmulatedVehicle] = []
        self.links: list[Any] = []
        self.endpoints: list[Endpoint] = []
        self._clock = _Clock(clock if clock is not None else _OwnClock(config.speedup))
        self._rng = np.random.default_rng(config.seed)
        self._heap: list[tuple[float, int, int, int, int]] = []
        self._seq = 0
        self._gen: dict[tuple[int, int], int] = {}
        self._period: dict[tuple[int, int], float] = {}
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._tlog: Tlog | None = None
        self._link_of: list[list[Any]] = []
        self.messages_sent = 0

    # ------------------------------------------------------------------ clock

    def sim_time_s(self) -> float:
        """The fleet's sim time (seconds), from its clock."""
        return self._clock.sim_s()

    def state(self, index: int) -> VehicleState:
        """Ground-truth snapshot of vehicle ``index``."""
        return self.vehicles[index].state()

    # ------------------------------------------------------------------ injected faults

    def inject(
        self, index: int, kind: str, *args: Any, at_s: float | None = None, **kwargs: Any
    ) -> None:
        """Make vehicle ``index`` do ``kind`` at sim time ``at_s`` (default: now).

        The behaviours real autopilots show on their own, on demand, for tests::

            fleet.inject(0, "mode", "RTL")                 # someone else takes over
            fleet.inject(1, "battery_failsafe")            # the autopilot's battery failsafe
            fleet.inject(1, "gcs_loss", action="LAND")     # the GCS-loss failsafe fires
            fleet.inject(2, "disarm", at_s=120.0)          # disarmed (mid-air: lost)
            fleet.inject(0, "ack", mavlink2.MAV_RESULT_TEMPORARILY_REJECTED)  # next command
            fleet.inject(0, "ack", mavlink2.MAV_RESULT_DENIED, 192, count=3)  # 3 gotos
            fleet.inject(0, "soc", 35.0)                   # the battery jumps to 35 %
            fleet.inject(0, "silence", 20.0)               # 20 sim s without a word

        See :meth:`EmulatedVehicle.inject` for each kind; unknown kinds or bad arguments
        raise ValueError at once.
        """
        if kind not in INJECTIONS:
            raise ValueError(f"unknown injection {kind!r}; known: {', '.join(INJECTIONS)}")
        if not 0 <= index < len(self.vehicles):
            raise ValueError(f"no vehicle {index!r} (the fleet has {len(self.vehicles)})")
        v = self.vehicles[index]
        if at_s is None:
            v.inject(kind, *args, **kwargs)
        else:
            v.schedule(float(at_s), kind, *args, **kwargs)
        if v.events:
            self._flush_events(v)

    @property
    def rejected_unsigned(self) -> int:
        """Frames dropped by signing checks, over all links."""
        return sum(link.rejected_unsigned for link in self.links)

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> EmulatedFleet:
        c = self.config
        loop = asyncio.get_running_loop()
        self._clock.loop = loop
        if c.tlog_path is not None:
            self._tlog = Tlog(c.tlog_path)
        try:
            await self._open_links(loop)
        except BaseException:
            self._close_links()
            raise
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        self._tasks = [
            self._tg.create_task(self._telemetry_loop(), name="mav_sim[fleet].telemetry_loop"),
            self._tg.create_task(self._physics_loop(), name="mav_sim[fleet].physics_loop"),
        ]
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        for task in self._tasks:
            task.cancel()
        exc_type = exc_info[0] if exc_info else None
        # Hand a cancellation through (the group may have caused it); any other error of
        # the body propagates by itself, unwrapped.
        passed = exc_info if exc_type is asyncio.CancelledError else (None, None, None)
        try:
            if self._tg is not None:
                await self._tg.__aexit__(*passed)  # type: ignore[arg-type]
        finally:
            self._tg = None
            self._close_links()

    def _close_links(self) -> None:
        for link in self.links:
            if isinstance(link, TcpSerial):
                link.close()
            elif link.transport is not None:
                link.transport.close()
        if self._tlog is not None:
            self._tlog.close()

    async def _open_tcp(self) -> None:
        c = self.config
        assert c.tcp_port is not None
        for i in range(c.n_vehicles):
            ports = []
            for offset in (0, 2):  # SERIAL0, SERIAL1
                serial = TcpSerial(
                    host=c.host,
                    port=c.tcp_port + 10 * i + offset,
                    on_message=self._on_message,
                    signing_key=c.signing_key,
                    tlog=self._tlog,
                )
                await serial.start()
                self.links.append(serial)
                ports.append(serial)
            self._link_of.append(ports)

    async def _open_links(self, loop: asyncio.AbstractEventLoop) -> None:
        c = self.config
        profile = PROFILES[c.autopilot]
        sohs = (
            list(c.soh)
            if c.soh is not None
            else list(self._rng.uniform(c.soh_range[0], c.soh_range[1], c.n_vehicles))
        )
        uids = self._rng.integers(1, 2**63 - 1, size=c.n_vehicles)
        unix_start = time.time() - self._clock.sim_s()
        if c.tcp_port is not None:
            await self._open_tcp()
        else:
            n_links = 1 if c.shared_port else c.n_vehicles
            for j in range(n_links):
                port = c.port if c.shared_port else c.base_port + j
                assert port is not None
                link = Link(
                    remote=(c.host, port),
                    on_message=self._on_message,
                    signing_key=c.signing_key,
                    tlog=self._tlog,
                    wall_time_s=loop.time,
                )
                await loop.create_datagram_endpoint(lambda link=link: link, local_addr=(c.host, 0))
                self.links.append(link)
            for i in range(c.n_vehicles):
                self._link_of.append([self.links[0 if c.shared_port else i]])
        for i in range(c.n_vehicles):
            ports = self._link_of[i]
            sysid = c.sysid(i)
            sink = ports[0].tx() if len(ports) == 1 else FanOut(ports)
            mav = mavlink2.MAVLink(sink, srcSystem=sysid, srcComponent=1)
            if c.signing_key is not None:
                setup_signing(mav, c.signing_key, i % 256)
            v = EmulatedVehicle(
                index=i,
                sysid=sysid,
                config=c,
                profile=profile,
                soh=float(sohs[i]),
                mav=mav,
                sim_time_s=self._clock.sim_s,
                wall_time_s=self._clock.wall_s,
                unix_start_s=unix_start,
                uid=int(uids[i]),
                on_rate_change=self._set_rate,
            )
            self.vehicles.append(v)
            for port in ports:
                port.vehicles[sysid] = v
        now = self._clock.wall_s()
        for v in self.vehicles:
            for msg_id, rate in v.default_rates_hz.items():
                if rate > 0:
                    period = 1.0 / rate
                    first = now + float(self._rng.uniform(0.0, period))
                    if msg_id == MSG_HEARTBEAT:
                        first = now + float(self._rng.uniform(0.0, min(period, 0.05)))
                    self._schedule(v.index, msg_id, period, first)
        if c.tcp_port is not None:
            for ports in self._link_of:
                s0, s1 = ports
                self.endpoints.append(
                    Endpoint(
                        port=s0.port,
                        sysids=tuple(sorted(s0.vehicles)),
                        pymavlink_url=f"tcp:{c.host}:{s0.port}",
                        mavsdk_url=f"tcpout://{c.host}:{s0.port}",
                        serial1_url=f"tcp:{c.host}:{s1.port}",
                    )
                )
            return
        for link in self.links:
            port = link.remote[1]
            self.endpoints.append(
                Endpoint(
                    port=port,
                    sysids=tuple(sorted(link.vehicles)),
                    pymavlink_url=f"udpin:{c.host}:{port}",
                    mavsdk_url=f"udpin://{c.host}:{port}",
                )
            )

    # ------------------------------------------------------------------ telemetry

    def _schedule(self, index: int, msg_id: int, period: float, first_due: float) -> None:
        key = (index, msg_id)
        gen = self._gen.get(key, 0) + 1
        self._gen[key] = gen
        self._period[key] = period
        self._seq += 1
        heapq.heappush(self._heap, (first_due, self._seq, index, msg_id, gen))

    def _set_rate(self, vehicle: EmulatedVehicle, msg_id: int, period: float | None) -> None:
        key = (vehicle.index, msg_id)
        if period is None:
            self._gen[key] = self._gen.get(key, 0) + 1
            self._period.pop(key, None)
            return
        self._schedule(vehicle.index, msg_id, period, self._clock.wall_s() + period)

    def send_now(self, vehicle: EmulatedVehicle, msg_id: int) -> None:
        """Encode and send message ``msg_id`` of ``vehicle`` at once."""
        if vehicle.silent:
            return
        vehicle.mav.send(vehicle.build(msg_id))
        self.messages_sent += 1
        if (
            msg_id == MSG_BATTERY_STATUS
            and (vehicle.index, MSG_NAMED_VALUE_FLOAT) not in self._period
        ):
            # BATT_SOC rides along with each BATTERY_STATUS, unless asked for as a stream of
            # its own (SET_MESSAGE_INTERVAL): then once, at its own rate, not twice.
            vehicle.mav.send(vehicle.soc_message())
            self.messages_sent += 1

    def _flush_events(self, vehicle: EmulatedVehicle) -> None:
        while vehicle.events and not vehicle.silent:
            text = vehicle.events.pop(0)
            low = text.lower()
            if text.startswith("EMERGENCY"):
                severity = M.MAV_SEVERITY_EMERGENCY
            elif "failsafe" in low or "battery" in low or "denied" in low or "prearm" in low:
                severity = M.MAV_SEVERITY_WARNING
            else:
                severity = M.MAV_SEVERITY_INFO
            vehicle.mav.statustext_send(severity, text.encode()[:50])
            if severity == M.MAV_SEVERITY_EMERGENCY:
                self.send_now(vehicle, MSG_HEARTBEAT)
        while vehicle.mission_out and not vehicle.silent:
            msg_id, seq = vehicle.mission_out.pop(0)
            if msg_id == M.MAVLINK_MSG_ID_MISSION_ITEM_REACHED:
                vehicle.mav.mission_item_reached_send(seq)
            else:
                vehicle.mav.mission_current_send(seq, len(vehicle.mission))
            self.messages_sent += 1

    async def _telemetry_loop(self) -> None:
        heap = self._heap
        vehicles = self.vehicles
        clock = self._clock
        while True:
            now = clock.wall_s()
            horizon = now + _TICK_S
            sim_now = clock.sim_s()
            while heap and heap[0][0] <= horizon:
                due, _, index, msg_id, gen = heapq.heappop(heap)
                key = (index, msg_id)
                if self._gen.get(key) != gen:
                    continue
                v = vehicles[index]
                if v.silent:
                    continue
                v.advance_to(sim_now)
                self.send_now(v, msg_id)
                if v.events or v.mission_out:  # what the advance made it say, now
                    self._flush_events(v)
                period = self._period[key]
                nxt = due + period
                if nxt < now:  # fell behind (e.g. a stalled loop): skip, never burst
                    nxt = now + period * float(self._rng.uniform(0.5, 1.0))
                self._seq += 1
                heapq.heappush(heap, (nxt, self._seq, index, msg_id, gen))
            delay = heap[0][0] - clock.wall_s() if heap else 0.1
            await asyncio.sleep(min(max(delay, 0.0), 0.1))

    async def _physics_loop(self) -> None:
        clock = self._clock
        while True:
            sim_now = clock.sim_s()
            wall = clock.wall_s()
            for v in self.vehicles:
                if v.needs_advance:
                    v.advance_to(sim_now)
                v.check_timers(wall)
                if v.events or v.mission_out:
                    self._flush_events(v)
            await asyncio.sleep(_PHYSICS_PERIOD_S)

    # ------------------------------------------------------------------ receive

    def _on_message(self, link: Link, msg: Any, addr: tuple[str, int]) -> None:
        msg_id = msg.get_msgId()
        if msg_id < 0:
            return  # BAD_DATA / unknown
        src_sys = msg.get_srcSystem()
        src_comp = msg.get_srcComponent()
        if src_sys in link.vehicles and src_comp == 1:
            return  # our own traffic echoed back
        if msg_id == MSG_HEARTBEAT:  # HEARTBEAT of a GCS/controller: the link is alive
            link.last_gcs_heartbeat_wall_s = self._clock.wall_s()
            for v in link.vehicles.values():
                v.note_gcs_heartbeat(src_sys, msg.type)
            return
        target = getattr(msg, "target_system", 0)
        if target == 0:
            targets = list(link.vehicles.values())
        else:
            v = link.vehicles.get(target)
            if v is None:
                return
            targets = [v]
        target_comp = getattr(msg, "target_component", 0)
        if target_comp not in (0, 1):
            return
        for v in targets:
            if v.lost or v.silent:
                continue  # a lost (or silenced) vehicle answers nothing
            self._dispatch(v, msg, msg_id, src_sys, src_comp)
            if v.events or v.mission_out:
                self._flush_events(v)

    def _dispatch(
        self, v: EmulatedVehicle, msg: Any, msg_id: int, src_sys: int, src_comp: int
    ) -> None:
        mav = v.mav
        if msg_id == M.MAVLINK_MSG_ID_COMMAND_LONG:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            self._command(v, msg.command, p, None, None, src_sys, src_comp)
        elif msg_id == M.MAVLINK_MSG_ID_COMMAND_INT:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, math.nan, math.nan, msg.z)
            self._command(v, msg.command, p, msg.frame, (msg.x, msg.y), src_sys, src_comp)
        elif msg_id == M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT:
            v.handle_setpoint(
                msg.coordinate_frame, msg.type_mask, msg.lat_int, msg.lon_int, msg.alt
            )
        elif msg_id == M.MAVLINK_MSG_ID_SET_MODE:
            result = v.set_mode_custom(msg.base_mode, msg.custom_mode)
            mav.command_ack_send(M.MAV_CMD_DO_SET_MODE, result, 0, 0, src_sys, src_comp)
        elif msg_id == M.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            name = _param_name(msg.param_id)
            if msg.param_index >= 0:
                if msg.param_index < len(v.param_order):
                    self._send_param(v, v.param_order[msg.param_index])
            elif name in v.params:
                self._send_param(v, name)
        elif msg_id == M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            for name in v.param_order:
                self._send_param(v, name)
        elif msg_id == M.MAVLINK_MSG_ID_PARAM_SET:
            name = _param_name(msg.param_id)
            if name in v.params:
                v.set_param(name, float(msg.param_value))
                self._send_param(v, name)
        elif msg_id == M.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:
                mav.timesync_send(int(self._clock.sim_s() * 1e9), msg.ts1)
        elif msg_id == M.MAVLINK_MSG_ID_PING:
            if msg.target_system == 0:
                mav.ping_send(msg.time_usec, msg.seq, src_sys, src_comp)
        elif msg_id in _MISSION_MESSAGES:
            self._mission_message(v, msg, msg_id, src_sys, src_comp)
        elif msg_id == M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM:  # legacy: position + status
            rate = msg.req_message_rate if msg.start_stop else 0
            max_hz = self.config.telemetry_rates.max_rate_hz
            period = 1.0 / min(rate, max_hz) if rate > 0 else None
            for stream in _LEGACY_STREAMS:
                self._set_rate(v, stream, period)

    def _command(
        self,
        v: EmulatedVehicle,
        command: int,
        p: tuple[float, ...],
        frame: int | None,
        xy: tuple[int, int] | None,
        src_sys: int,
        src_comp: int,
    ) -> None:
        injected = v.take_ack_override(command)
        if injected is not None and injected != M.MAV_RESULT_IN_PROGRESS:
            v.mav.command_ack_send(command, injected, 0, 0, src_sys, src_comp)
            return
        if injected is not None:
            v.mav.command_ack_send(command, injected, 50, 0, src_sys, src_comp)
        result, replies = v.handle_command(command, p, frame, xy)
        v.mav.command_ack_send(command, result, 0, 0, src_sys, src_comp)
        for msg_id in replies:
            if msg_id == MSG_AUTOPILOT_VERSION:
                v.mav.send(v.build(msg_id))
            else:
                self.send_now(v, msg_id)

    def _mission_message(
        self, v: EmulatedVehicle, msg: Any, msg_id: int, src_sys: int, src_comp: int
    ) -> None:
        """The mission protocol (see :mod:`mav_sim._mission`)."""
        mav = v.mav
        mission_type = getattr(msg, "mission_type", M.MAV_MISSION_TYPE_MISSION)
        if msg_id == M.MAVLINK_MSG_ID_MISSION_SET_CURRENT:
            if not v.set_mission_current(int(msg.seq)):
                v.mission_out.append((M.MAVLINK_MSG_ID_MISSION_CURRENT, v.mission_current))
            return
        if mission_type != M.MAV_MISSION_TYPE_MISSION:
            if msg_id != M.MAVLINK_MSG_ID_MISSION_ACK:
                mav.mission_ack_send(src_sys, src_comp, M.MAV_MISSION_UNSUPPORTED, mission_type)
            return
        if msg_id == M.MAVLINK_MSG_ID_MISSION_COUNT:
            count = int(msg.count)
            if count > MAX_ITEMS:
                mav.mission_ack_send(src_sys, src_comp, M.MAV_MISSION_NO_SPACE)
                return
            if count == 0:
                v.upload = None
                v.set_mission([])
                mav.mission_ack_send(src_sys, src_comp, M.MAV_MISSION_ACCEPTED)
                return
            v.upload = MissionUpload((src_sys, src_comp), count)
            mav.mission_request_int_send(src_sys, src_comp, 0)
        elif msg_id in (M.MAVLINK_MSG_ID_MISSION_ITEM_INT, M.MAVLINK_MSG_ID_MISSION_ITEM):
            up = v.upload
            item = MissionItem.from_message(msg, degrees=msg_id == M.MAVLINK_MSG_ID_MISSION_ITEM)
            if up is None or up.partner != (src_sys, src_comp):
                if up is None and item.seq == len(v.mission) - 1:  # our last ACK was lost
                    mav.mission_ack_send(src_sys, src_comp, M.MAV_MISSION_ACCEPTED)
                return
            result = up.take(item)
            if result is None:
                mav.mission_request_int_send(src_sys, src_comp, up.expected)
                return
            v.upload = None
            if result == M.MAV_MISSION_ACCEPTED:
                v.set_mission(up.items)
            mav.mission_ack_send(src_sys, src_comp, result)
        elif msg_id == M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL:
            v.upload = None
            v.set_mission([])
            mav.mission_ack_send(src_sys, src_comp, M.MAV_MISSION_ACCEPTED)
        elif msg_id == M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            mav.mission_count_send(src_sys, src_comp, len(v.mission))
        elif msg_id in (M.MAVLINK_MSG_ID_MISSION_REQUEST_INT, M.MAVLINK_MSG_ID_MISSION_REQUEST):
            seq = int(msg.seq)
            if 0 <= seq < len(v.mission):
                it = v.mission[seq]
                mav.mission_item_int_send(
                    src_sys, src_comp, it.seq, it.frame, it.command,
                    int(seq == v.mission_current), it.autocontinue,
                    it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z,
                )  # fmt: skip
            else:
                mav.mission_ack_send(src_sys, src_comp, M.MAV_MISSION_INVALID_SEQUENCE)

    def _send_param(self, v: EmulatedVehicle, name: str) -> None:
        v.mav.param_value_send(
            name.encode(), v.params[name], 9, len(v.param_order), v.param_order.index(name)
        )


_MISSION_MESSAGES = frozenset(
    {
        M.MAVLINK_MSG_ID_MISSION_COUNT,
        M.MAVLINK_MSG_ID_MISSION_ITEM_INT,
        M.MAVLINK_MSG_ID_MISSION_ITEM,
        M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL,
        M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST,
        M.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
        M.MAVLINK_MSG_ID_MISSION_REQUEST,
        M.MAVLINK_MSG_ID_MISSION_SET_CURRENT,
        M.MAVLINK_MSG_ID_MISSION_ACK,
    }
)

_LEGACY_STREAMS = (
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    M.MAVLINK_MSG_ID_SYS_STATUS,
    M.MAVLINK_MSG_ID_BATTERY_STATUS,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
)


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]
