"""Flat-earth geography around the FC: the local tangent plane at a reference point.

Positions are converted between WGS-84 latitude/longitude and a local north/east frame in
metres with an equirectangular projection at the reference point. Over the few kilometres
of a delivery this is exact enough and, more importantly, exactly invertible: a target
placed ``d`` metres away is flown as ``d`` metres by the emulator and the fakes, which use
the same frame. The controller, the emulator and the fakes all take their geography from
here (``fleet_controller.core.geo`` re-exports it).
"""

from __future__ import annotations

import math

__all__ = [
    "EARTH_RADIUS_M",
    "LocalFrame",
    "bearing_distance",
    "destination",
    "ground_distance_m",
    "offset_latlon",
]

#: WGS-84 equatorial radius (m), the scale of the local tangent plane.
EARTH_RADIUS_M = 6378137.0
_M_PER_DEG_LAT = math.radians(1.0) * EARTH_RADIUS_M


class LocalFrame:
    """Local north/east (m) frame anchored at ``(lat0_deg, lon0_deg)``."""

    __slots__ = ("_m_per_deg_lat", "_m_per_deg_lon", "lat0_deg", "lon0_deg")

    def __init__(self, lat0_deg: float, lon0_deg: float) -> None:
        self.lat0_deg = float(lat0_deg)
        self.lon0_deg = float(lon0_deg)
        self._m_per_deg_lat = _M_PER_DEG_LAT
        self._m_per_deg_lon = _M_PER_DEG_LAT * math.cos(math.radians(lat0_deg))

    def __repr__(self) -> str:
        return f"LocalFrame({self.lat0_deg!r}, {self.lon0_deg!r})"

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
    """The point ``north_m``/``east_m`` from ``(lat_deg, lon_deg)`` in the local frame there."""
    return LocalFrame(lat_deg, lon_deg).to_global(north_m, east_m)


def destination(
    home: tuple[float, ...], bearing_deg: float, distance_m: float
) -> tuple[float, float]:
    """``(lat, lon)`` of the point ``distance_m`` from ``home`` on ``bearing_deg``.

    ``home`` is ``(lat_deg, lon_deg, ...)``; bearings are degrees clockwise from north.
    """
    north = distance_m * math.cos(math.radians(bearing_deg))
    east = distance_m * math.sin(math.radians(bearing_deg))
    return offset_latlon(home[0], home[1], north, east)


def ground_distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Horizontal distance (m) in the local tangent plane at the first point."""
    north, east = LocalFrame(lat1, lon1).to_local(lat2, lon2)
    return math.hypot(north, east)


def bearing_distance(
    home: tuple[float, ...], lat_deg: float, lon_deg: float
) -> tuple[float, float]:
    """``(bearing_deg, distance_m)`` from ``home`` to a point: :func:`destination`'s inverse
    (bearing in [0, 360), clockwise from north)."""
    north, east = LocalFrame(home[0], home[1]).to_local(lat_deg, lon_deg)
    return math.degrees(math.atan2(east, north)) % 360.0, math.hypot(north, east)
