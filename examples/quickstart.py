"""Quickstart: the fleet controller flying an emulated fleet for a few sim hours.

*Covers:*

- :func:`fleet_controller.runtime.live.run_live`: a fulfilment centre (FC) and one bidding agent
  per UAV on the in-process bus, flying vehicles over real MAVLink (UDP on 127.0.0.1)
- the embedded emulator (:mod:`mav_sim`), whose batteries follow the energy model and
  whose state of health (SoH) the agents never see
- the run's metrics record (the same keys as ``fleet sim --json``)

*Scenario:*

Orders arrive at the FC about every ``TAU_MIN`` minutes. Every 2 s of sim time the FC
advertises the head of its queue; the UAVs waiting at the FC bid from their learned
policies, the winner flies out, delivers (or aborts when its SoC falls to
``XI`` x its take-off SoC) and comes back to charge. After ``HOURS`` sim hours the
vehicles still in the air are brought home and a short summary is printed.

Run it::

    python examples/quickstart.py                      # 6 UAVs, 3 sim hours at 300x (~40 s)
    python examples/quickstart.py --hours 1 --vehicles 3 --speedup 500

``fleet run --vehicles 6 --hours 3 --speedup 300 --dashboard`` does the same from the
command line, with a live view. Ctrl-C stops early and still prints the summary.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
from typing import Any

from fleet_controller.core.config import SimConfig
from fleet_controller.runtime.live import LIVE_DEFAULT_XI, LiveConfig, run_live

RANDOM_SEED = 42  # orders, SoH and initial policies all follow from it
VEHICLES = 6  # UAVs at the fulfilment centre
HOURS = 3.0  # sim hours of operation
SPEEDUP = 300.0  # sim seconds per wall second
TAU_MIN = 10.0  # min, mean time between orders
XI = LIVE_DEFAULT_XI  # abort when SoC <= XI x SoC at take-off
STRATEGY = "least-confident"  # the FC's winner rule
CRUISE_ALT_M = 10.0  # m above home


def _summary(m: dict[str, Any]) -> str:
    median = m["delivery_time_median_min"]
    lines = [
        f"quickstart: {len(m['uavs'])} UAVs, {m['sim_hours']:.2f} sim h, "
        f"{m['config']['speedup']:g}x, seed {m['config']['seed']}",
        f"  orders {m['orders']}  delivered {m['delivered']}  pending {m['pending']}  "
        f"aborted {m['aborted']}  lost {m['lost']}",
        "  median delivery time "
        + ("-" if median is None else f"{median:.1f} min")
        + f"  wall {m['wall_s']:.1f} s",
    ]
    for u in m["uavs"]:
        lines.append(
            f"  uav-{u['uav_id']:02d}  delivered {u['delivered']:3d}  aborted {u['aborted']:3d}  "
            f"at the horizon: {u['state']}"
        )
    if m.get("stopped_early"):
        lines.append("  stopped early (interrupted)")
    if m.get("airborne_at_end"):
        lines.append(f"  STILL IN THE AIR: UAVs {m['airborne_at_end']}")
    return "\n".join(lines)


async def main() -> None:
    """Run the fleet and print the summary."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--hours", type=float, default=HOURS, help=f"sim hours (default {HOURS:g})")
    p.add_argument("--vehicles", type=int, default=VEHICLES, help=f"UAVs (default {VEHICLES})")
    p.add_argument("--speedup", type=float, default=SPEEDUP, help=f"default {SPEEDUP:g}")
    args = p.parse_args()

    config = LiveConfig(
        sim=SimConfig(
            uavs=args.vehicles, tau_min=TAU_MIN, strategy=STRATEGY, seed=RANDOM_SEED, xi=XI
        ),
        hours=args.hours,
        speedup=args.speedup,
        cruise_alt_m=CRUISE_ALT_M,
    )
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    print(
        f"flying {args.vehicles} emulated UAVs for {args.hours:g} sim h at {args.speedup:g}x "
        f"(about {args.hours * 3600 / args.speedup:.0f} s) ...",
        flush=True,
    )
    metrics = await run_live(config, stop=stop)
    print(_summary(metrics))


if __name__ == "__main__":
    asyncio.run(main())
