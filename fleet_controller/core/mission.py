"""The mission watcher: no flight phase can hang (sans-I/O).

A delivery flies in phases (take-off, outbound, return, landing). For each, the agent
builds a :class:`PhaseWatcher`, feeds it what the vehicle reports (:meth:`~PhaseWatcher.
observe` with the latest status and position) and sleeps until the next sample or
:meth:`~PhaseWatcher.wake_s`, whichever comes first. The watcher answers with a
:class:`MissionEvent` once the phase is over: ``done`` (take-off altitude reached, the
vehicle is on the ground after landing), ``failed`` (the vehicle disarmed or landed on its
own, does not climb, does not approach its target, was switched to another mode by someone
else, or the phase took longer than its deadline) or ``lost`` (it disarmed in the air, or
reports an emergency).

Deadlines come from the vehicle's own telemetry: the altitude to climb or descend and the
distance to fly, measured when the phase starts, at conservative rates
(:class:`MissionLimits`), times a margin, plus a fixed slack. A phase also fails when it
makes no progress (0.5 m of climb, descent or approach) for ``stall_s``.

Nothing here does I/O or reads a clock: times are arguments (sim seconds on the agent's
clock), so the rules are unit-tested without asyncio.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

from fleet_controller.core.geo import ground_distance_m
from fleet_controller.core.vehicle import LandedState, PositionSample, VehicleStatus

__all__ = [
    "FLIGHT_MODES",
    "MISSION_MODES",
    "MissionEvent",
    "MissionLimits",
    "Phase",
    "PhaseWatcher",
]


class Phase(StrEnum):
    """The phases of a delivery flight that the watcher follows."""

    TAKEOFF = "takeoff"  #: armed, climbing to the cruise altitude above the FC
    OUTBOUND = "outbound"  #: on its way to the customer
    RETURN = "return"  #: on its way back to the FC
    LANDING = "landing"  #: coming down at the FC (own NAV_LAND or the autopilot's RTL)


#: The modes each phase leaves the vehicle in, by autopilot (the profile's mode names).
#: Any other mode, seen after one of these, means someone else took over: a failsafe (RTL,
#: LAND) or a pilot. Landing accepts the autopilot's own ways down.
FLIGHT_MODES: dict[str, dict[Phase, frozenset[str]]] = {
    "ardupilot": {
        Phase.TAKEOFF: frozenset({"GUIDED"}),
        Phase.OUTBOUND: frozenset({"GUIDED"}),
        Phase.RETURN: frozenset({"GUIDED"}),
        Phase.LANDING: frozenset({"GUIDED", "LAND", "RTL", "SMART_RTL", "AUTO_RTL"}),
    },
    "px4": {
        Phase.TAKEOFF: frozenset({"AUTO.TAKEOFF", "AUTO.LOITER"}),
        Phase.OUTBOUND: frozenset({"AUTO.TAKEOFF", "AUTO.LOITER"}),
        Phase.RETURN: frozenset({"AUTO.LOITER"}),
        Phase.LANDING: frozenset({"AUTO.LOITER", "AUTO.LAND", "AUTO.RTL"}),
    },
}


#: The mode a delivery flown as a mission (upload, then the autopilot flies on its own) is in
#: from the way out to the landing.
MISSION_MODES: dict[str, str] = {"ardupilot": "AUTO", "px4": "AUTO.MISSION"}


def coming_down(autopilot: str, mode: str) -> bool:
    """``mode`` is one of the autopilot's own ways down (LAND, RTL), not a mission mode."""
    modes = FLIGHT_MODES.get(autopilot)
    if modes is None:
        return False
    return mode in modes[Phase.LANDING] - modes[Phase.RETURN]


@dataclass(frozen=True, slots=True, kw_only=True)
class MissionLimits:
    """What a phase may take (sim seconds, metres).

    The rates are the slowest a working vehicle flies (ArduPilot climbs at
    ``WPNAV_SPEED_UP`` 2.5 m/s and lands at ``LAND_SPEED`` 0.5 m/s; PX4 at
    ``MPC_TKO_SPEED`` 1.5 m/s and ``MPC_LAND_SPEED`` 0.7 m/s); a phase's deadline is
    ``margin`` times what it takes at these rates, plus ``slack_s``.
    """

    min_climb_rate_m_s: float = 0.5
    min_descent_rate_m_s: float = 0.3
    min_speed_m_s: float = 1.0
    margin: float = 1.5
    slack_s: float = 30.0
    #: no progress (``progress_m`` of climb, descent or approach) in this long fails a phase
    stall_s: float = 30.0
    progress_m: float = 0.5
    #: the take-off is over this close below its altitude (or 5 % of it, if more)
    alt_tolerance_m: float = 1.0
    #: above this height (m) a disarmed vehicle is falling, not standing
    airborne_alt_m: float = 1.0

    def __post_init__(self) -> None:
        for name in (
            "min_climb_rate_m_s",
            "min_descent_rate_m_s",
            "min_speed_m_s",
            "margin",
            "stall_s",
            "progress_m",
            "alt_tolerance_m",
            "airborne_alt_m",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not (
                isinstance(v, int | float) and math.isfinite(v) and v > 0
            ):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.slack_s) and self.slack_s >= 0):
            raise ValueError(f"slack_s must be a finite number >= 0, got {self.slack_s!r}")


@dataclass(frozen=True, slots=True)
class MissionEvent:
    """How a phase ended.

    ``reason`` is one word (``reached``, ``on_ground``, ``disarmed``, ``landed``,
    ``mode_changed``, ``no_climb``, ``no_descent``, ``no_approach``, ``timeout``,
    ``disarmed_in_air``, ``emergency``); :attr:`code` is ``phase:reason``, the key the FC
    counts failures by; ``detail`` says it for a person.
    """

    kind: Literal["done", "failed", "lost"]
    phase: Phase
    reason: str
    time_s: float
    detail: str = ""

    @property
    def code(self) -> str:
        """``"<phase>:<reason>"``, e.g. ``"takeoff:disarmed"``."""
        return f"{self.phase.value}:{self.reason}"


class PhaseWatcher:
    """Watch one phase of a flight; see the module docstring.

    Parameters
    ----------
    phase : Phase
    now_s : float
        When the phase starts (the agent's clock).
    autopilot : str
        ``"px4"`` or ``"ardupilot"`` (the mode rules of :data:`FLIGHT_MODES`); another name
        turns the mode check off.
    position : PositionSample or None
        The latest position when the phase starts.
    target_alt_m : float, optional
        Take-off: the altitude above home to reach.
    target : (lat, lon), optional
        Outbound/return: where the vehicle is flying.
    limits : MissionLimits
    check_modes : bool, default True
        False: any mode is accepted (the vehicle was already taken over, or the agent
        itself asked for RTL).
    mission : bool, default False
        The flight is an uploaded mission: after the take-off the vehicle is in the
        autopilot's mission mode (:data:`MISSION_MODES`), not a guided one.
    """

    def __init__(
        self,
        phase: Phase,
        now_s: float,
        *,
        autopilot: str,
        position: PositionSample | None,
        target_alt_m: float | None = None,
        target: tuple[float, float] | None = None,
        limits: MissionLimits | None = None,
        check_modes: bool = True,
        mission: bool = False,
    ) -> None:
        self.phase = phase
        self.limits = lim = limits if limits is not None else MissionLimits()
        self.target_alt_m = target_alt_m
        self.target = target
        modes = FLIGHT_MODES.get(autopilot) if check_modes else None
        self.modes: frozenset[str] | None = None if modes is None else modes[phase]
        if modes is not None and mission and phase is not Phase.TAKEOFF:
            own = modes[Phase.LANDING] - modes[Phase.RETURN] if phase is Phase.LANDING else set()
            self.modes = frozenset({MISSION_MODES[autopilot], *own})
        self._mode_seen = False
        self._armed_seen = False
        self._airborne_seen = False
        self.started_s = now_s
        if phase is Phase.TAKEOFF:
            if target_alt_m is None or not (math.isfinite(target_alt_m) and target_alt_m > 0):
                raise ValueError(f"a take-off needs target_alt_m > 0, got {target_alt_m!r}")
            alt0 = 0.0 if position is None else position.relative_alt_m
            expected = max(target_alt_m - alt0, 0.0) / lim.min_climb_rate_m_s
        elif phase in (Phase.OUTBOUND, Phase.RETURN):
            if target is None:
                raise ValueError(f"the {phase.value} phase needs a target (lat, lon)")
            left = self._left(position)
            expected = (0.0 if left is None else left) / lim.min_speed_m_s
        else:
            alt0 = 0.0 if position is None else max(position.relative_alt_m, 0.0)
            # an RTL may climb to its return altitude first and fly home
            expected = alt0 / lim.min_descent_rate_m_s
        #: the phase fails if not over by then
        self.deadline_s = now_s + lim.margin * expected + lim.slack_s
        self._best = self._measure(position)
        self._progress_s = now_s

    # -- measures ------------------------------------------------------------------------

    def _left(self, p: PositionSample | None) -> float | None:
        if p is None or self.target is None:
            return None
        return ground_distance_m(p.lat_deg, p.lon_deg, self.target[0], self.target[1])

    def _measure(self, p: PositionSample | None) -> float | None:
        """The quantity that falls as the phase progresses."""
        if p is None:
            return None
        if self.phase is Phase.TAKEOFF:
            return -p.relative_alt_m
        if self.phase is Phase.LANDING:
            return p.relative_alt_m
        return self._left(p)

    def wake_s(self) -> float:
        """When :meth:`observe` must be called again even if no sample arrives."""
        if self.phase is Phase.LANDING:
            return self.deadline_s  # the landing's end is decided on the ground
        return min(self.deadline_s, self._progress_s + self.limits.stall_s)

    # -- the rules -----------------------------------------------------------------------

    def _end(self, kind: Literal["done", "failed", "lost"], reason: str, t: float, detail: str):
        return MissionEvent(kind, self.phase, reason, t, detail)

    def observe(
        self, now_s: float, status: VehicleStatus, position: PositionSample | None
    ) -> MissionEvent | None:
        """The phase's end, or None while it goes on."""
        lim, phase = self.limits, self.phase
        alt = None if position is None else position.relative_alt_m
        if status.emergency:
            return self._end("lost", "emergency", now_s, "the vehicle reports an emergency")
        if status.armed:
            self._armed_seen = True
        on_ground = status.landed is LandedState.ON_GROUND
        if not on_ground and alt is not None and alt > lim.airborne_alt_m:
            self._airborne_seen = True
        if not status.armed and (self._armed_seen or phase is not Phase.TAKEOFF):
            if phase is Phase.LANDING:  # its own landing detector disarmed it
                return self._end("done", "on_ground", now_s, "landed and disarmed")
            if status.landed is LandedState.IN_AIR and alt is not None and alt > lim.airborne_alt_m:
                return self._end(
                    "lost", "disarmed_in_air", now_s, f"disarmed at {alt:.1f} m above home"
                )
            return self._end("failed", "disarmed", now_s, "the vehicle disarmed on the ground")
        if phase is Phase.LANDING and on_ground:
            return self._end("done", "on_ground", now_s, "landed")
        if phase in (Phase.OUTBOUND, Phase.RETURN) and on_ground and self._airborne_seen:
            return self._end("failed", "landed", now_s, "the vehicle landed on its way")
        if self.modes is not None:
            if status.mode in self.modes:
                self._mode_seen = True
            elif self._mode_seen:
                return self._end(
                    "failed",
                    "mode_changed",
                    now_s,
                    f"switched to {status.mode} by someone else (a failsafe or a pilot)",
                )
        if phase is Phase.TAKEOFF and alt is not None and not on_ground:
            assert self.target_alt_m is not None
            need = self.target_alt_m - max(lim.alt_tolerance_m, 0.05 * self.target_alt_m)
            if alt >= need:
                return self._end("done", "reached", now_s, f"at {alt:.1f} m")
        m = self._measure(position)
        if m is not None and (self._best is None or m <= self._best - lim.progress_m):
            self._best = m
            self._progress_s = now_s
        if now_s >= self.deadline_s:
            return self._end(
                "failed",
                "timeout",
                now_s,
                f"not over after {now_s - self.started_s:.0f} s "
                f"(deadline {self.deadline_s - self.started_s:.0f} s)",
            )
        if phase is not Phase.LANDING and now_s >= self._progress_s + lim.stall_s:
            reason = {Phase.TAKEOFF: "no_climb"}.get(phase, "no_approach")
            return self._end(
                "failed", reason, now_s, f"no progress for {now_s - self._progress_s:.0f} s"
            )
        return None
