"""Energy models of "Ready, Bid, Go!" (Sec. 4.1): pure, exact, numpy-friendly, no I/O.

Also the pure geography (:mod:`energy.geo`: local tangent plane around the FC) and the
multicopter kinematics (:mod:`energy.flight`) that the emulator and the fakes share.
"""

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
from energy.flight import FlightRates, Motion, draw, leg_times_s, move
from energy.geo import LocalFrame, destination, ground_distance_m, offset_latlon

__all__ = [
    "DEFAULT_PARAMS",
    "Battery",
    "EnergyParams",
    "FlightRates",
    "LocalFrame",
    "Motion",
    "abort_soc",
    "can_deliver",
    "charging_time_s",
    "destination",
    "discharge_rate_pct_s",
    "draw",
    "endurance_s",
    "flight_time_s",
    "ground_distance_m",
    "leg_times_s",
    "min_takeoff_soc",
    "move",
    "offset_latlon",
    "power_w",
    "soc_after_charging",
    "soc_after_flight",
]
