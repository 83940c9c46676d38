"""One run skeleton for every command: :func:`open_fleet`.

``fleet run`` (:func:`fleet_controller.runtime.live.run_live`), ``fleet fc`` and ``fleet
agent`` (:mod:`fleet_controller.runtime.split`) all run as::

    async with open_fleet(config, ...) as run:     # everything started, FC subscribed
        on_start(run)
        await run.wait(stop)                       # the horizon, or stop
    metrics = fleet_metrics(run)                   # every vehicle is home (or named)

:func:`open_fleet` owns the TaskGroup and starts what the run needs: the bus (in-process,
or MQTT), the FC's store and clock, the vehicles (given ones, one MAVLink URL, ``connect``
URLs or the embedded emulator), the FC service, the agent services and the orders-file
tailer (:meth:`FcService.watch_orders_file`). On exit, however the block ends, it stops
advertising, stops the agents and brings every airborne vehicle home before anything is
closed.

Also here: :class:`LiveConfig` (a run in the loop), :class:`LiveRun` (what a run is made
of; the dashboard reads it), :func:`fleet_metrics` (the ``--json`` record) and the MQTT
client ids of the split deployment.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import socket
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping, Sequence
from contextlib import AsyncExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet_controller.core.config import SimConfig
from fleet_controller.core.errors import ConfigError, LinkError
from fleet_controller.core.fc import FulfilmentCentre
from fleet_controller.core.messages import UavState
from fleet_controller.core.metrics import summarize
from fleet_controller.core.scenario import build_agents, fleet_soh, order_schedule
from fleet_controller.core.validation import check_number
from fleet_controller.core.vehicle import FLIGHT_RATES_HZ, Vehicle
from fleet_controller.runtime.agent_service import AgentService
from fleet_controller.runtime.clock import ClockView, PacedClock, ScaledClock
from fleet_controller.runtime.fc_service import FcService, random_first_task_id
from fleet_controller.transports.broker import agent_username, fc_username
from fleet_controller.transports.bus import Bus, InProcessBus

__all__ = [
    "EMULATOR_PARAMS",
    "LIVE_DEFAULT_XI",
    "LiveConfig",
    "LiveRun",
    "agent_client_id",
    "check_vehicle_clocks",
    "fc_client_id",
    "fleet_metrics",
    "free_udp_base_port",
    "home_fields",
    "link_config",
    "open_emulated_vehicles",
    "open_fleet",
    "reserve_udp_block",
    "vehicle_clock_rate",
]

log = logging.getLogger("fleet_controller.runtime.fleet")

#: ``fleet run`` aborts at 0.55 x SoC_takeoff unless told otherwise: with the paper's 0.5
#: an aborted vehicle reaches home with exactly 0 %, and a real vehicle's descent and
#: command latency would make it fall short (Sec. 5.3 studies 0.55-0.7 as safety margins).
LIVE_DEFAULT_XI = 0.55


@dataclass(frozen=True, slots=True, kw_only=True)
class LiveConfig:
    """A run in the loop. ``sim`` is the experiment (its ``weeks`` is set from ``hours``)."""

    sim: SimConfig
    hours: float = 24.0
    speedup: float = 200.0
    autopilot: str = "px4"
    #: the FC, home of the embedded emulator's vehicles: (lat, lon) or (lat, lon, alt AMSL)
    home: tuple[float, ...] | None = None
    tlog: str | None = None
    base_port: int | None = None  # None: pick free ports
    connect: tuple[str, ...] = ()
    cruise_alt_m: float = 10.0
    bid_window_s: float = 0.5
    state_dir: str | None = None
    orders_file: str | None = None
    store_path: str | None = None
    signing_key: bytes | None = field(default=None, repr=False)
    signing_state_path: str | None = None
    vehicle_backend: str = "mavlink"
    land_timeout_s: float = 60.0
    #: the most sim seconds that pass at once while the process is behind (the embedded
    #: emulator's :class:`~fleet_controller.runtime.clock.PacedClock`): smaller is closer
    #: to ``fleet sim`` on a busy machine, and slower
    max_clock_jump_s: float = 2.0
    #: telemetry a flying vehicle is asked for (battery, position and status Hz, wall
    #: clock); None: :data:`fleet_controller.core.vehicle.FLIGHT_RATES_HZ`
    flight_rates_hz: tuple[float, float] | None = None

    def paced_clock(self, **kwargs: Any) -> PacedClock:
        """A :class:`PacedClock` at this run's speedup and jump bound (``kwargs``: its
        ``origin``, ``time_fn``, ``shared_held``)."""
        return PacedClock(self.speedup, max_jump_s=self.max_clock_jump_s, **kwargs)

    def __post_init__(self) -> None:
        for name in (
            "hours",
            "speedup",
            "cruise_alt_m",
            "bid_window_s",
            "land_timeout_s",
            "max_clock_jump_s",
        ):
            try:
                check_number(name, getattr(self, name), lo=0.0, lo_open=True)
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
        if self.autopilot not in ("px4", "ardupilot"):
            raise ConfigError(f"autopilot must be 'px4' or 'ardupilot', got {self.autopilot!r}")
        if self.vehicle_backend not in ("mavlink", "mavsdk"):
            raise ConfigError(
                f"vehicle_backend must be 'mavlink' or 'mavsdk', got {self.vehicle_backend!r}"
            )
        if self.vehicle_backend == "mavsdk" and self.signing_key is not None:
            raise ConfigError(
                "--vehicle-backend mavsdk cannot sign: MAVSDK has no MAVLink 2 signing "
                "(mavlink/MAVSDK#1060); use --vehicle-backend mavlink with --signing-key-file"
            )
        if self.connect and len(self.connect) not in (1, self.sim.uavs):
            raise ConfigError(
                f"--connect gave {len(self.connect)} URLs for {self.sim.uavs} vehicles "
                "(give one shared URL or one per vehicle)"
            )
        if self.home is not None:
            if self.connect:
                raise ConfigError(
                    "--home places the embedded emulator's FC; with --connect the vehicles' "
                    "own home is the FC (set it on the autopilot, or fleet sitl --home)"
                )
            h = tuple(self.home)
            if len(h) not in (2, 3) or not (-90 <= h[0] <= 90 and -180 <= h[1] <= 180):
                raise ConfigError(f"home must be (lat, lon[, alt]) in range, got {self.home!r}")
        if self.orders_file is not None and not Path(self.orders_file).is_file():
            raise ConfigError(
                f"--orders-file {self.orders_file!r}: no such file (create it, even empty, "
                "before the run: it is tailed for new lines)"
            )
        if self.flight_rates_hz is not None:
            rates = tuple(self.flight_rates_hz)
            if len(rates) != 2:
                raise ConfigError(
                    f"flight_rates_hz must be (battery, position) Hz, got {self.flight_rates_hz!r}"
                )
            for name, v in zip(("battery", "position"), rates, strict=True):
                try:
                    check_number(f"--flight-rates {name} rate", v, lo=1.0, hi=100.0)
                except ValueError as exc:
                    raise ConfigError(str(exc)) from None
            object.__setattr__(self, "flight_rates_hz", (float(rates[0]), float(rates[1])))
        object.__setattr__(self, "sim", self.sim.replace(weeks=self.hours / 168.0))

    @property
    def horizon_s(self) -> float:
        """Length of the run in sim seconds."""
        return self.hours * 3600.0


def _ephemeral_range() -> tuple[int, int]:
    """The kernel's ephemeral port range (where ``bind(port 0)`` picks from)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            lo, hi = (int(x) for x in f.read().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999  # Linux's default


def reserve_udp_block(
    n: int, *, lo: int = 20000, hi: int = 65535, host: str = "127.0.0.1"
) -> tuple[int, list[socket.socket]]:
    """``(P, sockets)``: UDP ports ``P .. P+n-1`` on ``host``, bound and held.

    The block lies outside the ephemeral range, so no socket bound to port 0 (the
    emulator's own, any test's) can take one of its ports, and the sockets stay bound
    until the caller hands them on (``MavlinkLink(url, sock=...)``) or closes them.
    """
    import random

    eph_lo, eph_hi = _ephemeral_range()
    spans = [(a, b) for a, b in ((lo, min(hi, eph_lo)), (max(lo, eph_hi + 1), hi)) if b - a > n]
    if not spans:
        raise OSError(f"no room for {n} UDP ports in {lo}..{hi} outside {eph_lo}..{eph_hi}")
    for _ in range(200):
        a, b = random.choice(spans)
        base = random.randrange(a, b - n)
        socks: list[socket.socket] = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((host, base + k))
        except OSError:
            for s in socks:
                s.close()
            continue
        return base, socks
    raise OSError(f"no block of {n} free UDP ports found")


def free_udp_base_port(n: int, *, lo: int = 20000, hi: int = 65535) -> int:
    """A base port ``P`` with ``P .. P+n-1`` free for UDP on 127.0.0.1 (outside the
    ephemeral range; prefer :func:`reserve_udp_block`, which keeps them bound)."""
    base, socks = reserve_udp_block(n, lo=lo, hi=hi)
    for s in socks:
        s.close()
    return base


def link_config(config: LiveConfig, *, tlog: bool) -> Any:
    """The :class:`~fleet_controller.transports.mavlink.LinkConfig` of a run's links:
    its signing key and timestamp state, its speedup, and (``tlog``) its .tlog."""
    from fleet_controller.transports.mavlink import LinkConfig

    return LinkConfig(
        signing_key=config.signing_key,
        signing_state_path=config.signing_state_path if config.signing_key else None,
        tlog_path=config.tlog if tlog else None,
        speedup=config.speedup,
    )


def fc_client_id(prefix: str) -> str:
    """The FC's fixed MQTT client id (its persistent session) for a topic prefix.

    It is the FC's user name in the broker setup of ``fleet broker-config``, whose
    listeners make every client id the user name.
    """
    return fc_username(prefix)


def agent_client_id(prefix: str, uav_id: int) -> str:
    """Agent ``uav_id``'s fixed MQTT client id (its user name in ``fleet broker-config``)."""
    return agent_username(prefix, uav_id)


@dataclass(slots=True)
class LiveRun:
    """What a run is made of (the dashboard reads it while it runs)."""

    config: LiveConfig
    clock: ScaledClock | ClockView | None = None
    fc: FcService | None = None
    agents: list[AgentService] = field(default_factory=list)
    emulator: Any = None
    bus: Bus | None = None
    started_wall: float = field(default_factory=time.monotonic)
    stopped_early: bool = False
    airborne_at_end: list[int] = field(default_factory=list)
    #: sim time and wall seconds since the start when the run stopped (None: running)
    end_sim_s: float | None = None
    wall_s: float | None = None
    _started_perf: float = field(default_factory=time.perf_counter, repr=False)
    _fc_task: asyncio.Task[None] | None = field(default=None, repr=False)
    _agent_tasks: list[asyncio.Task[None]] = field(default_factory=list, repr=False)

    def sim_time_s(self) -> float:
        """Sim seconds since the start of the operation period."""
        return 0.0 if self.clock is None else self.clock.now()

    async def wait(self, stop: asyncio.Event | None = None) -> None:
        """Until the FC reaches its horizon, ``stop`` is set, or (without an FC) an agent ends."""
        stop = stop or asyncio.Event()
        watched = [self._fc_task] if self._fc_task is not None else list(self._agent_tasks)
        stopper = asyncio.create_task(stop.wait(), name="fleet[run].stop")
        try:
            await asyncio.wait([*watched, stopper], return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopper.cancel()
            await asyncio.gather(stopper, return_exceptions=True)
        self._stopped()

    def _stopped(self) -> None:
        if self.end_sim_s is not None:
            return
        self.end_sim_s = min(self.sim_time_s(), self.config.horizon_s)
        self.wall_s = time.perf_counter() - self._started_perf
        self.stopped_early = self._fc_task is not None and not self._fc_task.done()


# -- the skeleton -----------------------------------------------------------------------


@contextlib.asynccontextmanager
async def open_fleet(
    config: LiveConfig,
    *,
    fc: bool = True,
    agents: Sequence[int] | None = None,
    mqtt_url: str | None = None,
    client_id: str | None = None,
    mqtt_options: Mapping[str, Any] | None = None,
    bus: Bus | None = None,
    vehicles: Sequence[Vehicle] | None = None,
    mavlink_url: str | None = None,
    sysid: int | None = None,
    clock: ScaledClock | ClockView | None = None,
    speedup: float | None = None,
    uav_timeout_s: float = 5.0,
    agent_class: Callable[..., AgentService] = AgentService,
    before_close: Callable[[LiveRun], Awaitable[None]] | None = None,
    schedule: tuple[Any, Any, Any, Any] | None = None,
) -> AsyncIterator[LiveRun]:
    """Start a run (FC and/or agents), yield it running, and stop it cleanly on exit.

    Args:
        config: The run.
        fc: Run the fulfilment centre here (with ``config.store_path`` and
            ``config.orders_file`` if set).
        agents: UAV ids whose agents run here; None: every UAV of ``config.sim``.
        mqtt_url: Talk over MQTT (persistent session, client id from ``client_id`` or
            :func:`fc_client_id` / :func:`agent_client_id`); None: in one process.
        mqtt_options: More keyword arguments for the :class:`MqttBus` (e.g. ``password``).
        bus: Use this bus (not entered here) instead of opening one.
        vehicles: The agents' vehicles, entered and ready (e.g. ``FakeVehicle``\\ s);
            else ``mavlink_url`` (one vehicle, system id ``sysid``), else
            ``config.connect``, else the embedded emulator.
        clock: The sim clock; else the FC's stored one over MQTT (``speedup`` None: the
            stored run's), a wall-clock-based one for agents over MQTT, or a new one.
        uav_timeout_s: The FC's silence timeout (wall seconds).
        agent_class: Builds each agent service (``AgentService``'s signature).
        before_close: Awaited after every vehicle is home, before the bus closes.
        schedule: The FC's generated orders ``(arrival_s, distance_m, mass_kg,
            bearing_deg)``; default the paper's draw from the seed (one FC of a region
            gets those routed to it, :mod:`fleet_controller.runtime.region`).

    On exit the FC and the orders file stop first, then the agents (missions stop with
    them), then every vehicle that is not on the ground is sent home and waited for
    (``config.land_timeout_s`` wall seconds); what is still up is in
    ``run.airborne_at_end``. A failing service ends the run; its error is raised (a
    single error as itself, not as a group).
    """
    try:
        async with _open_fleet(
            config,
            fc=fc,
            agents=agents,
            mqtt_url=mqtt_url,
            client_id=client_id,
            mqtt_options=mqtt_options,
            bus=bus,
            vehicles=vehicles,
            mavlink_url=mavlink_url,
            sysid=sysid,
            clock=clock,
            speedup=speedup,
            uav_timeout_s=uav_timeout_s,
            agent_class=agent_class,
            before_close=before_close,
            schedule=schedule,
        ) as run:
            yield run
    except BaseExceptionGroup as group:
        errors = [e for e in group.exceptions if not isinstance(e, asyncio.CancelledError)]
        if len(errors) == 1 and not isinstance(errors[0], BaseExceptionGroup):
            raise errors[0] from None
        raise


@contextlib.asynccontextmanager
async def _open_fleet(
    config: LiveConfig,
    *,
    fc: bool,
    agents: Sequence[int] | None,
    mqtt_url: str | None,
    client_id: str | None,
    mqtt_options: Mapping[str, Any] | None,
    bus: Bus | None,
    vehicles: Sequence[Vehicle] | None,
    mavlink_url: str | None,
    sysid: int | None,
    clock: ScaledClock | ClockView | None,
    speedup: float | None,
    uav_timeout_s: float,
    agent_class: Callable[..., AgentService],
    before_close: Callable[[LiveRun], Awaitable[None]] | None,
    schedule: tuple[Any, Any, Any, Any] | None,
) -> AsyncIterator[LiveRun]:
    sim = config.sim
    if sim.fcs is not None:
        raise ConfigError(
            f"one run is one FC; fcs={sim.fcs!r} is a region: use "
            "fleet_controller.runtime.region.open_region"
        )
    ids = list(range(sim.uavs)) if agents is None else list(agents)
    for uid in ids:
        if isinstance(uid, bool) or not isinstance(uid, int) or not 0 <= uid < sim.uavs:
            raise ConfigError(f"UAV id must be in 0..{sim.uavs - 1}, got {uid!r}")
    run = LiveRun(config)
    async with AsyncExitStack() as stack:
        store = None
        if fc and config.store_path:
            from fleet_controller.transports.store import OrderStore

            store = OrderStore(config.store_path)
            stack.callback(store.close)
        resumed = False
        if clock is None and mqtt_url is not None:
            if fc:
                origin, speed, resumed = _restore_clock(store, config, speedup)
                config = dataclasses.replace(config, speedup=speed)
                run.config = config
                clock = ScaledClock(speed, origin=origin, time_fn=time.time)
            else:  # an agent: its clock follows the FC's from the tasks it hears
                clock = ScaledClock(config.speedup, time_fn=time.time)
        soh = fleet_soh(sim)
        if ids and vehicles is None:
            if mavlink_url is not None:
                vehicles = [await _open_one_vehicle(stack, config, mavlink_url, sysid, ids)]
            elif config.connect or mqtt_url is not None:
                # Over MQTT the clock follows the FC's (it shifts): an embedded emulator
                # keeps its own, as separate vehicles would.
                every = await _open_vehicles(stack, config, soh, run, None)
                vehicles = [every[i] for i in ids]
            else:  # the embedded emulator: vehicles and controller on one clock
                if clock is None:  # all here: sim time holds back while the process is behind
                    clock = config.paced_clock()
                    await stack.enter_async_context(clock.pacing())
                base = clock
                every = await _open_vehicles(stack, config, soh, run, base)
                vehicles = [every[i] for i in ids]
                # The controller's sim time starts when the vehicles are ready (they booted
                # on the same clock before it): the schedule and horizon start there.
                clock = base.since(base.now())
        # else: after the vehicles are up
        run.clock = clock = clock or ScaledClock(config.speedup)
        if bus is None:
            if mqtt_url is None:
                bus = await stack.enter_async_context(InProcessBus())
            else:
                from fleet_controller.transports.mqtt import MqttBus, parse_mqtt_url

                prefix = parse_mqtt_url(mqtt_url).prefix
                cid = client_id or (fc_client_id(prefix) if fc else agent_client_id(prefix, ids[0]))
                bus = await stack.enter_async_context(
                    MqttBus(
                        mqtt_url, client_id=cid, persistent_session=True, **(mqtt_options or {})
                    )
                )
        run.bus = bus
        if fc:
            fc_core = FulfilmentCentre(
                sim.parsed_strategy.rule, advert_period_s=sim.advert_period_s
            )
            run.fc = FcService(
                fc_core,
                bus,
                clock,
                schedule=order_schedule(sim) if schedule is None else schedule,
                horizon_s=config.horizon_s,
                store=store,
                roster=range(sim.uavs),
                bid_window_s=config.bid_window_s,
                uav_timeout_s=uav_timeout_s,
                mass_range_kg=(sim.mass_min_kg, sim.mass_max_kg),
                distance_range_m=(sim.distance_min_m, sim.distance_max_m),
                home=_fc_home(config, vehicles),
                energy_params=sim.energy,
                # with the agents elsewhere, reports stamped before the horizon may still
                # be on their way; with them here they are queued (and the agents, which
                # stop after the FC, would fly on meanwhile)
                drain_s=0.0 if ids else 0.5,
                # on a shared bus: ids of its own, so that another FC there is noticed
                first_task_id=random_first_task_id() if mqtt_url is not None else None,
                delivery_radius_m=sim.delivery_radius_m,
            )
            if resumed:
                log.warning("resumed %d orders at sim %.0f s", len(fc_core.records), clock.now())
        if ids:
            built = build_agents(sim, soh)
            state_dir = Path(config.state_dir) if config.state_dir else None
            assert vehicles is not None
            run.agents = [
                agent_class(
                    built[uid],
                    v,
                    bus,
                    clock,
                    flight_rates_hz=config.flight_rates_hz or FLIGHT_RATES_HZ,
                    cruise_alt_m=config.cruise_alt_m,
                    delivery_radius_m=sim.delivery_radius_m,
                    state_path=None if state_dir is None else state_dir / f"uav-{uid:02d}.json",
                )
                for uid, v in zip(ids, vehicles, strict=True)
            ]
        async with asyncio.TaskGroup() as tg:
            extra: list[asyncio.Task[None]] = []
            run._agent_tasks = [
                tg.create_task(s.run(), name=f"fleet[uav-{s.uav_id:02d}].agent") for s in run.agents
            ]
            if run.fc is not None:
                if run.agents:  # as `fleet run` always did: the agents are up first
                    await asyncio.sleep(0.05)
                run._fc_task = tg.create_task(run.fc.run(), name="fleet[fc].service")
                await _until_ready(run.fc, run._fc_task)  # subscribed: on_start may say so
                if config.orders_file:
                    extra.append(
                        tg.create_task(
                            run.fc.watch_orders_file(config.orders_file),
                            name="fleet[fc].orders_file",
                        )
                    )
            try:
                yield run
            finally:
                run._stopped()
                await _stop(run, extra)
                if before_close is not None:
                    await before_close(run)


async def _until_ready(fc: FcService, task: asyncio.Task[None]) -> None:
    ready = asyncio.create_task(fc.ready.wait(), name="fleet[fc].ready")
    try:
        await asyncio.wait([ready, task], return_when=asyncio.FIRST_COMPLETED)
    finally:
        ready.cancel()
        await asyncio.gather(ready, return_exceptions=True)


async def _stop(run: LiveRun, extra: list[asyncio.Task[None]]) -> None:
    """Stop advertising, then the agents, then bring every vehicle home."""
    first = [t for t in (run._fc_task, *extra) if t is not None]
    for t in first:
        t.cancel()
    await asyncio.gather(*first, return_exceptions=True)
    for t in run._agent_tasks:  # missions stop with their agents; then bring them home
        t.cancel()
    await asyncio.gather(*run._agent_tasks, return_exceptions=True)
    if run.agents:
        await bring_home(run)


def _restore_clock(
    store: Any, config: LiveConfig, speedup: float | None
) -> tuple[float, float, bool]:
    """``(origin, speedup, resumed)``; checks a resumed store was made by the same run."""
    run_meta = {"config": config.sim.to_dict(), "hours": config.hours}
    run_meta = json.loads(json.dumps(run_meta))
    if store is None or store.get_meta("origin_wall") is None:
        origin, speed = time.time(), 1.0 if speedup is None else speedup
        if store is not None:
            store.write_meta({**run_meta, "speedup": speed, "origin_wall": origin})
        return origin, speed, False
    for key, value in run_meta.items():
        stored = store.get_meta(key)
        if stored != value:
            diff = value
            if isinstance(value, dict) and isinstance(stored, dict):
                diff = {k: v for k, v in value.items() if stored.get(k) != v}
            raise ConfigError(
                f"the store {store.path!s} belongs to another run: {key} differs ({diff!r}); "
                "use the same flags or a new --store"
            )
    speed = float(store.get_meta("speedup"))
    if speedup is not None and speedup != speed:
        raise ConfigError(f"--speedup {speedup:g} differs from the stored run's {speed:g}")
    return float(store.get_meta("origin_wall")), speed, True


async def _open_one_vehicle(
    stack: AsyncExitStack, config: LiveConfig, url: str, sysid: int | None, ids: list[int]
) -> Vehicle:
    from fleet_controller.transports.mavlink import MavlinkLink

    if len(ids) != 1:
        raise ConfigError(f"one MAVLink URL flies one vehicle, not {len(ids)}")
    if config.vehicle_backend == "mavsdk":
        from fleet_controller.transports.mavsdk import open_mavsdk_vehicle

        vehicle = await open_mavsdk_vehicle(
            stack, url, sysid, uav_id=ids[0], speedup=config.speedup
        )
    else:
        link = await stack.enter_async_context(MavlinkLink(url, link_config(config, tlog=True)))
        v = await link.vehicle(sysid, timeout_s=30.0, uav_id=ids[0])
        vehicle = await stack.enter_async_context(v)
    await vehicle.wait_ready(timeout_s=60.0)
    return vehicle


#: Parameters of the embedded emulator's vehicles. The paper's world has one battery
#: protection, the agents' abort rule; PX4's own battery failsafe (RTL at 7 %: a climb to
#: its return altitude with the little charge a marginal return has left) is off, as an
#: operator would set it for this controller (ArduPilot's battery failsafe is off by
#: default). Tests inject failsafes on purpose (``EmulatedFleet.inject``).
EMULATOR_PARAMS: dict[str, tuple[tuple[str, float], ...]] = {
    "px4": (("COM_LOW_BAT_ACT", 0.0),),
}


def _fc_home(config: LiveConfig, vehicles: Sequence[Vehicle] | None) -> tuple[float, ...] | None:
    """Where the FC is: ``--home``, else the first vehicle's home (the emulated fleet's, or
    the vehicles' own with --connect), else unknown (``fleet fc`` without ``--home``)."""
    if config.home is not None:
        return config.home
    return tuple(vehicles[0].home) if vehicles else None  # ready: home is known


def home_fields(home: tuple[float, ...] | None) -> dict[str, float]:
    """EmulatorConfig's home fields for a ``(lat, lon[, alt])`` (none: its default)."""
    if home is None:
        return {}
    fields = {"home_lat_deg": float(home[0]), "home_lon_deg": float(home[1])}
    if len(home) == 3:
        fields["home_alt_m"] = float(home[2])
    return fields


async def open_emulated_vehicles(
    stack: AsyncExitStack, config: LiveConfig, clock: ScaledClock | ClockView
) -> tuple[list[Vehicle], Any]:
    """The embedded emulator's vehicles for ``config`` on ``clock`` (entered on ``stack``
    and ready) and the emulator: what :func:`open_fleet` opens itself without
    ``vehicles``, for a caller that starts the controllers later on a clock of its own (a
    region routed by auction, whose FCs start together)."""
    run = LiveRun(config)
    vehicles = await _open_vehicles(stack, config, fleet_soh(config.sim), run, clock)
    return vehicles, run.emulator


async def _open_vehicles(
    stack: AsyncExitStack,
    config: LiveConfig,
    soh: Any,
    run: LiveRun,
    clock: ScaledClock | ClockView | None,
) -> list[Vehicle]:
    """The embedded emulator's vehicles (on ``clock``), or those at ``config.connect``,
    entered and ready."""
    from fleet_controller.transports.mavlink import MavlinkLink

    sim = config.sim
    socks: list[socket.socket] = []
    if config.connect:
        urls = list(config.connect)
    else:
        import mav_sim

        base = config.base_port
        if base is None:
            base, socks = reserve_udp_block(sim.uavs)  # held until the links take them
            stack.callback(lambda: [s.close() for s in socks])
        emu = mav_sim.EmulatorConfig(
            n_vehicles=sim.uavs,
            autopilot=config.autopilot,
            base_port=base,
            speedup=config.speedup,
            seed=sim.seed,
            soh=tuple(float(s) for s in soh),
            tlog_path=config.tlog,
            signing_key=config.signing_key,
            energy=sim.energy,
            params=EMULATOR_PARAMS.get(config.autopilot, ()),
            **home_fields(config.home),
        )
        run.emulator = await stack.enter_async_context(mav_sim.EmulatedFleet(emu, clock=clock))
        urls = [e.pymavlink_url for e in run.emulator.endpoints]
    shared = len(urls) == 1 and sim.uavs > 1
    if config.vehicle_backend == "mavsdk":
        from fleet_controller.transports.mavsdk import open_mavsdk_vehicles

        for s in socks:  # MAVSDK binds its own sockets
            s.close()
        return await open_mavsdk_vehicles(stack, urls, sim.uavs, speedup=config.speedup)
    lc = link_config(config, tlog=bool(config.connect))
    links = [
        await stack.enter_async_context(
            MavlinkLink(url, lc, sock=socks[i] if len(socks) == len(urls) else None)
        )
        for i, url in enumerate(urls)
    ]
    if shared:
        await links[0].discover(sim.uavs, timeout_s=15.0)
    vehicles: list[Vehicle] = []
    for i in range(sim.uavs):
        link = links[0] if shared else links[i]
        v = await link.vehicle(None, timeout_s=15.0, uav_id=i)
        vehicles.append(await stack.enter_async_context(v))
    await asyncio.gather(*(v.wait_ready(timeout_s=120.0) for v in vehicles))
    if config.connect:
        await check_vehicle_clocks(vehicles, config.speedup)
    return vehicles


async def vehicle_clock_rate(vehicle: Vehicle, wall_s: float = 2.0) -> float | None:
    """Vehicle seconds per wall second, from its position timestamps over ``wall_s``
    (None if it sent too little to tell)."""
    loop = asyncio.get_running_loop()
    first = vehicle.position
    t0 = loop.time()
    await asyncio.sleep(wall_s)
    last = vehicle.position
    if first is None or last is None or last.time_s <= first.time_s:
        return None
    return (last.time_s - first.time_s) / (loop.time() - t0)


async def check_vehicle_clocks(vehicles: list[Vehicle], speedup: float) -> list[float | None]:
    """Warn when the vehicles' own clocks do not run at ``speedup``: every deadline and
    prediction of the agents assumes they do (a SITL started at 10x flown with
    ``--speedup 200`` finishes its run in seconds, having delivered almost nothing)."""
    rates = await asyncio.gather(*(vehicle_clock_rate(v) for v in vehicles))
    for v, rate in zip(vehicles, rates, strict=True):
        if rate is not None and not 0.75 <= rate / speedup <= 1.33:
            log.warning(
                "UAV %d: its clock runs at about %.3gx, not --speedup %g: set --speedup %.3g "
                "(the agents' deadlines and predictions assume the vehicles' rate)",
                v.uav_id,
                rate,
                speedup,
                rate,
            )
    return rates


_FLYING = (UavState.DELIVER, UavState.RETURN)


async def bring_home(run: LiveRun) -> None:
    """Nothing is left mid-air silently: RTL every airborne vehicle and wait for it.

    Waits at most ``config.land_timeout_s`` wall seconds (on the run's clock); what is
    still in the air then is named in ``run.airborne_at_end``.
    """
    flying = [s for s in run.agents if s.agent.state in _FLYING or s.vehicle.status.off_the_ground]
    for s in flying:
        with contextlib.suppress(LinkError):
            await s.vehicle.return_to_launch()
    clock = run.clock or ScaledClock(1.0)
    deadline = clock.now() + run.config.land_timeout_s * clock.speedup
    while flying and clock.now() < deadline:
        flying = [
            s for s in flying if s.vehicle.status.off_the_ground and not s.vehicle.status.emergency
        ]
        if flying:
            await clock.sleep_until(clock.now() + 0.1 * clock.speedup)
    run.airborne_at_end = [s.uav_id for s in flying]
    if flying:
        log.error("vehicles still in the air at the end: %s", run.airborne_at_end)


# -- metrics ----------------------------------------------------------------------------


def clock_held_s(clock: object) -> float:
    """Wall seconds a :class:`PacedClock` (or the one under a view) held sim time back
    because the process was behind; 0 for other clocks."""
    base = getattr(clock, "base", clock)
    return round(float(base.held_s), 3) if isinstance(base, PacedClock) else 0.0


def fleet_metrics(run: LiveRun) -> dict[str, Any]:
    """The run's ``--json`` record: the keys of ``fleet sim --json`` and the run's own.

    Per-UAV counts come from the agents when they ran here (``fleet run``), else from the
    FC's order histories with each UAV's last known state (``fleet fc``).
    """
    fc = run.fc
    assert fc is not None
    end_sim = run.end_sim_s if run.end_sim_s is not None else run.sim_time_s()
    wall = run.wall_s if run.wall_s is not None else time.perf_counter() - run._started_perf
    conf = run.config.sim.to_dict()
    conf["soh"] = [float(v) for v in fleet_soh(run.config.sim)]
    conf["speedup"] = run.config.speedup
    conf["autopilot"] = run.config.autopilot
    if run.config.connect:  # what the vehicles are, not the emulator's flag
        found = sorted({str(getattr(s.vehicle, "autopilot", "unknown")) for s in run.agents})
        conf["autopilot"] = found[0] if len(found) == 1 else ",".join(found)
        conf["soh"] = None  # a real vehicle's hidden SoH is its own (fleet sitl prints it)
    arrivals = [r.order.arrival_s for r in fc.fc.records.values()]
    m = summarize(
        arrivals_s=arrivals,
        delivery_times_s=fc.delivery_times_s(),
        pending_arrivals_s=fc.pending_arrivals(),
        aborted=fc.stats.aborted,
        lost=fc.stats.lost,
        horizon_s=max(end_sim, 1e-9),
        accuracy_by_week=None,
        wall_s=wall,
        config=conf,
    )
    soh = conf["soh"]
    states = {u: st.state.value for u, (st, _) in fc.status.items()}
    if run.agents:
        m["uavs"] = [
            {
                "uav_id": s.uav_id,
                "soh": None if soh is None else soh[s.uav_id],
                "delivered": s.agent.delivered_count,
                # as the FC counts them (every attempt that turned back); "failed" of
                # those, the ones that failed (not for lack of energy)
                "aborted": s.agent.aborted_count + s.agent.failed_count,
                "failed": s.agent.failed_count,
                "state": s.agent.state.value,
            }
            for s in run.agents
        ]
        m["airborne_at_end"] = list(run.airborne_at_end)
    else:
        counts = fc.uav_counts(range(len(soh)))
        m["uavs"] = [
            {"uav_id": u, "soh": soh[u], **c, "state": states.get(u, "unknown")}
            for u, c in counts.items()
        ]
        m["airborne_at_end"] = sorted(
            u for u, s in states.items() if s in (UavState.DELIVER.value, UavState.RETURN.value)
        )
        m["awards"] = fc.stats.awards
        m["reclaimed"] = fc.stats.reclaimed
    m["withdrawn"] = [list(w) for w in fc.stats.withdrawn]
    m["late_slots"] = fc.stats.late_slots
    m["clock_held_s"] = clock_held_s(run.clock)
    m["rejected_orders"] = fc.stats.rejected_orders
    m["missing"] = sorted(fc.missing)
    m["dropped"] = dict(sorted(fc.stats.dropped.items()))
    m["mission_failures"] = dict(sorted(fc.stats.mission_failures.items()))
    m["stopped_early"] = run.stopped_early
    bus_stats = getattr(run.bus, "stats", None)
    if hasattr(bus_stats, "suspected_takeovers"):  # over MQTT (MqttStats)
        m["mqtt"] = {
            "connects": bus_stats.connects,
            "disconnects": bus_stats.disconnects,
            "suspected_takeovers": bus_stats.suspected_takeovers,
        }
    return m
