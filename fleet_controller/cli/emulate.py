"""``fleet emulate``: run an emulated fleet until SIGINT/SIGTERM, printing the endpoints."""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from typing import Any

from fleet_controller.cli.formatting import DefaultsFormatter
from fleet_controller.cli.linkopts import (
    add_signing_arguments,
    home_arg,
    pair_arg,
    signing_from_args,
)
from mav_sim import AUTOPILOTS, EmulatedFleet, EmulatorConfig

__all__ = ["build_config", "register", "run"]


def register(subparsers: Any) -> None:
    """Add the ``emulate`` sub-command to the ``fleet`` parser."""
    p = subparsers.add_parser(
        "emulate",
        formatter_class=DefaultsFormatter,
        help="run emulated MAVLink multicopters (PX4/ArduPilot SITL style) until Ctrl-C",
        description=(
            "Run N emulated multicopters. Vehicle i sends MAVLink to HOST:(BASE_PORT+i) "
            "(PX4 SITL layout; connect MAVSDK with udpin://HOST:PORT, pymavlink with "
            "udpin:HOST:PORT), or all to HOST:PORT with --port."
        ),
    )
    p.add_argument("--vehicles", type=int, default=1, metavar="N", help="number of vehicles")
    p.add_argument("--autopilot", choices=AUTOPILOTS, default="px4", help="personality")
    ports = p.add_mutually_exclusive_group()
    ports.add_argument("--base-port", type=int, default=14540, metavar="P", help="SITL layout")
    ports.add_argument("--port", type=int, default=None, metavar="P", help="one shared link")
    p.add_argument("--host", default="127.0.0.1", help="address to send to (default loopback)")
    p.add_argument(
        "--home", type=home_arg, default=None, metavar="LAT,LON[,ALT]",
        help="the FC, every vehicle's home (default CMAC, ArduPilot SITL's)",
    )  # fmt: skip
    p.add_argument("--speedup", type=float, default=1.0, metavar="S", help="sim/wall ratio")
    p.add_argument("--seed", type=int, default=0, metavar="K", help="RNG seed")
    p.add_argument(
        "--soh",
        type=pair_arg("--soh"),
        default=(0.5, 1.0),
        metavar="LOW,HIGH",
        help="SoH ~ U(LOW,HIGH)",
    )
    add_signing_arguments(p)
    p.add_argument("--tlog", default=None, metavar="FILE", help="write a .tlog of all traffic")
    p.add_argument(
        "--gcs-timeout",
        type=float,
        default=0.0,
        metavar="S",
        help="enable the GCS-loss failsafe (RTL) after S sim s without a GCS heartbeat "
        "(default 0: off, as on real ArduPilot and PX4)",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        type=_param,
        metavar="NAME=VALUE",
        help="set a vehicle parameter, as in a SITL defaults file (repeatable); on top of "
        "those `fleet run`'s embedded fleet sets (PX4: COM_LOW_BAT_ACT=0, the battery "
        "failsafe off: the agents' abort rule protects the battery)",
    )
    p.set_defaults(func=run)


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep or not name.strip():
            raise ValueError
        return name.strip().upper(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE (a number), got {text!r}") from None


def build_config(args: argparse.Namespace) -> EmulatorConfig:
    """The EmulatorConfig for parsed ``fleet emulate`` arguments (ValueError if invalid)."""
    from fleet_controller.runtime.fleet import EMULATOR_PARAMS, home_fields

    key, _ = signing_from_args(args)  # the emulator keeps no timestamp state (see mav_sim)
    try:
        return EmulatorConfig(
            n_vehicles=args.vehicles,
            autopilot=args.autopilot,
            base_port=args.base_port,
            port=args.port,
            host=args.host,
            speedup=args.speedup,
            seed=args.seed,
            soh_range=args.soh,
            signing_key=key,
            tlog_path=args.tlog,
            gcs_failsafe_timeout_s=args.gcs_timeout if args.gcs_timeout > 0 else None,
            params=(*EMULATOR_PARAMS.get(args.autopilot, ()), *args.param),
            **home_fields(args.home),
        )
    except TypeError as exc:
        raise ValueError(str(exc)) from exc


async def _serve(config: EmulatorConfig) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        async with EmulatedFleet(config) as fleet:
            print(
                f"fleet emulate: {config.n_vehicles} {config.autopilot} vehicle(s), "
                f"speedup {config.speedup:g}, Ctrl-C to stop",
                flush=True,
            )
            for ep in fleet.endpoints:
                ids = ",".join(map(str, ep.sysids))
                print(f"  sysid {ids}: {ep.pymavlink_url}  (MAVSDK {ep.mavsdk_url})", flush=True)
            await stop.wait()
            sent = fleet.messages_sent
            print(
                f"fleet emulate: stopped after {fleet.sim_time_s():.1f} sim s, "
                f"{sent} telemetry messages, {fleet.rejected_unsigned} unsigned rejected",
                flush=True,
            )
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)


def run(args: argparse.Namespace) -> int:
    """Run ``fleet emulate``; returns 0 after a clean stop on SIGINT/SIGTERM."""
    config = build_config(args)
    try:
        asyncio.run(_serve(config))
    except OSError as exc:
        print(f"fleet emulate: error: cannot open UDP sockets: {exc}", file=sys.stderr)
        return 1
    return 0
