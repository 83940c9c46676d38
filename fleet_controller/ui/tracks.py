"""Thinned flight paths per UAV (for the web view and the GeoJSON export; no web library).

A UAV's key is its id (one FC), or ``(fc, uav_id)`` with several FCs, whose UAV ids
repeat from FC to FC: such a key is ``"fc:uav_id"`` in :meth:`Tracks.take_new` and
:meth:`Tracks.all` (:func:`key_text`).
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from collections.abc import Hashable
from typing import TYPE_CHECKING, Any

from fleet_controller.experiments.run_report import Simplifier, perpendicular_deviation

if TYPE_CHECKING:
    from fleet_controller.runtime.live import LiveRun

__all__ = ["TRACK_POINTS", "TRACK_TOL_M", "Tracks", "key_text"]

TRACK_TOL_M = 3.0  #: a track point is kept where the path bends by more than this
TRACK_POINTS = 4000  #: final points kept per UAV by default (the oldest go first)
_EARTH_R = 6378137.0


def key_text(key: Hashable) -> str:
    """A track's key as the page knows it: ``"3"`` (UAV 3), ``"1:3"`` (FC 1's UAV 3)."""
    if isinstance(key, tuple):
        return ":".join(str(k) for k in key)
    return str(key)


class Tracks:
    """Thinned flight paths per UAV in latitude/longitude.

    Points are compared in metres in the local tangent plane at ``origin`` (the first
    point added, unless given).
    """

    def __init__(
        self,
        origin: tuple[float, float] | None = None,
        *,
        tol_m: float = TRACK_TOL_M,
        max_points: int | None = TRACK_POINTS,
    ) -> None:
        self.origin = origin
        self.tol_m = tol_m
        self.max_points = max_points
        self.points: dict[Any, deque[list[float]]] = {}
        self._new: dict[Any, list[list[float]]] = {}
        self._simp: dict[Any, Simplifier] = {}

    def _xy(self, lat: float, lon: float) -> tuple[float, float]:
        assert self.origin is not None
        m = math.radians(1.0) * _EARTH_R
        return (
            (lon - self.origin[1]) * m * math.cos(math.radians(self.origin[0])),
            (lat - self.origin[0]) * m,
        )

    def add(self, key: Hashable, lat: float, lon: float) -> None:
        """One position of UAV ``key`` (its id, or ``(fc, uav_id)``)."""
        if not (math.isfinite(lat) and math.isfinite(lon)):
            return
        if self.origin is None:
            self.origin = (lat, lon)
        simp = self._simp.get(key)
        if simp is None:
            simp = self._simp[key] = Simplifier(
                self.tol_m, deviation=perpendicular_deviation, min_step=self.tol_m / 3
            )
            self.points[key] = deque(maxlen=self.max_points)
        x, y = self._xy(lat, lon)
        for px, py in simp.add((x, y)):
            self._final(key, px, py)

    def _final(self, key: Hashable, x: float, y: float) -> None:
        assert self.origin is not None
        m = math.radians(1.0) * _EARTH_R
        lat = self.origin[0] + y / m
        lon = self.origin[1] + x / (m * math.cos(math.radians(self.origin[0])))
        pt = [round(lat, 7), round(lon, 7)]
        self.points[key].append(pt)
        self._new.setdefault(key, []).append(pt)

    def flush(self) -> None:
        """Make every UAV's newest point final (at the end of a run)."""
        for key, simp in self._simp.items():
            for px, py in simp.flush():
                self._final(key, px, py)

    def take_new(self) -> dict[str, list[list[float]]]:
        """The points that became final since the last call."""
        new, self._new = self._new, {}
        return {key_text(k): v for k, v in new.items()}

    def all(self) -> dict[str, list[list[float]]]:
        """Every UAV's final points (what a page that connects now is sent)."""
        return {key_text(k): list(v) for k, v in self.points.items()}

    def follow(self, run: LiveRun, name: str, *, fc: int | None = None) -> list[asyncio.Task[None]]:
        """Add every position each of ``run``'s vehicles sends, from now on, with the FC as
        the origin (inside the event loop); the tasks, for :meth:`stop`.

        ``fc``: ``run`` is FC ``fc`` of several; its UAVs' keys are ``(fc, uav_id)``, and
        the origin stays the first FC's (the first followed).
        """
        if run.agents and (fc is None or self.origin is None):
            home = run.agents[0].vehicle.home
            self.origin = (home[0], home[1])
        where = "" if fc is None else f"fc{fc}-"
        return [
            asyncio.create_task(
                self._follow(s, s.uav_id if fc is None else (fc, s.uav_id)),
                name=f"fleet[{where}uav-{s.uav_id:02d}].{name}",
            )
            for s in run.agents
        ]

    async def _follow(self, s: Any, key: Hashable) -> None:
        p = s.vehicle.position
        if p is not None:
            self.add(key, p.lat_deg, p.lon_deg)
        async for p in s.vehicle.position_samples():
            self.add(key, p.lat_deg, p.lon_deg)

    async def stop(self, tasks: list[asyncio.Task[None]]) -> None:
        """End what :meth:`follow` started; the newest points become final."""
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        tasks.clear()
        self.flush()
