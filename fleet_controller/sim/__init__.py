"""The fast event-driven simulator (``fleet sim``): the core driven by exact event times."""

from fleet_controller.core.scenario import build_agents, fleet_soh, order_schedule
from fleet_controller.sim.engine import SimResult, Simulation, run_trial

__all__ = ["SimResult", "Simulation", "build_agents", "fleet_soh", "order_schedule", "run_trial"]
