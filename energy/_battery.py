"""A battery with a visible state of charge and a hidden state of health."""

from __future__ import annotations

import math

from energy._model import (
    DEFAULT_PARAMS,
    charging_time_s,
    discharge_rate_pct_s,
    flight_time_s,
    power_w,
    soc_after_charging,
)
from energy._params import EnergyParams

__all__ = ["Battery"]


class Battery:
    """State of one UAV battery, advanced in closed form.

    ``soh`` is the ground truth the UAV cannot measure: simulators and emulators own it,
    agents only ever see ``soc_percent``.

    Parameters
    ----------
    soh : float
        State of health in (0, 1]; true capacity is ``soh * params.capacity_wh``.
    soc_percent : float, default 100
        Initial state of charge, in [0, 100].
    params : EnergyParams
        Physical constants (Table 1 by default).
    """

    __slots__ = ("_soc", "consumed_wh", "params", "soh")

    def __init__(
        self, soh: float, soc_percent: float = 100.0, params: EnergyParams = DEFAULT_PARAMS
    ) -> None:
        if not (0.0 < soh <= 1.0):
            raise ValueError(f"soh must be in (0, 1], got {soh!r}")
        if not (0.0 <= soc_percent <= 100.0):
            raise ValueError(f"soc_percent must be in [0, 100], got {soc_percent!r}")
        self.soh = float(soh)
        self._soc = float(soc_percent)
        self.params = params
        self.consumed_wh = 0.0  #: energy drawn by the motors since creation (Wh)

    def __repr__(self) -> str:
        return f"Battery(soc_percent={self._soc:.3f})"

    @property
    def soc_percent(self) -> float:
        """State of charge in % of the true capacity (may be < 0 once a UAV is lost)."""
        return self._soc

    @property
    def capacity_wh(self) -> float:
        """True capacity, ``soh * C_theoretical`` (Wh)."""
        return self.soh * self.params.capacity_wh

    @property
    def energy_wh(self) -> float:
        """Energy currently stored (Wh)."""
        return self._soc / 100.0 * self.capacity_wh

    def charge(self, dt_s: float) -> None:
        """Charge for ``dt_s`` seconds (exact solution of the charging ODE)."""
        self._soc = float(soc_after_charging(self._soc, dt_s, self.params))

    def discharge(self, dt_s: float, payload_kg: float) -> None:
        """Fly for ``dt_s`` seconds carrying ``payload_kg``."""
        if dt_s < 0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s!r}")
        rate = float(discharge_rate_pct_s(payload_kg, self.soh, self.params))
        self._soc -= rate * dt_s
        self.consumed_wh += float(power_w(payload_kg, self.params)) * dt_s / 3600.0

    def run_out(self) -> None:
        """The charge is gone (a flight cut at the instant it ran out leaves a few 1e-17 %
        either side of 0 in floats: it is 0)."""
        self._soc = 0.0

    def time_to_charge_to(self, soc_percent: float) -> float:
        """Seconds of charging until the SoC reaches ``soc_percent`` (``inf`` for 100)."""
        return float(charging_time_s(self._soc, soc_percent, self.params))

    def time_to_discharge_to(self, soc_percent: float, payload_kg: float) -> float:
        """Seconds of flight with ``payload_kg`` until the SoC falls to ``soc_percent``."""
        t = float(flight_time_s(self._soc, soc_percent, payload_kg, self.soh, self.params))
        return t if math.isfinite(t) else math.inf
