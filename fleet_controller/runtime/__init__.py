"""The asyncio runtime: the FC and one bidding agent per UAV, in the loop with vehicles.

Both services drive the sans-I/O core that the fast simulator drives
(:class:`~fleet_controller.core.fc.FulfilmentCentre`,
:class:`~fleet_controller.core.agent.UavAgent`);
what is here is only I/O: the bus, the clock and the Vehicle seam.

- :class:`FcService` reveals orders as they arrive, advertises one task per 2-s slot of sim
  time while some UAV is available (rule (i)), collects bids until every available UAV has
  answered (or the bid window closes), resolves the auction with the core and publishes the
  award. Only the FC awards, so a lost bid can never make two UAVs take the same order.
- :class:`AgentService` answers every task with a bid or a decline, flies the missions it
  is awarded (load, arm, take off, go to the customer, release, RTL), aborts at
  ``SoC <= xi * SoC_takeoff`` and learns after each attempt. Between telemetry samples it
  predicts when the SoC will cross the threshold and when the vehicle will reach the
  customer, so both happen at the right moment however high the speedup.

Each service runs its loops as named tasks in a TaskGroup owned by :meth:`run`.
"""

from fleet_controller.runtime.agent_service import AgentService
from fleet_controller.runtime.fc_service import FcService, FcStats

__all__ = ["AgentService", "FcService", "FcStats"]
