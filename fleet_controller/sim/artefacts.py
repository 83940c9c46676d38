"""Learned fleet policies as files: export them at the end of a run, start a run from them.

A fleet-policy file is JSON::

    {"format": "ready-bid-go/fleet-policies", "version": 1,
     "uavs": [{"uav_id": 0, "soh": 0.73, "policy": {"kind": "linear-svm", ...}}, ...],
     "meta": {...}}

It holds each UAV's hidden SoH too, because the paper's forecasting experiment (Sec. 5.4)
continues with *the same* fleet: 8 weeks of training, then 8 more weeks with and without
reservations. Learning resumes where it stopped (the SGD step counter ``t_`` is kept; the
authors' warm start restarted it at 1).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet_controller.core.errors import ConfigError
from fleet_controller.core.policy import LinearSvmPolicy
from fleet_controller.core.validation import check_number, short_repr

__all__ = ["FORMAT", "FleetPolicies"]

FORMAT = "ready-bid-go/fleet-policies"


@dataclass(frozen=True, slots=True)
class FleetPolicies:
    """SoH and learned policy state of every UAV of a fleet."""

    soh: tuple[float, ...]
    policies: tuple[dict[str, Any] | None, ...]
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if len(self.soh) != len(self.policies):
            raise ConfigError(f"{len(self.soh)} SoH values for {len(self.policies)} policies")
        for p in self.policies:
            if p is not None:
                LinearSvmPolicy.from_state(p)  # validates

    def to_dict(self) -> dict[str, Any]:
        """The JSON form."""
        return {
            "format": FORMAT,
            "version": 1,
            "uavs": [
                {"uav_id": i, "soh": s, "policy": p}
                for i, (s, p) in enumerate(zip(self.soh, self.policies, strict=True))
            ],
            "meta": self.meta,
        }

    def save(self, path: str | Path) -> None:
        """Write the file (atomically: a partial file never replaces a good one)."""
        p = Path(path)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=1))
        tmp.replace(p)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FleetPolicies:
        """Parse the JSON form (errors name what is wrong)."""
        if data.get("format") != FORMAT:
            raise ConfigError(f"not a fleet-policy file: format={data.get('format')!r}")
        uavs = data.get("uavs")
        if not isinstance(uavs, list) or not uavs:
            raise ConfigError("fleet-policy file has no 'uavs' list")
        return cls(
            soh=tuple(_uav_soh(i, u) for i, u in enumerate(uavs)),
            policies=tuple(u.get("policy") for u in uavs),
            meta=dict(data.get("meta", {})),
        )

    @classmethod
    def load(cls, path: str | Path) -> FleetPolicies:
        """Read a file written by :meth:`save`."""
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError as exc:
            raise ConfigError(f"policy file not found: {str(p)!r}") from exc
        except json.JSONDecodeError as exc:
            raise ConfigError(f"policy file {str(p)!r} is not valid JSON: {exc}") from exc
        return cls.from_dict(data)


def _uav_soh(i: int, u: Any) -> float:
    """``uavs[i]``'s SoH, in ``(0, 1]`` as :class:`SimConfig` takes it (errors name it)."""
    if not isinstance(u, dict) or "soh" not in u:
        raise ConfigError(
            f"fleet-policy file: uavs[{i}] must be an object with a 'soh', got {short_repr(u)}"
        )
    try:
        return check_number(
            f"fleet-policy file: uavs[{i}].soh", u["soh"], lo=0.0, lo_open=True, hi=1.0
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
