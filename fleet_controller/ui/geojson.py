"""The flown tracks of a ``fleet run`` as GeoJSON (RFC 7946), for QGIS, geojson.io or a map.

:class:`GeoJsonExport` follows a running fleet as the web view does (every vehicle's
position samples, thinned to a few metres: :class:`~fleet_controller.ui.tracks.Tracks`)
and, when the run is over, writes one ``FeatureCollection``:

- one ``Point`` per FC (``"kind": "fc"``; with one shared FC, one point),
- one ``LineString`` per UAV, its whole flown path (``"kind": "track"``, ``"uav_id"``),
- one ``Point`` per order, at its customer (``"kind": "customer"``, ``"order_id"``,
  ``"status"``, ``"uav_id"`` of the UAV that holds or delivered it, ``"mass_kg"``).

With several FCs (``fleet run --fcs N``, each FC's run attached with
:meth:`GeoJsonExport.attach_fc`), every feature also carries its ``"fc"``: one point per
FC, the tracks of every FC's UAVs (``"uav_id"`` is the UAV's number at its FC: ids
repeat from FC to FC, so ``fc`` and ``uav_id`` name a vehicle) and the customers of every
FC's orders (``order_id`` is the FC's own).

Coordinates are ``[longitude, latitude]`` in WGS 84, as RFC 7946 says.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fleet_controller.core.geo import destination
from fleet_controller.ui.fcs import fc_home
from fleet_controller.ui.tracks import Tracks

if TYPE_CHECKING:
    from fleet_controller.runtime.live import LiveConfig, LiveRun

__all__ = ["TRACK_TOL_M", "GeoJsonExport"]

TRACK_TOL_M = 5.0  #: a point is kept where the path bends by more than this


class GeoJsonExport:
    """Follows a running fleet's positions; :meth:`close` writes the GeoJSON file.

    The file is opened at once, so an unwritable path is an error before the run starts.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = self.path.open("w")
        except OSError as exc:
            raise ValueError(f"--geojson {str(path)!r}: cannot write: {exc.strerror}") from None
        self.tracks = Tracks(tol_m=TRACK_TOL_M, max_points=None)
        self.run: LiveRun | None = None
        self.fc_runs: dict[int, LiveRun] = {}  #: several FCs: each FC's run
        self._tasks: list[asyncio.Task[None]] = []

    def attach(self, run: LiveRun) -> None:
        """Start following ``run`` (inside its event loop)."""
        self.run = run
        self._tasks = self.tracks.follow(run, "geojson")

    def attach_fc(self, j: int, run: LiveRun, region: LiveConfig) -> None:
        """Start following FC ``j`` of a region (inside its event loop)."""
        if self.run is not None:
            raise ValueError("attach_fc: this export already follows one FC's run")
        self.fc_runs[j] = run
        self._tasks += self.tracks.follow(run, "geojson", fc=j)

    def collection(self) -> dict[str, Any]:
        """The ``FeatureCollection`` of what was seen so far."""
        if self.fc_runs:
            return self._region_collection()
        features: list[dict[str, Any]] = []
        homes: dict[tuple[float, float], list[int]] = {}
        run = self.run
        agents = run.agents if run is not None else []
        for s in agents:
            h = s.vehicle.home
            homes.setdefault((round(h[0], 7), round(h[1], 7)), []).append(s.uav_id)
        for (lat, lon), uavs in homes.items():
            features.append(_point(lat, lon, kind="fc", uav_ids=uavs))
        for uid, points in sorted(self.tracks.points.items()):
            if len(points) >= 2:
                features.append(_track(points, uav_id=uid))
        if run is not None:
            features.extend(_customers(run))
        return {"type": "FeatureCollection", "features": features}

    def _region_collection(self) -> dict[str, Any]:
        features: list[dict[str, Any]] = []
        runs = sorted(self.fc_runs.items())
        for j, run in runs:
            home = fc_home(run)
            if home is not None:
                uavs = [s.uav_id for s in run.agents]
                features.append(_point(home[0], home[1], kind="fc", fc=j, uav_ids=uavs))
        for (j, uid), points in sorted(self.tracks.points.items()):
            if len(points) >= 2:
                features.append(_track(points, fc=j, uav_id=uid))
        for j, run in runs:
            features.extend(_customers(run, fc=j))
        return {"type": "FeatureCollection", "features": features}

    async def close(self) -> None:
        """Stop following; write the file (the newest points made final)."""
        await self.tracks.stop(self._tasks)
        try:
            json.dump(self.collection(), self._f, separators=(",", ":"))
            self._f.write("\n")
        finally:
            self._f.close()


def _track(points: Any, **props: Any) -> dict[str, Any]:
    coords = [[lon, lat] for lat, lon in points]
    return {
        "type": "Feature",
        "geometry": {"type": "LineString", "coordinates": coords},
        "properties": {"kind": "track", **props},
    }


def _customers(run: LiveRun, **props: Any) -> list[dict[str, Any]]:
    """A point per order of ``run``'s FC at its customer (``props`` first in each)."""
    if run.fc is None or not run.agents:
        return []
    home = run.agents[0].vehicle.home
    out = []
    for oid, rec in sorted(run.fc.fc.records.items()):
        o = rec.order
        lat, lon = destination(home, o.bearing_deg, o.distance_m)
        out.append(
            _point(
                lat,
                lon,
                kind="customer",
                **props,
                order_id=oid,
                status=rec.status.value,
                uav_id=rec.uav_id,
                mass_kg=round(o.mass_kg, 3),
                distance_m=round(o.distance_m, 1),
            )
        )
    return out


def _point(lat: float, lon: float, **properties: Any) -> dict[str, Any]:
    return {
        "type": "Feature",
        "geometry": {"type": "Point", "coordinates": [round(lon, 7), round(lat, 7)]},
        "properties": properties,
    }
