"""Flat-earth helpers around the FC: the emulator flies in a local north/east/up frame.

Positions are converted to and from WGS-84 latitude/longitude with a local tangent plane
(equirectangular) at the home position: exact enough over the few kilometres of a delivery
and, more importantly, exactly invertible, so a target ``d`` metres away is flown as ``d``
metres by the emulator.
"""

from __future__ import annotations

import math

__all__ = ["EARTH_RADIUS_M", "LocalFrame", "offset_latlon"]

EARTH_RADIUS_M = 6378137.0


class LocalFrame:
    """Local north/east (m) frame anchored at ``(lat0_deg, lon0_deg)``."""

    __slots__ = ("_m_per_deg_lat", "_m_per_deg_lon", "lat0_deg", "lon0_deg")

    def __init__(self, lat0_deg: float, lon0_deg: float) -> None:
        self.lat0_deg = float(lat0_deg)
        self.lon0_deg = float(lon0_deg)
        self._m_per_deg_lat = math.radians(1.0) * EARTH_RADIUS_M
        self._m_per_deg_lon = self._m_per_deg_lat * math.cos(math.radians(lat0_deg))

    def to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(north_m, east_m) of a latitude/longitude."""
        return (
            (lat_deg - self.lat0_deg) * self._m_per_deg_lat,
            (lon_deg - self.lon0_deg) * self._m_per_deg_lon,
        )

    def to_global(self, north_m: float, east_m: float) -> tuple[float, float]:
        """(lat_deg, lon_deg) of a local position."""
        return (
            self.lat0_deg + north_m / self._m_per_deg_lat,
            self.lon0_deg + east_m / self._m_per_deg_lon,
        )


def offset_latlon(
    lat_deg: float, lon_deg: float, north_m: float, east_m: float
) -> tuple[float, float]:
    """The point ``north_m``/``east_m`` from ``(lat_deg, lon_deg)`` in the emulator's metric.

    Use it to place destinations at an exact distance from the FC.
    """
    return LocalFrame(lat_deg, lon_deg).to_global(north_m, east_m)
