"""Configuration of an experiment: Table 1, the strategy, and the departures from the text.

The default follows the paper's text. ``preset="authors"`` switches every known departure
to what the authors' simulator does (see ``/shared/peer-simulator-notes.md`` and the README):

========================== =============== ===================================================
field                      paper (default) authors
========================== =============== ===================================================
``distance_distribution``  ``uniform``     ``area-uniform``: d = sqrt(U(d_min^2, d_max^2))
``fc_radius_m``            0               800: a return ends 800 m from the FC
``delivery_radius_m``      0               80: a delivery happens 80 m from the customer
``soc_resolution_percent`` 0 (exact)       0.1: the SoC the UAV measures is rounded
``initial_fit``            ``paper``       ``authors``: scikit-learn 1.5 ``fit()`` emulation
========================== =============== ===================================================
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import energy
from fleet_controller.core.errors import ConfigError
from fleet_controller.core.policy import PAPER_MEAN, PAPER_SCALE
from fleet_controller.core.strategy import Strategy

__all__ = ["PRESETS", "ROUTINGS", "SimConfig", "fc_grid"]

WEEK_S = 7 * 24 * 3600.0

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "authors": {
        "distance_distribution": "area-uniform",
        "fc_radius_m": 800.0,
        "delivery_radius_m": 80.0,
        "soc_resolution_percent": 0.1,
        "initial_fit": "authors",
    },
}


def _num(
    name: str,
    v: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
) -> None:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ConfigError(f"{name} must be a finite number, got {v!r}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ConfigError(f"{name} must be {'>' if lo_open else '>='} {lo:g}, got {v!r}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise ConfigError(f"{name} must be {'<' if hi_open else '<='} {hi:g}, got {v!r}")


#: How orders are handed to fulfilment centres (:mod:`fleet_controller.sim.region`).
ROUTINGS = ("nearest", "auction")


def fc_grid(n: int, spacing_m: float) -> tuple[tuple[float, float], ...]:
    """``n`` FC positions ``(east_m, north_m)`` on a square grid ``spacing_m`` apart,
    centred on the origin, filled row by row from the south-west (1: the origin)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"fcs must be a whole number >= 1, got {n!r}")
    _num("fc_spacing_m", spacing_m, lo=0, lo_open=True)
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    return tuple(
        (
            (k % cols - (cols - 1) / 2) * float(spacing_m),
            (k // cols - (rows - 1) / 2) * float(spacing_m),
        )
        for k in range(n)
    )


def _check_fcs(fcs: Any) -> tuple[tuple[float, float], ...]:
    if isinstance(fcs, str | bytes) or not hasattr(fcs, "__iter__"):
        raise ConfigError(f"fcs must list (east_m, north_m) positions, got {fcs!r}")
    out: list[tuple[float, float]] = []
    for p in fcs:
        if isinstance(p, str | bytes) or not hasattr(p, "__len__") or len(p) != 2:
            raise ConfigError(f"each of fcs must be (east_m, north_m), got {p!r}")
        for x in p:
            _num("fcs position", x)
        out.append((float(p[0]), float(p[1])))
    if not out:
        raise ConfigError("fcs must list at least one position, got []")
    if len(set(out)) != len(out):
        raise ConfigError(f"fcs lists a position twice: {out!r}")
    return tuple(out)


@dataclass(frozen=True, slots=True, kw_only=True)
class SimConfig:
    """Everything that defines one trial. Validated when built; errors name the value.

    Units are in the names. ``tau_min`` is the mean inter-arrival time of orders; the
    horizon is ``weeks`` (fractions allowed, e.g. ``weeks=1/7`` for a day). ``policies``
    names a fleet-policy file written by an earlier run (:mod:`fleet_controller.sim.artefacts`):
    the fleet then starts with those UAVs' SoH and learned policies (Sec. 5.4).

    Several fulfilment centres (beyond the paper): ``fcs`` lists their positions
    ``(east_m, north_m)`` in the service area; each has its own fleet of ``uavs`` UAVs and
    its own orders around it, one every ``tau_min`` on average, which ``routing`` hands to
    an FC (:mod:`fleet_controller.sim.region`). ``None`` is the paper: one FC.
    """

    uavs: int = 25
    tau_min: float = 20.0
    weeks: float = 8.0
    strategy: str = "least-confident"
    seed: int = 0
    xi: float = 0.5
    distance_min_m: float = 1000.0
    distance_max_m: float = 6000.0
    mass_min_kg: float = 0.5
    mass_max_kg: float = 5.0
    soh_min: float = 0.5
    soh_max: float = 1.0
    soh: tuple[float, ...] | None = None
    advert_period_s: float = 2.0
    distance_distribution: str = "uniform"
    fc_radius_m: float = 0.0
    delivery_radius_m: float = 0.0
    soc_resolution_percent: float = 0.0
    initial_fit: str = "paper"
    alpha: float = 0.01
    scaler_mean: tuple[float, float, float] = PAPER_MEAN
    scaler_scale: tuple[float, float, float] = PAPER_SCALE
    accuracy_samples: int = 1000
    policies: str | None = None
    energy: energy.EnergyParams = field(default_factory=energy.EnergyParams)
    preset: str = "paper"
    fcs: tuple[tuple[float, float], ...] | None = None
    routing: str = "nearest"

    def __post_init__(self) -> None:
        if isinstance(self.uavs, bool) or not isinstance(self.uavs, int) or self.uavs < 1:
            raise ConfigError(f"uavs must be a whole number >= 1, got {self.uavs!r}")
        _num("tau_min", self.tau_min, lo=0, lo_open=True)
        _num("weeks", self.weeks, lo=0, lo_open=True)
        Strategy.parse(self.strategy)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed must be a whole number >= 0, got {self.seed!r}")
        _num("xi", self.xi, lo=0, hi=1, hi_open=True)
        _num("distance_min_m", self.distance_min_m, lo=0, lo_open=True)
        _num("distance_max_m", self.distance_max_m, lo=0, lo_open=True)
        if self.distance_min_m > self.distance_max_m:
            raise ConfigError(
                f"distance range reversed: distance_min_m={self.distance_min_m!r} > "
                f"distance_max_m={self.distance_max_m!r}"
            )
        _num("mass_min_kg", self.mass_min_kg, lo=0)
        _num("mass_max_kg", self.mass_max_kg, lo=0)
        if self.mass_min_kg > self.mass_max_kg:
            raise ConfigError(
                f"mass range reversed: mass_min_kg={self.mass_min_kg!r} > "
                f"mass_max_kg={self.mass_max_kg!r}"
            )
        _num("soh_min", self.soh_min, lo=0, lo_open=True, hi=1)
        _num("soh_max", self.soh_max, lo=0, lo_open=True, hi=1)
        if self.soh_min > self.soh_max:
            raise ConfigError(
                f"SoH range reversed: soh_min={self.soh_min!r} > soh_max={self.soh_max!r}"
            )
        if self.soh is not None:
            object.__setattr__(self, "soh", tuple(self.soh))
            if len(self.soh) != self.uavs:
                raise ConfigError(f"soh lists {len(self.soh)} values for uavs={self.uavs}")
            for v in self.soh:
                _num("soh", v, lo=0, lo_open=True, hi=1)
        _num("advert_period_s", self.advert_period_s, lo=0, lo_open=True)
        if self.distance_distribution not in ("uniform", "area-uniform"):
            raise ConfigError(
                "distance_distribution must be 'uniform' or 'area-uniform', "
                f"got {self.distance_distribution!r}"
            )
        _num("fc_radius_m", self.fc_radius_m, lo=0)
        _num("delivery_radius_m", self.delivery_radius_m, lo=0)
        if self.delivery_radius_m >= self.distance_min_m:
            raise ConfigError(
                f"delivery_radius_m={self.delivery_radius_m!r} must be below "
                f"distance_min_m={self.distance_min_m!r}"
            )
        _num("soc_resolution_percent", self.soc_resolution_percent, lo=0, hi=10)
        q = self.soc_resolution_percent
        if q > 0 and abs(round(1 / q) * q - 1) > 1e-9 and abs(round(q) - q) > 1e-9:
            raise ConfigError(f"soc_resolution_percent must be 0, a whole number or 1/n, got {q!r}")
        if self.initial_fit not in ("paper", "authors", "none"):
            raise ConfigError(
                f"initial_fit must be 'paper', 'authors' or 'none', got {self.initial_fit!r}"
            )
        _num("alpha", self.alpha, lo=0, lo_open=True)
        for name in ("scaler_mean", "scaler_scale"):
            v = tuple(getattr(self, name))
            object.__setattr__(self, name, v)
            if len(v) != 3:
                raise ConfigError(f"{name} needs 3 values, got {v!r}")
            for x in v:
                _num(name, x)
        if any(s <= 0 for s in self.scaler_scale):
            raise ConfigError(f"scaler_scale values must be > 0, got {self.scaler_scale!r}")
        if (
            isinstance(self.accuracy_samples, bool)
            or not isinstance(self.accuracy_samples, int)
            or self.accuracy_samples < 0
        ):
            raise ConfigError(
                f"accuracy_samples must be a whole number >= 0, got {self.accuracy_samples!r}"
            )
        if self.policies is not None and not isinstance(self.policies, str):
            raise ConfigError(f"policies must be a file path, got {self.policies!r}")
        if not isinstance(self.energy, energy.EnergyParams):
            raise ConfigError(f"energy must be EnergyParams, got {self.energy!r}")
        if self.preset not in PRESETS:
            raise ConfigError(f"unknown preset {self.preset!r}; choose one of {sorted(PRESETS)}")
        if self.fcs is not None:
            object.__setattr__(self, "fcs", _check_fcs(self.fcs))
            if len(self.fcs) > 1 and (self.soh is not None or self.policies is not None):
                raise ConfigError(
                    "soh and policies give one fleet; with several fcs each FC draws its own"
                )
        if self.routing not in ROUTINGS:
            raise ConfigError(f"routing must be one of {', '.join(ROUTINGS)}, got {self.routing!r}")

    # -- derived ---------------------------------------------------------------------------

    @property
    def horizon_s(self) -> float:
        """Length of the operation period, seconds."""
        return self.weeks * WEEK_S

    @property
    def tau_s(self) -> float:
        """Mean inter-arrival time, seconds."""
        return self.tau_min * 60.0

    @property
    def parsed_strategy(self) -> Strategy:
        """The strategy as an object."""
        return Strategy.parse(self.strategy)

    @property
    def task_bounds(self) -> tuple[float, float, float, float]:
        """``(d_min, d_max, m_min, m_max)``."""
        return (self.distance_min_m, self.distance_max_m, self.mass_min_kg, self.mass_max_kg)

    # -- building --------------------------------------------------------------------------

    def replace(self, **changes: Any) -> SimConfig:
        """A copy with ``changes`` (validated)."""
        return replace(self, **changes)

    @property
    def n_fcs(self) -> int:
        """Number of fulfilment centres."""
        return 1 if self.fcs is None else len(self.fcs)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict of every field (``fcs`` and ``routing`` only with several FCs,
        so that a one-FC record is the paper's record)."""
        d = asdict(self)
        for k in ("scaler_mean", "scaler_scale", "soh"):
            if d[k] is not None:
                d[k] = list(d[k])
        if self.fcs is None:
            del d["fcs"], d["routing"]
        else:
            d["fcs"] = [list(p) for p in self.fcs]
        return d

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, preset: str | None = None) -> SimConfig:
        """Build from a flat mapping (an ``energy`` sub-mapping allowed) over a preset.

        Precedence: the preset's values, then ``data``. Unknown keys are an error.
        """
        data = dict(data)
        preset_name = preset or data.pop("preset", None) or "paper"
        data.pop("preset", None)
        if preset_name not in PRESETS:
            raise ConfigError(f"unknown preset {preset_name!r}; choose one of {sorted(PRESETS)}")
        if "fc_spacing_m" in data and not isinstance(data.get("fcs"), int):
            raise ConfigError("fc_spacing_m needs fcs = N (a grid of N FCs)")
        if isinstance(data.get("fcs"), int) and not isinstance(data["fcs"], bool):
            spacing = data.pop("fc_spacing_m", None)
            data["fcs"] = fc_grid(
                data["fcs"],
                data.get("distance_max_m", 6000.0) if spacing is None else spacing,
            )
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"unknown configuration key(s): {', '.join(unknown)}")
        values: dict[str, Any] = {**PRESETS[preset_name], **data, "preset": preset_name}
        e = values.get("energy")
        if isinstance(e, Mapping):
            enames = {f.name for f in fields(energy.EnergyParams)}
            bad = sorted(set(e) - enames)
            if bad:
                raise ConfigError(f"unknown [energy] key(s): {', '.join(bad)}")
            try:
                values["energy"] = energy.EnergyParams(**e)
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"[energy]: {exc}") from exc
        return cls(**values)

    @classmethod
    def from_toml(
        cls, path: str | Path, *, preset: str | None = None, overrides: Mapping[str, Any] = {}
    ) -> SimConfig:
        """Load a TOML file (top-level keys are fields; ``[energy]`` holds Table 1's physics)."""
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError as exc:
            raise ConfigError(f"config file not found: {str(p)!r}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {str(p)!r} is not valid TOML: {exc}") from exc
        merged = {**data, **overrides}
        if "energy" in data and "energy" in overrides:
            merged["energy"] = {**data["energy"], **overrides["energy"]}
        return cls.from_mapping(merged, preset=preset)
