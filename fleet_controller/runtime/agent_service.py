"""One UAV's bidding agent in the loop with its vehicle (see :mod:`fleet_controller.runtime`)."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import json
import logging
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import energy
from fleet_controller.core.agent import Attempt, LinearTrend, UavAgent, UavState
from fleet_controller.core.errors import CommandRejected, LinkError, LinkTimeout
from fleet_controller.core.geo import destination, ground_distance_m
from fleet_controller.core.messages import (
    Award,
    Bid,
    BidKind,
    DeliveryReport,
    TaskAnnouncement,
    UavStatus,
)
from fleet_controller.core.mission import (
    MISSION_MODES,
    MissionEvent,
    MissionLimits,
    Phase,
    PhaseWatcher,
    coming_down,
)
from fleet_controller.core.policy import LinearSvmPolicy
from fleet_controller.core.vehicle import FLIGHT_RATES_HZ, LandedState, Vehicle, Waypoint
from fleet_controller.runtime.clock import Clock
from fleet_controller.transports.bus import Bus

__all__ = ["AgentService"]

log = logging.getLogger("fleet_controller.runtime")

#: The landing reserve never raises the abort threshold by more than this (% SoC).
MAX_RESERVE_PERCENT = 2.0
#: Wall seconds between tries of telemetry rate requests that went unanswered.
RATE_RETRY_S = 1.0


JOURNAL_VERSION = 1

#: The legs of a delivery flown as a mission: out to the customer, home (descending to the
#: approach height), and down.
LEG_OUT, LEG_HOME, LEG_LAND = 0, 1, 2

#: A flight whose abort is predicted before the customer ends its way out where the abort
#: is predicted (a turn point): a vehicle whose agent is away at the abort turns there by
#: itself. The point is planned from at least TURN_SAMPLES readings taken in the air (the
#: ground reading that anchors the line can be stale and bends it), and planned again when
#: the prediction moves by more than TURN_MOVE_S of flight, at most MAX_TURN_UPLOADS times.
#: An abort with the parcel aboard has just the way out's energy for the way back, so the
#: point is never past the prediction.
TURN_SAMPLES, TURN_MOVE_S, MAX_TURN_UPLOADS = 3, 3.0, 5


def _reported_as(outcome: str) -> str:
    """The report for an attempt's outcome (a failure is reported as an abort)."""
    return "aborted" if outcome == "failed" else outcome


def _nan(x: float | None) -> float:
    return math.nan if x is None else float(x)


def _valid_journal(data: Any, uav_id: int) -> dict[str, Any]:
    """``data`` if it is a journal of this UAV's, else ValueError naming the bad field."""
    if not isinstance(data, dict):
        raise ValueError(f"not an object: {type(data).__name__}")
    if data.get("version") != JOURNAL_VERSION:
        raise ValueError(f"version {data.get('version')!r}, not {JOURNAL_VERSION}")
    if data.get("uav_id") != uav_id:
        raise ValueError(f"uav_id {data.get('uav_id')!r}, not {uav_id}")

    def number(name: str, *, optional: bool = False) -> None:
        x = data[name]
        if x is None and optional:
            return
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise ValueError(f"{name} {x!r} is not a finite number")

    order = data["order_id"]
    if isinstance(order, bool) or not isinstance(order, int) or order < 0:
        raise ValueError(f"order_id {order!r}")
    for name in ("distance_m", "mass_kg", "bearing_deg"):
        number(name)
    for name in ("soc_takeoff_percent", "takeoff_s"):
        number(name, optional=True)
    for name in ("wall_s", "sim_s"):
        number(name)
    if data["outcome"] not in (None, "delivered", "aborted", "failed"):
        raise ValueError(f"outcome {data['outcome']!r}")
    if not isinstance(data["reported"], bool):
        raise ValueError(f"reported {data['reported']!r}")
    if data["phase"] not in (None, *(p.value for p in Phase)):
        raise ValueError(f"phase {data['phase']!r}")
    t = data["target"]
    if not (isinstance(t, list) and len(t) == 2) or not all(
        isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in t
    ):
        raise ValueError(f"target {t!r}")
    if not (-90.0 <= t[0] <= 90.0 and -180.0 <= t[1] <= 180.0):
        raise ValueError(f"target {t!r} is not a latitude, longitude")
    turn = data.setdefault("turn", None)  # absent in journals from before turn points
    if turn is not None and not (
        isinstance(turn, list)
        and len(turn) == 2
        and all(isinstance(x, int | float) and not isinstance(x, bool) for x in turn)
        and -90.0 <= turn[0] <= 90.0
        and -180.0 <= turn[1] <= 180.0
    ):
        raise ValueError(f"turn {turn!r} is not a latitude, longitude")
    return data


class AgentService:
    """One UAV's bidding agent in the loop with its vehicle.

    Parameters
    ----------
    agent : UavAgent
        The core state machine and policy.
    vehicle : Vehicle
        The aircraft (MAVLink or fake).
    bus, clock
        As for the FC.
    cruise_alt_m : float, default 10
        Flight altitude above home.
    approach_alt_m : float, default 2
        Height above home at the end of the (descending) flight home, before landing.
    descent_rate_m_s : float, default 1.5
        The vehicle's landing descent rate (used for the landing reserve).
    landing_reserve : bool, default True
        Abort once the SoC reaches ``xi * SoC_takeoff`` plus the energy of landing
        (:meth:`landing_reserve_s` at the observed discharge rate); False: exactly at
        ``xi * SoC_takeoff``, the paper's rule, with nothing left for the landing.
    delivery_radius_m : float, default 0
        The parcel is delivered this far short of the destination.
    fault_cooldown_s : float, default 1800
        After a take-off that failed (a command refused or never acknowledged), the UAV
        stays out of auctions this long (sim s) and says why in its status.
    state_path : path, optional
        The policy is saved here after every update and loaded at start.
    status_period_s : float, default 1
        Wall-clock period of status messages (also on every change).
    flight_rates_hz : (float, float), default (50, 20)
        Telemetry asked of the vehicle for a flight (battery; position and status, Hz wall
        clock), from take-off to the landing at the FC.
    ground_rates_hz : (float, float), optional
        What it is asked for back at the FC; default: a battery sample per 30 sim s (2 to
        10 Hz, as the MAVLink link starts its streams) and position and status at 1 Hz,
        each at most its flight rate.
    mission_limits : MissionLimits, optional
        Deadlines and progress rules of each flight phase (:mod:`fleet_controller.core.mission`).
    status_lag_wall_s : float, default 3
        Wall seconds the vehicle's status may lag (added to every phase's windows).
    fly_missions : bool, default True
        After the take-off, fly the delivery as an uploaded mission (customer, home,
        land) that the autopilot flies on its own, so that a vehicle whose agent is
        restarting neither hovers nor stays out: the agent watches, and sends it home
        early for an abort. Only for vehicles that can (``upload_mission``); otherwise,
        or with False, every leg is a guided goto from the agent.
    """

    def __init__(
        self,
        agent: UavAgent,
        vehicle: Vehicle,
        bus: Bus,
        clock: Clock,
        *,
        cruise_alt_m: float = 10.0,
        approach_alt_m: float = 2.0,
        descent_rate_m_s: float = 1.5,
        landing_reserve: bool = True,
        fault_cooldown_s: float = 1800.0,
        delivery_radius_m: float = 0.0,
        arrive_tolerance_m: float = 2.0,
        state_path: str | Path | None = None,
        status_period_s: float = 1.0,
        flight_rates_hz: tuple[float, float] = FLIGHT_RATES_HZ,
        ground_rates_hz: tuple[float, float] | None = None,
        on_change: Callable[[AgentService], None] | None = None,
        mission_limits: MissionLimits | None = None,
        status_lag_wall_s: float = 3.0,
        fly_missions: bool = True,
    ) -> None:
        self.agent = agent
        self.vehicle = vehicle
        self.bus = bus
        self.clock = clock
        self.cruise_alt_m = cruise_alt_m
        self.approach_alt_m = approach_alt_m
        self.descent_rate_m_s = descent_rate_m_s
        self.landing_reserve = landing_reserve
        self.fault_cooldown_s = fault_cooldown_s
        #: The SoC at which the current flight aborts (``xi * SoC_takeoff`` + landing reserve)
        self.abort_threshold_percent: float | None = None
        self.delivery_radius_m = delivery_radius_m
        self.arrive_tolerance_m = arrive_tolerance_m
        self.state_path = Path(state_path) if state_path else None
        #: the mission journal (next to the policy): what a restarted agent resumes from
        self.journal_path = (
            None
            if self.state_path is None
            else self.state_path.with_name(self.state_path.stem + ".mission.json")
        )
        self._reported = False  # the current attempt's outcome is reported
        self.status_period_s = status_period_s
        self.flight_rates_hz = flight_rates_hz
        self.ground_rates_hz = ground_rates_hz or (  # never above the flight's
            min(flight_rates_hz[0], max(2.0, min(10.0, clock.speedup / 30.0))),
            min(flight_rates_hz[1], 1.0),
        )
        self.on_change = on_change
        self.mission_limits = mission_limits if mission_limits is not None else MissionLimits()
        self.status_lag_wall_s = status_lag_wall_s
        self.fly_missions = fly_missions and callable(getattr(vehicle, "upload_mission", None))
        #: missions that failed, by ``phase:reason`` (see :class:`MissionEvent`)
        self.mission_failures: collections.Counter[str] = collections.Counter()
        self.uav_id = agent.uav_id
        self.current_bid: Bid | None = None
        self.current_order: int | None = None
        self.last_reason = ""
        self._bids: dict[int, Bid] = {}
        self._mission: asyncio.Task[None] | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._rates_wanted = 0  # how many times rates were asked for (the last one holds)
        self._status_changed = asyncio.Event()
        #: the mission phase flown now (or last), None before the first mission
        self.phase: Phase | None = None
        self._offset = math.inf
        self._last_offset = math.nan
        self._target = (0.0, 0.0)
        #: the way out ends here, short of the customer (the predicted abort), or None
        self._turn: tuple[float, float] | None = None
        self._anchor: tuple[float, float] | None = None
        self._fault_until = -math.inf
        if self.state_path is not None and self.state_path.exists():
            self._load_policy()

    # -- persistence -----------------------------------------------------------------

    def _load_policy(self) -> None:
        assert self.state_path is not None
        state = json.loads(self.state_path.read_text())
        if isinstance(self.agent.policy, LinearSvmPolicy):
            self.agent.policy = LinearSvmPolicy.from_state(state)
            log.info("UAV %d resumed its policy from %s", self.uav_id, self.state_path)

    def shift_vehicle_offset(self, delta_s: float) -> None:
        """Our clock moved by ``delta_s``: move the vehicle-time mapping with it."""
        if math.isfinite(self._offset):
            self._offset += delta_s
        self._last_offset += delta_s

    def _save_policy(self) -> None:
        if self.state_path is None or not isinstance(self.agent.policy, LinearSvmPolicy):
            return
        self.state_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.state_path.with_name(self.state_path.name + ".tmp")
        tmp.write_text(json.dumps(self.agent.policy.get_state()))
        tmp.replace(self.state_path)

    def _write_journal(self) -> None:
        """Record the mission flown now (atomically: a kill at any instant leaves the old
        or the new journal); no mission, no journal."""
        if self.journal_path is None:
            return
        a = self.agent.attempt
        if a is None or self.agent.state not in (UavState.DELIVER, UavState.RETURN):
            self._clear_journal()
            return

        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        data = {
            "version": JOURNAL_VERSION,
            "uav_id": self.uav_id,
            "order_id": a.order_id,
            "distance_m": a.distance_m,
            "mass_kg": a.mass_kg,
            "bearing_deg": a.bearing_deg,
            "soc_takeoff_percent": num(a.soc_takeoff_percent),
            "takeoff_s": num(a.takeoff_s),
            "outcome": a.outcome,
            "reported": self._reported,
            "phase": None if self.phase is None else self.phase.value,
            "target": list(self._target),
            "turn": None if self._turn is None else list(self._turn),
            # where our clock was (a restarted agent resumes its mission on the same clock)
            "wall_s": time.time(),
            "sim_s": self.clock.now(),
        }
        self.journal_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.journal_path.with_name(self.journal_path.name + ".tmp")
        with tmp.open("w") as f:
            json.dump(data, f)
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(self.journal_path)

    def _clear_journal(self) -> None:
        if self.journal_path is not None:
            self.journal_path.unlink(missing_ok=True)

    def read_journal(self) -> dict[str, Any] | None:
        """The journal a previous run of this agent left, validated; None if there is none.

        A journal that cannot be read (a file a user edited, another version) is set aside
        as ``*.bad`` and reported once: the vehicle is then treated as one with nothing on
        record (brought home if it is in the air).
        """
        path = self.journal_path
        if path is None or not path.exists():
            return None
        try:
            data = json.loads(path.read_text())
            return _valid_journal(data, self.uav_id)
        except (OSError, ValueError, TypeError, KeyError) as exc:
            log.warning("UAV %d: ignoring the mission journal %s (%s)", self.uav_id, path, exc)
            with contextlib.suppress(OSError):
                path.replace(path.with_name(path.name + ".bad"))
            return None

    # -- observations ------------------------------------------------------------------

    def soc(self) -> float:
        """The SoC the UAV measures now (the latest battery sample)."""
        b = self.vehicle.battery
        return math.nan if b is None else b.soc_percent

    def available(self) -> tuple[bool, str]:
        """Waiting at the FC with a healthy link, on the ground and disarmed."""
        st = self.vehicle.status
        if self.agent.state is not UavState.WAIT:
            return False, ""
        if self.clock.now() < self._fault_until:
            return False, self.last_reason
        if not st.connected:
            return False, "vehicle link lost (no heartbeat)"
        if st.emergency:
            return False, "vehicle in emergency"
        if st.failsafe:
            return False, "vehicle in failsafe (MAV_STATE_CRITICAL: battery failsafe latched)"
        if self.vehicle.battery is None:
            return False, "no battery telemetry"
        if st.armed or st.landed is not LandedState.ON_GROUND:
            return False, "not landed and disarmed"
        return True, ""

    def earliest_start_s(self, distance_m: float, mass_kg: float, *, after_s: float) -> float:
        """This UAV's answer to an FC's quote for a new order ``(distance_m, mass_kg)``
        arriving at ``after_s``: when, charging from the SoC it measures now, it would bid
        to go (:meth:`~fleet_controller.core.agent.UavAgent.earliest_start_s`); ``inf``
        when it is not available (not waiting, stood down, link or battery not healthy)."""
        if not self.available()[0]:
            return math.inf
        return self.agent.earliest_start_s(
            distance_m, mass_kg, self.soc(), self.clock.now(), after_s=after_s
        )

    def _changed(self) -> None:
        self._status_changed.set()
        if self.on_change is not None:
            self.on_change(self)

    async def publish_status(self) -> None:
        """Send this agent's UavStatus now."""
        ok, reason = self.available()
        self.last_reason = reason
        await self.bus.publish(
            UavStatus(
                uav_id=self.uav_id,
                state=self.agent.state.value,
                available=ok,
                soc_percent=self.soc(),
                time_s=self.clock.now(),
                reason=reason,
            )
        )

    # -- loops -----------------------------------------------------------------------

    async def _status_loop(self) -> None:
        while True:
            await self.publish_status()
            self._status_changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._status_changed.wait(), self.status_period_s)

    async def _auction_loop(self) -> None:
        async with self.bus.subscribe(TaskAnnouncement, Award) as sub:
            async for msg in sub:
                if isinstance(msg, TaskAnnouncement):
                    await self._answer(msg)
                elif isinstance(msg, Award):
                    self._on_award(msg)

    async def _answer(self, task: TaskAnnouncement) -> None:
        if self.agent.state is not UavState.WAIT:
            return  # flying: the FC does not count on an answer
        ok, _ = self.available()
        # A waiting UAV always answers, so the FC never waits out its bid window for it.
        bid = self.agent.consider(task, self.soc()) if ok else None
        if bid is None:
            bid = Bid(task_id=task.task_id, uav_id=self.uav_id, value=0.0, kind=BidKind.DECLINE)
        else:
            self._bids = {task.task_id: bid}
        await self.bus.publish(bid)

    def _on_award(self, award: Award) -> None:
        if award.uav_id != self.uav_id:
            return
        bid = self._bids.pop(award.task_id, None)
        if bid is None or self.agent.state is not UavState.WAIT or self._tg is None:
            log.warning("UAV %d: award for task %d it cannot take", self.uav_id, award.task_id)
            return
        self.agent.won(
            award,
            self.soc(),
            self.clock.now(),
            wait_s=bid.value if bid.kind is BidKind.RESERVATION else 0.0,
        )
        self.current_bid = bid
        self.current_order = award.order_id
        self._reported = False
        self.phase = None
        self._write_journal()
        self._changed()
        self._mission = self._tg.create_task(
            self._guarded(award), name=f"fleet[uav-{self.uav_id:02d}].mission"
        )

    async def _guarded(self, award: Award) -> None:
        """A mission that fails unexpectedly never takes the fleet down, nor leaves the
        vehicle flying: it is brought to a safe state (RTL from the air, disarmed on the
        ground), the order handed back, and the error reported."""
        try:
            await self._fly(award)
        except Exception as exc:
            log.exception("UAV %d: mission for order %d failed", self.uav_id, award.order_id)
            try:
                await self._crashed(award.order_id)
            except Exception:
                log.exception("UAV %d: bringing the vehicle to a safe state failed", self.uav_id)
            self.last_reason = f"mission failed: {exc!r}"
            self._changed()

    async def _crashed(self, order_id: int) -> None:
        """After an unexpected error in the mission code: safe first, then the books."""
        agent, now = self.agent, self.clock.now()
        state = agent.state
        if state in (UavState.DELIVER, UavState.PREPARE) and not self._airborne():
            agent.scrub(now)  # never left the FC
            self.mission_failures["takeoff:error"] += 1
            self.current_order = None
            self._fault_until = now + self.fault_cooldown_s
            try:
                await self._make_safe()
            finally:
                await self._report(order_id, "released", now, "takeoff:error")
            return
        if state not in (UavState.DELIVER, UavState.RETURN):
            return  # WAIT / LOST: nothing is flying for this mission
        code = f"{(self.phase or Phase.TAKEOFF).value}:error"
        self.mission_failures[code] += 1
        await self._rtl()
        if state is UavState.DELIVER:  # counted as an abort, nothing learned
            agent.failed(now)
            await self._report(order_id, "aborted", now, code)
        self._changed()
        await self._landing(check_modes=False)

    def _airborne(self) -> bool:
        """In the air, by the altitude or the landed state (an unknown landed state counts
        as in the air only when armed)."""
        p = self.vehicle.position
        if p is not None and p.relative_alt_m > self.mission_limits.airborne_alt_m:
            return True
        return self.vehicle.status.off_the_ground

    def _resume_clock(self, journal: dict[str, Any]) -> None:
        """Set our clock from a journal's ``(wall_s, sim_s)`` (a driver whose clock follows
        another's, as the split agent's follows the FC's, overrides this)."""

    async def run(self) -> None:
        """Run the agent until cancelled."""
        async with asyncio.TaskGroup() as tg:
            self._tg = tg
            journal = self.read_journal()
            if journal is not None:
                self._resume_clock(journal)
            if journal is not None or self._airborne() or self.vehicle.status.armed:
                self._mission = tg.create_task(
                    self._guarded_resume(journal), name=f"fleet[uav-{self.uav_id:02d}].resume"
                )
            tg.create_task(self._status_loop(), name=f"fleet[uav-{self.uav_id:02d}].status_loop")
            tg.create_task(self._auction_loop(), name=f"fleet[uav-{self.uav_id:02d}].auction_loop")

    # -- missions --------------------------------------------------------------------

    async def _report(self, order_id: int, outcome: str, t: float, reason: str = "") -> None:
        outcome_known = outcome in ("delivered", "aborted")
        if outcome_known:
            # on record before the FC hears it: killed in between, the agent reports it
            # again when it resumes (the FC takes one report per allocation) rather than
            # resume a flight whose outcome the FC already acted on (an abort re-queued
            # and delivered by another UAV while this vehicle flew on and delivered too)
            self._reported = False
            self._write_journal()
        await self.bus.publish(
            DeliveryReport(
                order_id=order_id, uav_id=self.uav_id, outcome=outcome, time_s=t, reason=reason
            )
        )
        if outcome_known:
            self._reported = True
            self._write_journal()
        else:  # released, returned, lost: the mission is over
            self._clear_journal()

    async def _wait_reservation(self) -> bool:
        """PREPARE: charge until the policy says go (True) or the reservation lapses."""
        agent = self.agent
        while True:
            outcome = agent.check_reservation(self.soc(), self.clock.now())
            if outcome == "go":
                return True
            if outcome == "release":
                return False
            a = agent.attempt
            assert a is not None
            need = getattr(agent.policy, "required_soc", lambda d, m: None)(a.distance_m, a.mass_kg)
            wake = agent.reserved_until_s
            b = self.vehicle.battery
            if need is not None and b is not None:
                wake = min(wake, self.clock.now() + energy.charging_time_s(b.soc_percent, need))
            await self._next_sample_or(wake)

    async def _next_sample_or(self, t_s: float) -> None:
        """Wait for the next battery or position sample, or until sim time ``t_s``."""

        async def sample() -> None:
            async for _ in self.vehicle.battery_samples():
                return

        async def position() -> None:
            async for _ in self.vehicle.position_samples():
                return

        name = f"fleet[uav-{self.uav_id:02d}].wait"
        tasks = [
            asyncio.create_task(sample(), name=f"{name}.battery"),
            asyncio.create_task(position(), name=f"{name}.position"),
            asyncio.create_task(self.clock.sleep_until(t_s), name=f"{name}.clock"),
        ]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    def _watcher(self, phase: Phase, **kwargs: Any) -> PhaseWatcher:
        """A watcher for ``phase`` whose windows also cover the status's own delay.

        Status (HEARTBEAT, EXTENDED_SYS_STATE) streams at wall-clock rates, so at a speedup
        it can be ``status_lag_wall_s`` wall seconds, many sim seconds, behind.
        """
        v = self.vehicle
        self.phase = phase
        self._write_journal()
        lim = self.mission_limits
        lag = self.status_lag_wall_s * self.clock.speedup
        lim = dataclasses.replace(lim, slack_s=lim.slack_s + lag, stall_s=lim.stall_s + lag)
        return PhaseWatcher(
            phase,
            self.clock.now(),
            autopilot=getattr(v, "autopilot", ""),
            position=v.position,
            limits=lim,
            mission=self.fly_missions,
            **kwargs,
        )

    def _failure(self, ev: MissionEvent) -> None:
        self.mission_failures[ev.code] += 1
        self.last_reason = f"mission failed in {ev.phase.value}: {ev.detail or ev.reason}"
        log.warning("UAV %d: %s", self.uav_id, self.last_reason)

    async def _fly(self, award: Award) -> None:
        agent = self.agent
        try:
            if agent.state is UavState.PREPARE and not await self._wait_reservation():
                await self._report(award.order_id, "released", self.clock.now())
                self.current_order = None
                self._changed()
                return
            ev = await self._take_off(award)
        except LinkError as exc:
            ev = MissionEvent("failed", Phase.TAKEOFF, "command", self.clock.now(), str(exc))
        if ev.kind == "lost":
            self._failure(ev)
            await self._lost(ev.time_s, ev.code)
            return
        if ev.kind == "failed":  # still at the FC: the order goes straight back
            self._failure(ev)
            if agent.state in (UavState.DELIVER, UavState.PREPARE):
                agent.scrub(self.clock.now())
            await self._report(award.order_id, "released", self.clock.now(), ev.code)
            self.current_order = None
            # Stand down for a while: a vehicle that does not obey would win again at once.
            self._fault_until = self.clock.now() + self.fault_cooldown_s
            self._changed()
            await self._make_safe()
            self._changed()
            return
        await self._deliver(award.order_id)

    async def _deliver(self, order_id: int) -> None:
        """From the cruise altitude on the way out (``self._target`` set): to the customer,
        the report, and home."""
        agent = self.agent
        outcome, t, ev = await self._outbound()
        if outcome == "lost":
            assert ev is not None
            self._failure(ev)
            await self._lost(t, ev.code)
            return
        if outcome == "failed":  # on its way: counted as an abort, nothing learned
            assert ev is not None
            self._failure(ev)
            agent.failed(t)
            await self._report(order_id, "aborted", t, ev.code)
            self._changed()
            await self._recover(ev)
            return
        if outcome == "delivered":
            with contextlib.suppress(LinkError):
                await self.vehicle.release_payload()
            agent.delivered(t)
            await self._report(order_id, "delivered", t)
        else:
            agent.aborted(t)
            await self._report(order_id, "aborted", t)  # on record before the turn
            if self.fly_missions:
                try:
                    await self.vehicle.set_mission_index(LEG_HOME)  # type: ignore[attr-defined]
                except LinkError as exc:
                    log.warning("UAV %d: turning home failed (%s); RTL", self.uav_id, exc)
                    await self._rtl()
                    self._save_policy()
                    self._changed()
                    await self._landing(check_modes=False)
                    return
        self._save_policy()
        self._changed()
        await self._return_home()

    async def _guarded_resume(self, journal: dict[str, Any] | None) -> None:
        """:meth:`_resume`, as guarded as a mission."""
        order = None if journal is None else journal["order_id"]
        try:
            await self._resume(journal)
        except Exception as exc:
            log.exception("UAV %d: resuming the mission failed", self.uav_id)
            try:
                await self._crashed(-1 if order is None else order)
            except Exception:
                log.exception("UAV %d: bringing the vehicle to a safe state failed", self.uav_id)
            self.last_reason = f"resuming failed: {exc!r}"
            self._changed()

    async def _resume(self, j: dict[str, Any] | None) -> None:
        """At start-up, before any bid: take up what the vehicle and the journal say.

        In the air with a mission on record, the mission goes on where it was (the order,
        the SoC at take-off and so the abort threshold, the leg); in the air with nothing on
        record, the vehicle is brought home and lands. On the ground, an armed vehicle is
        disarmed and the recorded order is settled with the FC: the outcome reported if it
        was not, the parcel handed back if it is here, lost with the vehicle if that came
        down away from the FC.
        """
        agent, v = self.agent, self.vehicle
        airborne = self._airborne()
        if airborne:
            await self._flight_rates()
        log.warning(
            "UAV %d: starting with the vehicle %s, %s; %s",
            self.uav_id,
            "in the air" if airborne else "on the ground",
            "armed" if v.status.armed else "disarmed",
            "no mission on record"
            if j is None
            else f"order {j['order_id']} on record "
            f"({j['outcome'] or 'outbound'}, phase {j['phase'] or 'award'})",
        )
        if j is None:
            if airborne:
                agent.resume(None, UavState.RETURN)
                self._changed()
                await self._return_home()
            else:
                await self._disarm()
            return
        a = Attempt(
            order_id=j["order_id"],
            distance_m=j["distance_m"],
            mass_kg=j["mass_kg"],
            bearing_deg=j["bearing_deg"],
            soc_takeoff_percent=_nan(j["soc_takeoff_percent"]),
            takeoff_s=_nan(j["takeoff_s"]),
            outcome=j["outcome"],
        )
        self.current_order = a.order_id
        self._reported = j["reported"]
        self._target = (j["target"][0], j["target"][1])
        self._turn = None if j["turn"] is None else (j["turn"][0], j["turn"][1])
        now = self.clock.now()
        if a.outcome is None and not math.isfinite(a.soc_takeoff_percent):
            a.soc_takeoff_percent = self.soc()  # awarded, not yet off: the SoC now
        agent.resume(a, UavState.RETURN if a.outcome is not None else UavState.DELIVER)
        self._changed()
        if not airborne:
            await self._disarm()
            if j["phase"] not in (None, Phase.TAKEOFF.value) and not self._near_home():
                await self._lost(now, "landing:away")
                return
            if a.outcome is None:  # never left, or came back with its parcel
                agent.scrub(now)
                outcome = "released" if j["phase"] in (None, Phase.TAKEOFF.value) else "returned"
                await self._report(a.order_id, outcome, now)
                self.current_order = None
                self._changed()
                return
            if not self._reported:
                await self._report(a.order_id, _reported_as(a.outcome), now)
            await self._back_at_fc(now)
            return
        if coming_down(getattr(v, "autopilot", ""), v.status.mode):  # its own way down
            if a.outcome is None:  # a failsafe took it on the way out: a failure
                agent.failed(now)
                code = f"{j['phase'] or 'takeoff'}:mode_changed"
                await self._report(a.order_id, "aborted", now, code)
            elif not self._reported:
                await self._report(a.order_id, _reported_as(a.outcome), now)
            await self._landing(check_modes=False)
            return
        if self.fly_missions:
            await self._resume_mission(a, j)
            return
        if a.outcome is not None:  # on the way home
            if not self._reported:
                await self._report(a.order_id, _reported_as(a.outcome), now)
            if j["phase"] == Phase.LANDING.value:
                with contextlib.suppress(LinkError):
                    await v.land()
                await self._landing(check_modes=True)
            else:
                await self._return_home()
            return
        if j["phase"] in (None, Phase.TAKEOFF.value) and not await self._resume_climb(a):
            return
        await v.goto(self._target[0], self._target[1], self.cruise_alt_m)
        await self._deliver(a.order_id)

    async def _resume_climb(self, a: Attempt) -> bool:
        """Resumed during the take-off: watch the climb end; False if it failed (handled)."""
        ev = await self._watch(self._watcher(Phase.TAKEOFF, target_alt_m=self.cruise_alt_m))
        if ev.kind == "lost":
            self._failure(ev)
            await self._lost(ev.time_s, ev.code)
            return False
        if ev.kind == "failed":
            self._failure(ev)
            self.agent.failed(self.clock.now())
            await self._report(a.order_id, "aborted", self.clock.now(), ev.code)
            await self._recover(ev)
            return False
        return True

    async def _resume_mission(self, a: Attempt, j: dict[str, Any]) -> None:
        """Resumed in the air, flying missions. A vehicle in its mission mode flew on
        alone: past its turn point, that was the abort; past the customer with no outcome
        on record, it delivered (the mission's DO_GRIPPER). An outcome on record with the
        vehicle still on its way out means the turn was not sent. A vehicle not in its
        mission mode (killed between the take-off and the start) gets the mission again,
        from its leg."""
        agent, v = self.agent, self.vehicle
        mv: Any = v
        now = self.clock.now()
        in_mission = v.status.mode == MISSION_MODES.get(getattr(v, "autopilot", ""))
        mv.expect_mission(self._legs())  # what the last run uploaded (the journal says)
        leg = await mv.refresh_mission_index() if in_mission else None
        log.warning("UAV %d: resuming in %s, leg %s", self.uav_id, v.status.mode, leg)
        if a.outcome is None:
            if in_mission and leg is not None and leg > LEG_OUT and self._turn is not None:
                agent.aborted(now)  # it turned at the turn point while we were away
                await self._report(a.order_id, "aborted", now)
                self._save_policy()
                self._changed()
                await self._return_home()
                return
            if in_mission and leg is not None and leg > LEG_OUT:
                # past the customer while we were away: the mission's DO_GRIPPER released
                # the parcel there
                agent.delivered(now)
                await self._report(a.order_id, "delivered", now)
                self._save_policy()
                self._changed()
                await self._return_home()
                return
            if not in_mission:
                if j["phase"] in (None, Phase.TAKEOFF.value) and not await self._resume_climb(a):
                    return
                await self._fly_mission(LEG_OUT)
            await self._deliver(a.order_id)
            return
        if not self._reported:
            await self._report(a.order_id, _reported_as(a.outcome), now)
        if not in_mission:
            await self._fly_mission(LEG_HOME)
        elif leg is None or leg <= LEG_OUT:
            await mv.set_mission_index(LEG_HOME)
        if j["phase"] == Phase.LANDING.value:
            await self._landing(check_modes=True)
        else:
            await self._return_home()

    async def _flight_rates(self) -> None:
        """Telemetry at the rates a flight needs (best effort)."""
        await self._rates(self.flight_rates_hz)

    async def _ground_rates(self) -> None:
        """Back at the FC: telemetry at the rates of a vehicle that charges (best effort),
        so that a large fleet on the ground does not stream as if it flew."""
        await self._rates(self.ground_rates_hz)

    async def _rates(self, rates: tuple[float, float]) -> None:
        """Ask for ``(battery, position)`` Hz (the status at the position's rate). A request
        no try of which was answered (a lossy link) is sent again in the background, every
        :data:`RATE_RETRY_S` wall seconds, until it is or other rates are asked for: a
        flight at the ground's rates would see its position once per 300 sim s at 300x."""
        self._rates_wanted += 1
        wanted = self._rates_wanted
        left = await self._send_rates(
            wanted, [("battery", rates[0]), ("position", rates[1]), ("status", rates[1])]
        )
        if left and self._tg is not None:
            self._tg.create_task(
                self._retry_rates(wanted, left), name=f"fleet[uav-{self.uav_id:02d}].rates"
            )

    async def _send_rates(
        self, wanted: int, requests: list[tuple[str, float]]
    ) -> list[tuple[str, float]]:
        """Send ``requests`` while they are the rates wanted; return the ones that timed
        out (a refusal is final)."""
        timed_out = []
        for kind, rate in requests:
            if wanted != self._rates_wanted:
                return []  # other rates were asked for since
            try:
                await self.vehicle.set_telemetry_rate(kind, rate)
            except LinkTimeout:
                timed_out.append((kind, rate))
            except (LinkError, ValueError) as exc:  # refused, or a kind it does not know
                log.debug("UAV %d: no %s rate of %s Hz: %s", self.uav_id, kind, rate, exc)
        return timed_out

    async def _retry_rates(self, wanted: int, left: list[tuple[str, float]]) -> None:
        while left and wanted == self._rates_wanted:
            log.warning("UAV %d: telemetry rate requests unanswered: %s", self.uav_id, left)
            await asyncio.sleep(RATE_RETRY_S)
            left = await self._send_rates(wanted, left)

    async def _take_off(self, award: Award) -> MissionEvent:
        """Arm and climb to the cruise altitude; the goto waits until the vehicle is there
        (ArduPilot and PX4 both accept an early goto and then never leave the ground)."""
        v = self.vehicle
        await self._flight_rates()
        await v.load_payload(award.mass_kg)
        lat, lon = destination(
            v.home, award.bearing_deg, max(award.distance_m - self.delivery_radius_m, 0.0)
        )
        self._target = (lat, lon)
        self._turn = None
        if self.fly_missions:  # before arming: a vehicle that refuses it stays on the ground
            await v.upload_mission(self._legs())  # type: ignore[attr-defined]
        await v.arm()
        b = v.battery
        try:
            await v.takeoff(self.cruise_alt_m)
        except CommandRejected:
            # A retry (its first try went through, the ACK was lost) is refused by a
            # vehicle already climbing; the watcher tells: it climbs, or it disarms.
            if not v.status.armed:
                raise
            log.info("UAV %d: NAV_TAKEOFF refused while armed; watching", self.uav_id)
        # Charging stops when armed and the vehicle draws hover power from lift-off on:
        # (take-off time, last ground reading) anchors the discharge line, so one sample in
        # the air is enough to predict the abort.
        self._anchor = None if b is None else (self.clock.now(), b.soc_percent)
        ev = await self._watch(self._watcher(Phase.TAKEOFF, target_alt_m=self.cruise_alt_m))
        if ev.kind == "done":
            await self._head_out()
        return ev

    def _legs(self) -> list[Waypoint]:
        """The delivery as a mission: :data:`LEG_OUT`, :data:`LEG_HOME`, :data:`LEG_LAND`."""
        home = self.vehicle.home
        low = min(self.approach_alt_m, self.cruise_alt_m)
        out = self._turn if self._turn is not None else self._target
        return [  # at the customer the autopilot opens the gripper itself (DO_GRIPPER)
            Waypoint(out[0], out[1], self.cruise_alt_m, release=self._turn is None),
            Waypoint(home[0], home[1], low),
            Waypoint(home[0], home[1], 0.0, land=True),
        ]

    async def _head_out(self) -> None:
        """At the cruise altitude over the FC: on to the customer."""
        if self.fly_missions:
            v: Any = self.vehicle
            await v.start_mission()
            if v.mission_index not in (None, LEG_OUT):  # PX4 may show its last item still
                await v.set_mission_index(LEG_OUT)
        else:
            await self.vehicle.goto(self._target[0], self._target[1], self.cruise_alt_m)

    async def _fly_mission(self, leg: int) -> None:
        """(Re)upload the delivery's mission and fly it from ``leg`` (a resumed flight the
        vehicle is not flying as a mission: the upload before take-off may not have been
        this one's)."""
        v: Any = self.vehicle
        await v.upload_mission(self._legs())
        if leg > LEG_OUT:
            await v.set_mission_index(leg)
        await v.start_mission()
        if v.mission_index not in (None, leg):
            await v.set_mission_index(leg)

    def landing_reserve_s(self) -> float:
        """Flight time kept in reserve for landing when the abort threshold is set.

        The paper's return budget (``xi * SoC_takeoff``) pays for the flight home, not for
        the last metres down or for the agent's reaction time, which a physical vehicle
        needs on top: descending from ``approach_alt_m``, 2 s, and 10 ms of wall-clock
        latency at the current speedup. 0 with ``landing_reserve=False`` (the exact rule).
        """
        if not self.landing_reserve:
            return 0.0
        return self.approach_alt_m / self.descent_rate_m_s + 2.0 + 0.01 * self.clock.speedup

    def _vehicle_to_clock(self, t_vehicle: float, seen_now: bool) -> float:
        """Map a vehicle timestamp to our clock.

        The offset is the smallest ``now - sample time`` seen at the moment a sample
        arrived (the latency floor): taken later, a sample's age would shift every
        prediction late. (A vehicle clock that drifts from our speedup, such as SITL under
        load, moves predictions early by the drift; see the README.)
        """
        if seen_now:
            self._last_offset = self.clock.now() - t_vehicle
            self._offset = min(self._offset, self._last_offset)
        off = self._offset if math.isfinite(self._offset) else self.clock.now() - t_vehicle
        return t_vehicle + off

    async def _fly_to(
        self, lat: float, lon: float, threshold: float | None, phase: Phase
    ) -> tuple[str, float, MissionEvent | None]:
        """Watch the flight to ``(lat, lon)``: ``("arrived"|"aborted"|"failed"|"lost", sim
        time, the watcher's event for a failure)``.

        With a ``threshold`` the abort condition ``SoC <= threshold`` is watched too. Both
        events are predicted between samples (the SoC falls linearly; the vehicle flies
        straight at a constant ground speed), so each is acted on at its own moment; at
        low speedups home is reached only within ``arrive_tolerance_m``. The phase's
        :class:`PhaseWatcher` ends a flight that does not progress.
        """
        v = self.vehicle
        watcher = self._watcher(phase, target=(lat, lon))
        base_threshold = threshold
        trend = LinearTrend()
        # Samples from before this leg (e.g. taken on the ground while charging) would bend
        # the fitted discharge line: only what arrives from now on counts.
        seen_b = v.battery.time_s if v.battery is not None else -math.inf
        last_soc = math.nan
        # Home is reached, not predicted, while positions come often enough (under 1 sim s
        # apart): a real autopilot slows down over its last tens of metres and a landing
        # commanded at the predicted arrival lands short (PX4 SITL: 30-50 m). At a high
        # speedup a sample covers many sim seconds and the prediction is what keeps the
        # vehicle from hovering at home until the next one.
        predict_home = self.clock.speedup / self.flight_rates_hz[1] > 1.0
        seen_p = -math.inf
        # An arrival is predicted from when the position was seen here, not from the
        # vehicle-clock offset the abort uses: late by the latency, so a vehicle waits a
        # moment at its target, never lands or releases short of it. The offset's latency
        # floor drifts early when the vehicle's clock falls behind ours (an emulator or a
        # SITL under load): at 500x, landings 300-460 m short of home.
        p_seen_at = math.nan
        # ...and only from positions taken after this leg began: the last one from before
        # its goto can show the vehicle still at home (an abort right after take-off)
        leg_p = v.position.time_s if v.position is not None else -math.inf
        if threshold is not None and self._anchor is not None and math.isfinite(self._last_offset):
            # the take-off in vehicle time, by the latest sample's offset: the latency
            # floor lags a vehicle clock that falls behind, and an anchor placed too late
            # made a slope steep enough to abort at once (500x)
            t_anchor, soc_anchor = self._anchor
            trend.add(t_anchor - self._last_offset, soc_anchor)
        done_leg = LEG_OUT if phase is Phase.OUTBOUND else LEG_HOME
        guard = self.fly_missions and phase is Phase.OUTBOUND and threshold is not None
        turn_uploads = 0
        air = LinearTrend(keep=12)  # readings in the air only, for the turn point
        on_leg = False  # the vehicle said it flies this leg (an older MISSION_CURRENT may lag)
        while True:
            now = self.clock.now()
            if self.fly_missions:  # the autopilot says it is past this leg
                leg = getattr(v, "mission_index", None)
                on_leg = on_leg or leg == done_leg
                landing = phase is Phase.RETURN and v.status.landed in (
                    LandedState.LANDING,
                    LandedState.ON_GROUND,
                )
                if (on_leg and leg is not None and leg > done_leg) or landing:
                    if phase is Phase.OUTBOUND and self._turn is not None:
                        return "aborted", now, None  # it turned at the turn point
                    return "arrived", now, None
            ev = watcher.observe(now, v.status, v.position)
            if ev is not None:
                return ev.kind, ev.time_s, ev
            t_cross: float | None = None
            b = v.battery
            if threshold is not None and b is not None:
                fresh = b.time_s > seen_b
                if fresh:
                    seen_b = b.time_s
                    # Only the samples where the reading changes: real autopilots report
                    # whole percent (a staircase), and two readings 0.1 s apart across a
                    # step would fit a slope a hundred times too steep (an abort at once).
                    if b.soc_percent != last_soc:
                        trend.add(b.time_s, b.soc_percent)
                        air.add(b.time_s, b.soc_percent)
                        last_soc = b.soc_percent
                    slope = trend.slope()
                    if base_threshold is not None and slope is not None and slope < 0:
                        reserve = min(self.landing_reserve_s() * -slope, MAX_RESERVE_PERCENT)
                        threshold = base_threshold + reserve
                    self.abort_threshold_percent = threshold
                    if b.soc_percent <= threshold:
                        return "aborted", now, None
                tc = trend.time_at(threshold)
                if tc is not None:
                    t_cross = self._vehicle_to_clock(tc, False)
                self._vehicle_to_clock(b.time_s, fresh)
            t_arrive: float | None = None
            p = v.position
            if p is not None and p.time_s > leg_p:
                fresh = p.time_s > seen_p
                seen_p = max(seen_p, p.time_s)
                left = ground_distance_m(p.lat_deg, p.lon_deg, lat, lon)
                self._vehicle_to_clock(p.time_s, fresh)
                if fresh or not math.isfinite(p_seen_at):
                    p_seen_at = now
                t_p = p_seen_at
                if left <= self.arrive_tolerance_m:
                    t_arrive = min(t_p, now)
                elif p.ground_speed_m_s > 0.5 and (phase is Phase.OUTBOUND or predict_home):
                    t_arrive = t_p + left / p.ground_speed_m_s
            if (
                guard
                and t_cross is not None
                and p is not None
                and p.time_s > leg_p
                and p.ground_speed_m_s > 0.5
                and turn_uploads < MAX_TURN_UPLOADS
                and len(air) >= TURN_SAMPLES
                and (tc_air := air.time_at(threshold)) is not None
                and await self._plan_turn(p, lat, lon, self._vehicle_to_clock(tc_air, False), t_p)
            ):
                turn_uploads += 1
                continue
            if (
                t_arrive is not None
                and t_arrive <= now
                and (t_cross is None or t_arrive <= t_cross)
            ):
                return "arrived", t_arrive, None
            if t_cross is not None and t_cross <= now:
                return "aborted", t_cross, None
            wake = min(
                x for x in (t_arrive, t_cross, now + 60.0, watcher.wake_s()) if x is not None
            )
            await self._next_sample_or(wake)

    async def _plan_turn(self, p: Any, lat: float, lon: float, t_cross: float, t_p: float) -> bool:
        """The abort is predicted at ``t_cross`` (our clock), the vehicle was at ``p`` at
        ``t_p``: if that falls short of the customer, make the way out end there (a new
        mission, uploaded in flight, as PX4 and ArduPilot SITL take it). True if the
        mission was replaced."""
        speed = p.ground_speed_m_s
        margin_m = speed * TURN_MOVE_S
        left = ground_distance_m(p.lat_deg, p.lon_deg, lat, lon)
        d = speed * max(t_cross - t_p, 0.0)
        if d >= left - margin_m:
            return False  # the customer comes first
        f = d / left
        turn = (p.lat_deg + f * (lat - p.lat_deg), p.lon_deg + f * (lon - p.lon_deg))
        prev = self._turn
        if prev is not None and ground_distance_m(*prev, *turn) <= margin_m:
            return False
        self._turn = turn
        self._write_journal()  # on record first: a turn there is an abort, not a delivery
        try:
            await self.vehicle.upload_mission(self._legs())  # type: ignore[attr-defined]
        except LinkError as exc:
            log.warning("UAV %d: no turn point (%s)", self.uav_id, exc)
            self._turn = prev
            self._write_journal()
            return False
        log.info("UAV %d: turn point %.0f m ahead", self.uav_id, d)
        return True

    async def _outbound(self) -> tuple[str, float, MissionEvent | None]:
        """Fly to the customer; ``("delivered"|"aborted"|"failed"|"lost", sim time, event)``."""
        lat, lon = self._target
        outcome, t, ev = await self._fly_to(lat, lon, self.agent.abort_soc_percent, Phase.OUTBOUND)
        return ("delivered" if outcome == "arrived" else outcome), t, ev

    async def _return_home(self) -> None:
        """Fly straight home, descending to ``approach_alt_m``, and land (RTL as a fallback).

        The return has the energy the abort rule left (``xi * SoC_takeoff``), which is what
        the way out cost horizontally. An autopilot's own RTL first climbs to its return
        altitude (PX4: 60 m) and a descent at home takes time the rule did not budget for;
        descending on the way home overlaps it with the horizontal flight instead.
        """
        v = self.vehicle
        home = v.home
        try:  # descend on the way (as the climb overlaps the way out), then land from low
            if not self.fly_missions:  # a mission flies this leg and lands by itself
                await v.goto(home[0], home[1], min(self.approach_alt_m, self.cruise_alt_m))
            outcome, t, ev = await self._fly_to(home[0], home[1], None, Phase.RETURN)
            if outcome == "lost":
                assert ev is not None
                self._failure(ev)
                await self._lost(t, ev.code)
                return
            if outcome == "failed":
                assert ev is not None
                self._failure(ev)
                await self._recover(ev)
                return
            self.phase = Phase.LANDING  # on record before the command (a kill in between)
            self._write_journal()
            if not self.fly_missions:
                await v.land()
        except LinkError as exc:
            log.warning("UAV %d: going home failed (%s); RTL", self.uav_id, exc)
            await self._rtl()
        await self._landing(check_modes=True)

    async def _rtl(self) -> None:
        for _ in range(3):
            with contextlib.suppress(LinkError):
                await self.vehicle.return_to_launch()
                return

    async def _recover(self, ev: MissionEvent) -> None:
        """After a failure on the way: back to a safe state at the FC.

        Taken over (a failsafe or a pilot switched the mode), the vehicle is left to
        whoever took it; otherwise the autopilot's RTL brings it home. A vehicle that lands
        away from the FC is out of service (its parcel counts as lost).
        """
        if ev.reason not in ("mode_changed", "landed", "disarmed"):
            await self._rtl()
        await self._landing(check_modes=False)

    async def _landing(self, *, check_modes: bool) -> None:
        """Wait until the vehicle is down; then back in the queue (at the FC) or out of
        service (landed elsewhere, or it would not land)."""
        v = self.vehicle
        for attempt in range(2):
            ev = await self._watch(self._watcher(Phase.LANDING, check_modes=check_modes))
            if ev.kind == "lost":
                self._failure(ev)
                await self._lost(ev.time_s, ev.code)
                return
            if ev.kind == "done":
                break
            self._failure(ev)
            if attempt == 0:
                await self._rtl()  # did not come down in time: the autopilot's own way
                check_modes = False
        else:
            await self._lost(self.clock.now(), "landing:timeout")
            return
        await self._disarm()
        t = self.clock.now()
        await self._fresh_position()
        if not self._near_home():
            p = v.position
            where = "unknown" if p is None else f"{p.lat_deg:.6f},{p.lon_deg:.6f}"
            self.last_reason = f"landed away from the FC (at {where})"
            log.warning("UAV %d: %s", self.uav_id, self.last_reason)
            await self._lost(t, "landing:away")
            return
        await self._back_at_fc(t)

    async def _back_at_fc(self, t: float) -> None:
        """Landed at the FC: a parcel still aboard goes back to the queue, the mission ends."""
        requeue = self.agent.landed(t)
        if requeue is not None:
            await self._report(requeue, "returned", t)
        self._clear_journal()
        self.current_order = None
        self.current_bid = None
        self._changed()
        await self._ground_rates()

    async def _make_safe(self) -> None:
        """After a failed take-off at the FC: on the ground and disarmed."""
        v = self.vehicle
        if self._airborne():
            try:
                await v.land()
            except LinkError:
                await self._rtl()
            await self._watch(self._watcher(Phase.LANDING, check_modes=False))
        await self._disarm()
        await self._ground_rates()

    async def _watch(self, w: PhaseWatcher) -> MissionEvent:
        """Feed ``w`` every sample (and wake it when it asks) until the phase ends."""
        v = self.vehicle
        while (ev := w.observe(self.clock.now(), v.status, v.position)) is None:
            await self._next_sample_or(w.wake_s())
        return ev

    async def _disarm(self) -> None:
        """Disarm a vehicle that is still armed on the ground (best effort)."""
        disarm = getattr(self.vehicle, "disarm", None)
        if disarm is not None and self.vehicle.status.armed:
            with contextlib.suppress(LinkError):
                await disarm()

    async def _fresh_position(self) -> None:
        """Wait (three samples' time at most) for a position newer than the latest: at 500x
        a sample covers 25 sim s, and the last one from the air was seen 143 m from where
        the vehicle came down."""
        v = self.vehicle
        seen = v.position.time_s if v.position is not None else -math.inf
        wait_s = 3.0 * max(1.0, self.clock.speedup / self.flight_rates_hz[1])
        deadline = self.clock.now() + wait_s
        while (v.position is None or v.position.time_s <= seen) and self.clock.now() < deadline:
            await self._next_sample_or(deadline)

    def _near_home(self) -> bool:
        """Within 25 m of home, plus how far the vehicle flies in 20 ms of wall-clock
        latency at the speedup (at 500x a landing cannot be placed better than ~100 m)."""
        p = self.vehicle.position
        if p is None:
            return False
        h = self.vehicle.home
        radius = 25.0 + 0.02 * self.clock.speedup * 10.0
        return ground_distance_m(h[0], h[1], p.lat_deg, p.lon_deg) < radius

    async def _lost(self, t: float, reason: str = "") -> None:
        order = self.agent.lost(t)
        if not self.last_reason.startswith("landed away"):
            self.last_reason = "vehicle lost" + (f" ({reason})" if reason else "")
        await self._report(-1 if order is None else order, "lost", t, reason)
        self.current_order = None
        self._changed()
