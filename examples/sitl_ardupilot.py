"""The same bidding agents flying N ArduPilot SITL copters instead of the emulator.

*Covers:*

- :class:`fleet_controller.sitl.SitlFleet`: N ``arducopter`` SITL instances, each in its own
  working directory with its own ``-I``, ``--sysid`` and ``--home``, batteries scaled by a
  hidden SoH (``BATT_CAPACITY``) and the ground charger on SERIAL1 (see
  ``examples/sitl_ardupilot.md``); exactly those processes stopped again, also after an
  error or Ctrl-C
- :func:`fleet_controller.runtime.live.run_live` with ``connect=sitl.urls``: one MAVLink TCP
  link per copter (SERIAL0), the ArduPilot profile chosen from HEARTBEAT.autopilot,
  readiness checks (GPS fix, EKF position) before the first auction

*Scenario:*

A small fulfilment centre: ``VEHICLES`` copters 5 m apart, orders every ``TAU_MIN``
minutes to customers ``DISTANCE_MIN_M``-``DISTANCE_MAX_M`` m away, for ``HOURS`` sim hours
at ``SPEEDUP``x. Each copter boots (~42 s sim before it can arm), then takes part in the
auctions like an emulated one. Its battery lasts what the paper's energy model gives its
hidden SoH in hover (ArduPilot integrates the copter's own current against the scaled
capacity), and it charges on the ground at the FC along the paper's curve.

Run it (it prints ``SKIP`` and exits 0 when no ``arducopter`` binary is found)::

    ARDUCOPTER=~/ardupilot/build/sitl/bin/arducopter python examples/sitl_ardupilot.py
    python examples/sitl_ardupilot.py --vehicles 2 --hours 0.05 --speedup 10 \\
        --defaults ~/ardupilot/Tools/autotest/default_params/copter.parm
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from typing import Any

from fleet_controller.core.config import SimConfig
from fleet_controller.runtime.live import LIVE_DEFAULT_XI, LiveConfig, run_live
from fleet_controller.sitl import SitlConfig, SitlError, SitlFleet, find_binary, find_copter_parm

RANDOM_SEED = 42  # orders, initial policies and each copter's hidden SoH follow from it
VEHICLES = 3  # SITL copters
HOURS = 0.1  # sim hours of operation after boot (6 min)
SPEEDUP = 10.0  # SITL --speedup and our clock: sim seconds per wall second
TAU_MIN = 1.0  # min, mean time between orders
DISTANCE_MIN_M = 100.0  # m, nearest customer
DISTANCE_MAX_M = 400.0  # m, farthest customer (SITL copters cruise ~10 m/s)
XI = LIVE_DEFAULT_XI  # abort when SoC <= XI x SoC at take-off
CRUISE_ALT_M = 15.0  # m above home (RTL_ALT defaults to 15 m)
FIRST_INSTANCE = 0  # -I of copter 0: SERIAL0 on TCP 5760 + 10 I


def _summary(m: dict[str, Any], sitl: SitlFleet) -> str:
    lines = [
        f"sitl_ardupilot: {len(m['uavs'])} copters, {m['sim_hours'] * 60:.1f} sim min, "
        f"{m['config']['speedup']:g}x: orders {m['orders']}, delivered {m['delivered']}, "
        f"aborted {m['aborted']}, lost {m['lost']}"
    ]
    for u, inst in zip(m["uavs"], sitl.instances, strict=False):
        lines.append(
            f"  copter {u['uav_id']} (sysid {inst.sysid}, SoH {inst.soh:.2f}): "
            f"delivered {u['delivered']}, aborted {u['aborted']}"
        )
    if m.get("airborne_at_end"):
        lines.append(f"  STILL IN THE AIR: copters {m['airborne_at_end']}")
    return "\n".join(lines)


def _live_config(args: argparse.Namespace, sitl: SitlFleet) -> LiveConfig:
    return LiveConfig(
        sim=SimConfig(
            uavs=args.vehicles,
            tau_min=TAU_MIN,
            seed=RANDOM_SEED,
            xi=XI,
            distance_min_m=DISTANCE_MIN_M,
            distance_max_m=DISTANCE_MAX_M,
            soh=tuple(i.soh for i in sitl.instances),  # reported in the JSON, never to agents
        ),
        hours=args.hours,
        speedup=args.speedup,
        autopilot="ardupilot",  # the emulator's setting; the link reads it from HEARTBEAT
        cruise_alt_m=CRUISE_ALT_M,
        connect=sitl.urls,
    )


async def main() -> None:
    """Start the copters, run the FC and the agents against them, stop the copters."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicles", type=int, default=VEHICLES, help=f"default {VEHICLES}")
    p.add_argument("--hours", type=float, default=HOURS, help=f"sim hours (default {HOURS:g})")
    p.add_argument("--speedup", type=float, default=SPEEDUP, help=f"default {SPEEDUP:g}")
    p.add_argument("--defaults", metavar="copter.parm", help="ArduPilot's copter.parm")
    p.add_argument("--workdir", metavar="DIR", help="keep the instances' files here")
    p.add_argument(
        "--first-instance", type=int, default=FIRST_INSTANCE, metavar="I", help="-I of copter 0"
    )
    args = p.parse_args()

    binary = find_binary("ardupilot")
    if binary is None:
        print(
            "SKIP: no ArduPilot SITL binary (set ARDUCOPTER=/path/to/arducopter or put "
            "arducopter on PATH; see examples/sitl_ardupilot.md)"
        )
        return
    if find_copter_parm(binary, args.defaults) is None:
        print(
            f"error: found {binary} but not copter.parm: pass --defaults or set "
            "ARDUCOPTER_DEFAULTS to ArduPilot's Tools/autotest/default_params/copter.parm",
            file=sys.stderr,
        )
        raise SystemExit(2)

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    config = SitlConfig(
        autopilot="ardupilot",
        vehicles=args.vehicles,
        speedup=args.speedup,
        binary=binary,
        defaults=args.defaults,
        first_instance=args.first_instance,
        seed=RANDOM_SEED,
        workdir=args.workdir,
    )
    print(f"starting {args.vehicles} SITL copters ({binary}) ...", flush=True)
    try:
        async with SitlFleet(config) as sitl:
            print(f"flying for {args.hours:g} sim h at {args.speedup:g}x ...", flush=True)
            budget_s = args.hours * 3600.0 / args.speedup + 240.0  # + boot, landing, margins
            metrics = await asyncio.wait_for(
                run_live(_live_config(args, sitl), stop=stop), budget_s
            )
            print(_summary(metrics, sitl))
    except SitlError as exc:
        print(f"error: {exc}", file=sys.stderr)
        for note in getattr(exc, "__notes__", ()):
            print(note, file=sys.stderr)
        raise SystemExit(1) from None


if __name__ == "__main__":
    asyncio.run(main())
