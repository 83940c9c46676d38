"""The paper's energy models (Sec. 4.1), in closed form.

Consumption (Dorling et al.): hover power of a multirotor carrying ``m_p``::

    P(m_p) = [g (m_f + m_b + m_p)]^(3/2) / sqrt(2 n_r rho zeta)      [W]
    C_ps(m_p) = P(m_p) / 3600                                         [Wh per second]
    dSoC/dt = -100 C_ps(m_p) / (C_theoretical SoH)                    [% per second]

Charging: ``dSoC/dt = (100 - SoC)/3600 * gamma_c P_c / C_theoretical`` [% per second], whose
solution is ``SoC(t) = 100 - (100 - SoC_0) exp(-t / T_c)`` with
``T_c = 3600 C_theoretical / (gamma_c P_c)`` (independent of SoH).

Every function is pure and accepts numpy arrays (broadcasting) as well as floats.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from energy._params import EnergyParams

__all__ = [
    "DEFAULT_PARAMS",
    "abort_soc",
    "can_deliver",
    "charging_time_s",
    "discharge_rate_pct_s",
    "endurance_s",
    "flight_time_s",
    "min_takeoff_soc",
    "power_w",
    "soc_after_charging",
    "soc_after_flight",
]

DEFAULT_PARAMS = EnergyParams()

FloatOrArray = float | NDArray[np.float64]


def _out(x: NDArray[np.float64]) -> FloatOrArray:
    return float(x) if np.ndim(x) == 0 else x


def _check_soh(soh: ArrayLike) -> NDArray[np.float64]:
    s = np.asarray(soh, dtype=float)
    if np.any(~(s > 0)) or np.any(s > 1):
        raise ValueError(f"soh must be in (0, 1], got {soh!r}")
    return s


def power_w(payload_kg: ArrayLike, params: EnergyParams = DEFAULT_PARAMS) -> FloatOrArray:
    """Electrical power (W) drawn while flying with ``payload_kg`` (Dorling model).

    1194.6 W empty and 1669.6 W with a 5 kg parcel for Table 1.
    """
    m = np.asarray(payload_kg, dtype=float)
    if np.any(m < 0):
        raise ValueError(f"payload_kg must be >= 0, got {payload_kg!r}")
    weight_n = params.gravity_m_s2 * (params.frame_mass_kg + params.battery_mass_kg + m)
    denom = math.sqrt(2.0 * params.n_rotors * params.air_density_kg_m3 * params.rotor_disc_area_m2)
    return _out(weight_n**1.5 / denom)


def discharge_rate_pct_s(
    payload_kg: ArrayLike, soh: ArrayLike, params: EnergyParams = DEFAULT_PARAMS
) -> FloatOrArray:
    """Magnitude of ``lambda_delivery`` in % of true capacity per second (> 0)."""
    if type(payload_kg) is float and type(soh) is float:  # fast path for one UAV
        if not (0.0 < soh <= 1.0):
            raise ValueError(f"soh must be in (0, 1], got {soh!r}")
        if payload_kg < 0:
            raise ValueError(f"payload_kg must be >= 0, got {payload_kg!r}")
        w = params.gravity_m_s2 * (params.frame_mass_kg + params.battery_mass_kg + payload_kg)
        p = w**1.5 / math.sqrt(
            2.0 * params.n_rotors * params.air_density_kg_m3 * params.rotor_disc_area_m2
        )
        return 100.0 * (p / 3600.0) / (params.capacity_wh * soh)
    s = _check_soh(soh)
    p = np.asarray(power_w(payload_kg, params))
    return _out(100.0 * (p / 3600.0) / (params.capacity_wh * s))


def soc_after_charging(
    soc_percent: ArrayLike, dt_s: ArrayLike, params: EnergyParams = DEFAULT_PARAMS
) -> FloatOrArray:
    """SoC (%) after charging for ``dt_s`` seconds from ``soc_percent``: exact ODE solution."""
    soc = np.asarray(soc_percent, dtype=float)
    dt = np.asarray(dt_s, dtype=float)
    if np.any(dt < 0):
        raise ValueError(f"dt_s must be >= 0, got {dt_s!r}")
    return _out(100.0 - (100.0 - soc) * np.exp(-dt / params.charge_time_constant_s))


def charging_time_s(
    soc_from: ArrayLike, soc_to: ArrayLike, params: EnergyParams = DEFAULT_PARAMS
) -> FloatOrArray:
    """Exact time (s) for charging to lift the SoC from ``soc_from`` to ``soc_to``.

    0 when ``soc_to <= soc_from``; ``inf`` when ``soc_to >= 100 > soc_from`` (the charge
    curve approaches 100 % only asymptotically).
    """
    if type(soc_from) is float and type(soc_to) is float:  # fast path for one UAV
        if soc_to <= soc_from:
            return 0.0
        if soc_to >= 100.0:
            return math.inf
        # np.log, as for arrays (math.log may differ in the last bit)
        return float(params.charge_time_constant_s * np.log((100.0 - soc_from) / (100.0 - soc_to)))
    a = np.asarray(soc_from, dtype=float)
    b = np.asarray(soc_to, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = params.charge_time_constant_s * np.log((100.0 - a) / (100.0 - b))
    t = np.where(b <= a, 0.0, np.where(b >= 100.0, np.inf, t))
    return _out(t)


def soc_after_flight(
    soc_percent: ArrayLike,
    dt_s: ArrayLike,
    payload_kg: ArrayLike,
    soh: ArrayLike,
    params: EnergyParams = DEFAULT_PARAMS,
) -> FloatOrArray:
    """SoC (%) after flying ``dt_s`` seconds with ``payload_kg`` (may go below 0)."""
    rate = np.asarray(discharge_rate_pct_s(payload_kg, soh, params))
    return _out(np.asarray(soc_percent, dtype=float) - rate * np.asarray(dt_s, dtype=float))


def flight_time_s(
    soc_from: ArrayLike,
    soc_to: ArrayLike,
    payload_kg: ArrayLike,
    soh: ArrayLike,
    params: EnergyParams = DEFAULT_PARAMS,
) -> FloatOrArray:
    """Exact flight time (s) until the SoC falls from ``soc_from`` to ``soc_to`` (0 if below)."""
    rate = np.asarray(discharge_rate_pct_s(payload_kg, soh, params))
    a = np.asarray(soc_from, dtype=float)
    b = np.asarray(soc_to, dtype=float)
    return _out(np.maximum(a - b, 0.0) / rate)


def endurance_s(
    payload_kg: ArrayLike,
    soh: ArrayLike = 1.0,
    soc_percent: ArrayLike = 100.0,
    params: EnergyParams = DEFAULT_PARAMS,
) -> FloatOrArray:
    """Flight time (s) from ``soc_percent`` to empty; 1725 s (28.75 min) at 5 kg, SoH 1."""
    return flight_time_s(soc_percent, 0.0, payload_kg, soh, params)


def abort_soc(soc_takeoff_percent: ArrayLike, xi: float) -> FloatOrArray:
    """The abort threshold ``xi * SoC_takeoff``: abort as soon as ``SoC <= abort_soc``."""
    if not 0.0 <= xi < 1.0:
        raise ValueError(f"xi must be in [0, 1), got {xi!r}")
    return _out(xi * np.asarray(soc_takeoff_percent, dtype=float))


def min_takeoff_soc(
    distance_m: ArrayLike,
    mass_kg: ArrayLike,
    soh: ArrayLike,
    *,
    xi: float = 0.5,
    delivery_radius_m: float = 0.0,
    params: EnergyParams = DEFAULT_PARAMS,
) -> FloatOrArray:
    """Smallest take-off SoC (%) with which the destination is reached before the abort.

    The UAV flies ``distance_m - delivery_radius_m`` with the parcel; it aborts when
    ``SoC <= xi * SoC_takeoff``. It delivers iff the flight time is at most the time to the
    abort, i.e. iff ``SoC_takeoff >= rate(m) * t_flight / (1 - xi)``. The result can exceed
    100 (the task is beyond this UAV even when full).
    """
    if not 0.0 <= xi < 1.0:
        raise ValueError(f"xi must be in [0, 1), got {xi!r}")
    d = np.asarray(distance_m, dtype=float)
    leg = np.maximum(d - delivery_radius_m, 0.0) / params.speed_m_s
    rate = np.asarray(discharge_rate_pct_s(mass_kg, soh, params))
    return _out(rate * leg / (1.0 - xi))


def can_deliver(
    distance_m: ArrayLike,
    mass_kg: ArrayLike,
    soc_percent: ArrayLike,
    soh: ArrayLike,
    *,
    xi: float = 0.5,
    delivery_radius_m: float = 0.0,
    params: EnergyParams = DEFAULT_PARAMS,
) -> bool | NDArray[np.bool_]:
    """Ground truth: does a UAV with true ``soh`` taking off at ``soc_percent`` deliver?

    True iff it reaches the destination (within ``delivery_radius_m``) before
    ``SoC <= xi * SoC_takeoff``, i.e. before it would abort. Arrival exactly at the abort
    instant counts as delivered (the destination is checked first, as in the authors' code).
    """
    d = np.asarray(distance_m, dtype=float)
    soc = np.asarray(soc_percent, dtype=float)
    leg_s = np.maximum(d - delivery_radius_m, 0.0) / params.speed_m_s
    rate = np.asarray(discharge_rate_pct_s(mass_kg, soh, params))
    ok = (soc > 0) & (rate * leg_s <= (1.0 - xi) * soc)
    return bool(ok) if np.ndim(ok) == 0 else ok
