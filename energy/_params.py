"""Physical parameters of the UAV, battery and charger (Table 1 of the paper)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

__all__ = ["EnergyParams"]


@dataclass(frozen=True, slots=True, kw_only=True)
class EnergyParams:
    """UAV, battery and charger constants; defaults are Table 1 of the paper.

    Parameters
    ----------
    frame_mass_kg : float, default 10
        Frame mass ``m_f`` (kg), > 0.
    battery_mass_kg : float, default 10
        Battery mass ``m_b`` (kg), > 0.
    n_rotors : int, default 8
        Number of rotors ``n_r``, >= 1.
    rotor_disc_area_m2 : float, default 0.27
        Area ``zeta`` of the spinning blade disc of one rotor (m^2), > 0.
    speed_m_s : float, default 10
        Nominal cruise speed ``v_a`` (m/s), > 0.
    capacity_wh : float, default 800
        Theoretical battery capacity ``C_theoretical`` (Wh), > 0.
    charger_power_w : float, default 100
        Charger power ``P_c`` (W), > 0.
    charger_efficiency : float, default 0.95
        Charger efficiency ``gamma_c``, in (0, 1].
    gravity_m_s2 : float, default 9.81
        Gravitational acceleration ``g`` (m/s^2), > 0.
    air_density_kg_m3 : float, default 1.225
        Air density ``rho`` at 15 degC (kg/m^3), > 0.
    """

    frame_mass_kg: float = 10.0
    battery_mass_kg: float = 10.0
    n_rotors: int = 8
    rotor_disc_area_m2: float = 0.27
    speed_m_s: float = 10.0
    capacity_wh: float = 800.0
    charger_power_w: float = 100.0
    charger_efficiency: float = 0.95
    gravity_m_s2: float = 9.81
    air_density_kg_m3: float = 1.225

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise TypeError(f"{f.name} must be a number, got {value!r}")
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"{f.name} must be finite and > 0, got {value!r}")
        if self.charger_efficiency > 1:
            raise ValueError(
                f"charger_efficiency must be in (0, 1], got {self.charger_efficiency!r}"
            )
        if int(self.n_rotors) != self.n_rotors:
            raise ValueError(f"n_rotors must be a whole number, got {self.n_rotors!r}")

    @property
    def charge_time_constant_s(self) -> float:
        """Time constant of the charging ODE, ``3600 C / (gamma_c P_c)`` seconds.

        With Table 1 this is 30315.8 s (505.3 min): the paper's "505 min to fully charge".
        """
        return 3600.0 * self.capacity_wh / (self.charger_efficiency * self.charger_power_w)
