"""``fleet sitl``: start N ArduCopter or PX4 SITL copters with a ground charger, until Ctrl-C.

It prints the URLs to pass to ``fleet run --connect`` (and the whole command), keeps the
instances as its children (SITL exits when its parent dies), prints each copter's charge
now and then, and stops exactly what it started on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from typing import Any

from fleet_controller.cli.formatting import DefaultsFormatter
from fleet_controller.cli.linkopts import home_arg, pair_arg

__all__ = ["build_config", "register", "run"]

_STATUS_PERIOD_S = 30.0


def register(subparsers: Any) -> None:
    """Add the ``sitl`` sub-command to the ``fleet`` parser."""
    p = subparsers.add_parser(
        "sitl",
        formatter_class=DefaultsFormatter,
        help="start ArduPilot or PX4 SITL copters with a ground charger, until Ctrl-C",
        description=(
            "Start N SITL instances (each in its own working directory, distinct homes a few "
            "metres apart, SoH-scaled batteries), a ground charger that applies the paper's "
            "charging curve to landed copters at their FC, print the URLs for "
            "'fleet run --connect', and stay in the foreground until Ctrl-C. Binaries: "
            "--binary, else $ARDUCOPTER / $PX4_SITL, else arducopter / px4 on PATH."
        ),
    )
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    p.add_argument("--vehicles", type=int, default=1, metavar="N", help="number of copters")
    p.add_argument("--speedup", type=float, default=1.0, metavar="S", help="sim/wall ratio")
    p.add_argument(
        "--home", type=home_arg, default=None, metavar="LAT,LON[,ALT]", help="the FC (default CMAC)"
    )
    p.add_argument("--spacing", type=float, default=5.0, metavar="M", help="m between homes")
    p.add_argument(
        "--soh-range",
        type=pair_arg("--soh-range"),
        default=(0.5, 1.0),
        metavar="LOW,HIGH",
        help="hidden SoH ~ U(LOW,HIGH) from --seed (default 0.5,1)",
    )
    p.add_argument("--seed", type=int, default=0, metavar="K", help="seeds the SoH draw")
    p.add_argument(
        "--charger",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="run the ground charger (default: on)",
    )
    p.add_argument(
        "--initial-soc", type=float, default=100.0, metavar="PCT", help="charge at launch"
    )
    p.add_argument(
        "--first-instance",
        type=int,
        default=0,
        metavar="I",
        help="instance number of copter 0 (ports: ArduPilot 5760+10I, PX4 14540+N)",
    )
    p.add_argument("--binary", default=None, metavar="PATH", help="the SITL binary")
    p.add_argument("--defaults", default=None, metavar="copter.parm", help="ArduPilot defaults")
    p.add_argument("--workdir", default=None, metavar="DIR", help="keep the instances' files")
    p.set_defaults(func=run)


def build_config(args: argparse.Namespace) -> Any:
    """The SitlConfig for parsed ``fleet sitl`` arguments (ConfigError if invalid)."""
    from fleet_controller.sitl import SitlConfig
    from fleet_controller.sitl.launcher import DEFAULT_HOME

    home = DEFAULT_HOME
    if args.home is not None:
        home = (args.home[0], args.home[1], args.home[2] if len(args.home) == 3 else home[2])
    return SitlConfig(
        autopilot=args.autopilot,
        vehicles=args.vehicles,
        speedup=args.speedup,
        binary=args.binary,
        defaults=args.defaults,
        first_instance=args.first_instance,
        home=home,
        spacing_m=args.spacing,
        soh_min=args.soh_range[0],
        soh_max=args.soh_range[1],
        seed=args.seed,
        charger=args.charger,
        initial_soc_percent=args.initial_soc,
        workdir=args.workdir,
    )


def _status(fleet: Any) -> str:
    charger = fleet.charger
    parts = []
    for inst in fleet.instances:
        if charger is None:
            parts.append(f"copter {inst.index}: running")
            continue
        st = charger.status[inst.index]
        soc = f"{st.soc_percent:.1f} %" if st.soc_percent == st.soc_percent else "?"
        what = "charging" if st.charging else "armed" if st.armed else "idle"
        t = f"{st.time_s:.0f} s" if st.time_s is not None else "?"
        parts.append(f"copter {inst.index}: {soc} {what} (t={t})")
    return "fleet sitl: " + "; ".join(parts)


async def _serve(config: Any) -> None:
    from fleet_controller.sitl import SitlFleet

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        print(
            f"fleet sitl: starting {config.vehicles} {config.autopilot} SITL copter(s) at "
            f"speedup {config.speedup:g} ...",
            flush=True,
        )
        async with SitlFleet(config) as fleet:
            for inst in fleet.instances:
                print(
                    f"  copter {inst.index}: sysid {inst.sysid}, {inst.url} "
                    f"(charger {inst.charger_url}), SoH {inst.soh:.3f}, "
                    f"home {inst.home[0]:.7f},{inst.home[1]:.7f}, pid {inst.pid}",
                    flush=True,
                )
            print(
                f"fleet sitl: ready; Ctrl-C to stop. Fly them with:\n  fleet run --vehicles "
                f"{config.vehicles} --speedup {config.speedup:g} --connect " + " ".join(fleet.urls),
                flush=True,
            )
            while not stop.is_set():
                try:
                    async with asyncio.timeout(_STATUS_PERIOD_S):
                        await stop.wait()
                except TimeoutError:
                    print(_status(fleet), flush=True)
            print(_status(fleet), flush=True)
        print("fleet sitl: stopped every instance it started", flush=True)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)


def run(args: argparse.Namespace) -> int:
    """Run ``fleet sitl``; 0 after a clean stop, 1 if the instances could not start."""
    from fleet_controller.sitl import SitlError

    config = build_config(args)
    try:
        asyncio.run(_serve(config))
    except SitlError as exc:
        print(f"fleet sitl: error: {exc}", file=sys.stderr)
        for note in getattr(exc, "__notes__", ()):
            print(note, file=sys.stderr)
        return 1
    return 0
