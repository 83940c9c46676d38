"""A trial's random inputs from its seed: the orders, each UAV's SoH, the agents.

Shared by the fast simulator and the asyncio runtime, so that the same configuration
and seed give the same orders, SoH and initial policies in both modes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from fleet_controller.core.agent import UavAgent
from fleet_controller.core.config import SimConfig
from fleet_controller.core.policy import LinearSvmPolicy


class PolicySet(Protocol):
    """Saved policy states, one per UAV (``None``: keep the UAV's initial policy).

    :class:`fleet_controller.sim.artefacts.FleetPolicies` is one.
    """

    @property
    def policies(self) -> Sequence[Mapping[str, Any] | None]: ...  # pragma: no cover


__all__ = ["PolicySet", "build_agents", "fleet_soh", "order_schedule", "streams"]


def streams(seed: int) -> list[np.random.SeedSequence]:
    """Independent streams: arrivals, distances, masses, SoH, per-UAV agents, accuracy,
    bearings (added last: a child's stream depends only on its index)."""
    return np.random.SeedSequence(seed).spawn(7)


def order_schedule(
    config: SimConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All orders of the horizon: ``(arrival_s, distance_m, mass_kg, bearing_deg)`` arrays.

    ``t_1 = 0``, ``t_{j+1} = t_j + Exp(mean tau)``. Each quantity has its own stream and is
    drawn in fixed-size blocks, so a longer horizon only appends orders. The fast simulator
    and the asyncio FC draw the same orders from the same seed.
    """
    s = streams(config.seed)
    rng_t, rng_d, rng_m = (np.random.default_rng(x) for x in s[:3])
    horizon, tau = config.horizon_s, config.tau_s
    gaps: list[np.ndarray] = []
    total = 0.0
    while total < horizon:
        g = rng_t.exponential(tau, 4096)
        gaps.append(g)
        total += float(g.sum())
    t = np.concatenate(([0.0], np.cumsum(np.concatenate(gaps))))
    t = t[t < horizon]
    n = t.size
    if config.distance_distribution == "uniform":
        d = rng_d.uniform(config.distance_min_m, config.distance_max_m, n)
    else:  # uniform over the annulus area, as the authors' code draws it
        d = np.sqrt(rng_d.uniform(config.distance_min_m**2, config.distance_max_m**2, n))
    bearing = np.random.default_rng(s[6]).uniform(0.0, 360.0, n)
    m = rng_m.uniform(config.mass_min_kg, config.mass_max_kg, n)
    return t, d, m, bearing


def build_agents(
    config: SimConfig, soh: np.ndarray, *, start: PolicySet | None = None
) -> list[UavAgent]:
    """The fleet's agents with their initial policies, each from its own stream.

    Shared by the fast simulator and the asyncio runtime so that both start from the same
    policies for the same seed (``start`` overrides them with exported ones).
    """
    strategy = config.parsed_strategy
    uav_streams = streams(config.seed)[4].spawn(config.uavs)
    agents = []
    for i in range(config.uavs):
        rng = np.random.default_rng(uav_streams[i])
        policy = strategy.make_policy(
            soh=float(soh[i]),
            xi=config.xi,
            delivery_radius_m=config.delivery_radius_m,
            params=config.energy,
            alpha=config.alpha,
            mean=config.scaler_mean,
            scale=config.scaler_scale,
            initial_fit=config.initial_fit,  # type: ignore[arg-type]
            task_bounds=config.task_bounds,
            rng=rng,
        )
        if start is not None and strategy.learns and start.policies[i] is not None:
            policy = LinearSvmPolicy.from_state(start.policies[i])  # type: ignore[arg-type]
        agents.append(strategy.make_agent(i, policy, xi=config.xi, rng=rng, params=config.energy))
    return agents


def fleet_soh(config: SimConfig) -> np.ndarray:
    """Each UAV's true SoH: ``config.soh`` if given, else U(soh_min, soh_max) from the seed."""
    if config.soh is not None:
        return np.asarray(config.soh, dtype=float)
    rng = np.random.default_rng(streams(config.seed)[3])
    return rng.uniform(config.soh_min, config.soh_max, config.uavs)
