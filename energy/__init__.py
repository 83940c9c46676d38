"""Energy models of "Ready, Bid, Go!" (Sec. 4.1): pure, exact, numpy-friendly, no I/O."""

from energy._battery import Battery
from energy._model import (
    DEFAULT_PARAMS,
    abort_soc,
    can_deliver,
    charging_time_s,
    discharge_rate_pct_s,
    endurance_s,
    flight_time_s,
    min_takeoff_soc,
    power_w,
    soc_after_charging,
    soc_after_flight,
)
from energy._params import EnergyParams

__all__ = [
    "DEFAULT_PARAMS",
    "Battery",
    "EnergyParams",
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
