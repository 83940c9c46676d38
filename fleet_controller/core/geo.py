"""Flat-earth geography around the FC: a thin re-export of :mod:`energy.geo`.

The emulator, the fakes and the runtime share one local tangent plane, so a target ``d``
metres away is flown as ``d`` metres everywhere.
"""

from __future__ import annotations

from energy.geo import bearing_distance, destination, ground_distance_m

__all__ = ["bearing_distance", "destination", "ground_distance_m"]
