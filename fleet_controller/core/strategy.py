"""Deployment strategies: which policy each UAV runs and how winners are chosen.

=================== ============================== ===================================
name                bidding policy                 winner
=================== ============================== ===================================
``least-confident`` learned linear SVM (Sec. 3)    lowest f/||w|| (the paper's best)
``most-confident``  learned linear SVM             highest f/||w||
``random``          learned linear SVM             random bid values, highest wins
``threshold-N``     bid iff SoC >= N (Sec. 5.3)    highest SoC
``reservation``     learned SVM + reservation bids least confident; else shortest wait
                    (Sec. 5.4)
``oracle``          ground truth of its own SoH    least spare charge (reference only)
=================== ============================== ===================================
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

import energy
from fleet_controller.core.agent import UavAgent
from fleet_controller.core.auction import WinnerRule
from fleet_controller.core.errors import ConfigError
from fleet_controller.core.policy import (
    BiddingPolicy,
    InitialFit,
    LinearSvmPolicy,
    OraclePolicy,
    ThresholdPolicy,
)

__all__ = ["STRATEGY_NAMES", "Strategy"]

STRATEGY_NAMES = (
    "least-confident",
    "most-confident",
    "random",
    "threshold-N",
    "reservation",
    "oracle",
)

_THRESHOLD = re.compile(r"^threshold-(\d+(?:\.\d+)?)$")


@dataclass(frozen=True, slots=True)
class Strategy:
    """A parsed strategy name (see the module table)."""

    name: str
    kind: str  # "learning" | "threshold" | "oracle"
    rule: WinnerRule
    random_bids: bool = False
    reservations: bool = False
    threshold_percent: float | None = None

    @classmethod
    def parse(cls, name: str) -> Strategy:
        """Parse ``least-confident``, ``threshold-80``, ... (error names the bad value)."""
        learn = "learning"
        table = {
            "least-confident": cls(name, learn, WinnerRule.LEAST_CONFIDENT),
            "most-confident": cls(name, learn, WinnerRule.MOST_CONFIDENT),
            "random": cls(name, learn, WinnerRule.HIGHEST, random_bids=True),
            "reservation": cls(name, learn, WinnerRule.LEAST_CONFIDENT, reservations=True),
            "oracle": cls(name, "oracle", WinnerRule.LEAST_CONFIDENT),
        }
        if name in table:
            return table[name]
        m = _THRESHOLD.match(name)
        if m:
            n = float(m.group(1))
            if n > 100:
                raise ConfigError(f"threshold must be in [0, 100], got {name!r}")
            return cls(name, "threshold", WinnerRule.HIGHEST, threshold_percent=n)
        raise ConfigError(f"unknown strategy {name!r}; choose one of {', '.join(STRATEGY_NAMES)}")

    @property
    def learns(self) -> bool:
        """Whether the UAVs update their policy after each attempt."""
        return self.kind == "learning"

    def make_policy(
        self,
        *,
        soh: float,
        xi: float,
        delivery_radius_m: float,
        params: energy.EnergyParams,
        alpha: float,
        mean: tuple[float, float, float],
        scale: tuple[float, float, float],
        initial_fit: InitialFit,
        task_bounds: tuple[float, float, float, float],
        rng: np.random.Generator,
    ) -> BiddingPolicy:
        """The bidding policy of one UAV. ``soh`` is used by the oracle only."""
        if self.kind == "threshold":
            assert self.threshold_percent is not None
            return ThresholdPolicy(self.threshold_percent)
        if self.kind == "oracle":
            return OraclePolicy(soh, xi=xi, delivery_radius_m=delivery_radius_m, params=params)
        return LinearSvmPolicy(
            alpha=alpha,
            mean=mean,
            scale=scale,
            initial_fit=initial_fit,
            task_bounds=task_bounds,
            random_state=rng,
        )

    def make_agent(
        self,
        uav_id: int,
        policy: BiddingPolicy,
        *,
        xi: float,
        rng: np.random.Generator,
        params: energy.EnergyParams,
    ) -> UavAgent:
        """The agent of one UAV running ``policy`` under this strategy."""
        return UavAgent(
            uav_id,
            policy,
            xi=xi,
            random_bids=rng if self.random_bids else None,
            reservations=self.reservations,
            charger=params,
        )
