"""Multicopter flight kinematics shared by the emulator and the fakes: pure, exact, no I/O.

A vehicle flies in a local north/east/up frame (metres, see :mod:`energy.geo`). Towards a
target it moves horizontally in a straight line at the cruise speed and vertically at the
climb or descent rate, both at the same time, so a path is piecewise linear and every event
(altitude reached, target reached) has an exact time. While airborne it draws the paper's
hover power ``energy.power_w(payload_kg)`` whatever its motion (the model has no speed
term). :func:`move` advances a position by ``dt_s`` seconds; :func:`leg_times_s` gives the
times at which the horizontal and the vertical part of a leg end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from energy._model import DEFAULT_PARAMS, discharge_rate_pct_s, power_w
from energy._params import EnergyParams

__all__ = ["FlightRates", "Motion", "Vec3", "draw", "leg_times_s", "move"]

#: (north_m, east_m, up_m) in the local frame.
Vec3 = tuple[float, float, float]

_EPS_M = 1e-6


@dataclass(frozen=True, slots=True, kw_only=True)
class FlightRates:
    """Cruise speed and vertical rates (m/s, all > 0)."""

    speed_m_s: float
    climb_m_s: float
    descent_m_s: float

    def __post_init__(self) -> None:
        for name in ("speed_m_s", "climb_m_s", "descent_m_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise TypeError(f"{name} must be a number, got {value!r}")
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")


@dataclass(frozen=True, slots=True)
class Motion:
    """Where :func:`move` left the vehicle and with which velocity (m/s, up positive)."""

    position: Vec3
    velocity: Vec3
    horizontal_done: bool
    vertical_done: bool


def leg_times_s(position: Vec3, target: Vec3, rates: FlightRates) -> tuple[float, float]:
    """Seconds until the horizontal and the vertical part of the leg are done (0 if done)."""
    dn, de, du = target[0] - position[0], target[1] - position[1], target[2] - position[2]
    dh = math.hypot(dn, de)
    th = dh / rates.speed_m_s if dh > _EPS_M else 0.0
    vrate = rates.climb_m_s if du > 0 else rates.descent_m_s
    tv = abs(du) / vrate if abs(du) > _EPS_M else 0.0
    return th, tv


def move(position: Vec3, target: Vec3, dt_s: float, rates: FlightRates) -> Motion:
    """Fly ``dt_s`` seconds from ``position`` towards ``target`` (exact; stops on arrival)."""
    if dt_s < 0:
        raise ValueError(f"dt_s must be >= 0, got {dt_s!r}")
    n, e, u = position
    tn, te, tu = target
    th, tv = leg_times_s(position, target, rates)
    vn = ve = vu = 0.0
    if th > 0.0:
        dh = math.hypot(tn - n, te - e)
        vn = (tn - n) / dh * rates.speed_m_s
        ve = (te - e) / dh * rates.speed_m_s
        if dt_s >= th:
            n, e = tn, te
        else:
            n, e = n + vn * dt_s, e + ve * dt_s
    if tv > 0.0:
        vu = rates.climb_m_s if tu > u else -rates.descent_m_s
        u = tu if dt_s >= tv else u + vu * dt_s
    return Motion((n, e, u), (vn, ve, vu), dt_s >= th, dt_s >= tv)


def draw(
    payload_kg: float, soh: float, params: EnergyParams = DEFAULT_PARAMS
) -> tuple[float, float]:
    """``(power_w, discharge_pct_per_s)`` of a flying vehicle (hover power, Sec. 4.1)."""
    return (
        float(power_w(float(payload_kg), params)),
        float(discharge_rate_pct_s(float(payload_kg), float(soh), params)),
    )
