"""``fleet emulate``: run an emulated fleet until SIGINT/SIGTERM, printing the endpoints."""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from typing import Any

from mav_sim._config import AUTOPILOTS, EmulatorConfig
from mav_sim._fleet import EmulatedFleet

__all__ = ["build_config", "register", "run"]


def _soh_pair(text: str) -> tuple[float, float]:
    try:
        low, high = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--soh must be LOW,HIGH, got {text!r}") from None
    return low, high


def _key(text: str) -> bytes:
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--signing-key must be hex, got {text!r}") from None
    if len(key) != 32:
        raise argparse.ArgumentTypeError(
            f"--signing-key must be 32 bytes (64 hex digits), got {len(key)} bytes: {text!r}"
        )
    return key


def register(subparsers: Any) -> None:
    """Add the ``emulate`` sub-command to the ``fleet`` parser."""
    p = subparsers.add_parser(
        "emulate",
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
    p.add_argument("--speedup", type=float, default=1.0, metavar="S", help="sim/wall ratio")
    p.add_argument("--seed", type=int, default=0, metavar="K", help="RNG seed")
    p.add_argument(
        "--soh", type=_soh_pair, default=(0.5, 1.0), metavar="LOW,HIGH", help="SoH ~ U(LOW,HIGH)"
    )
    p.add_argument("--signing-key", type=_key, default=None, metavar="HEX", help="32-byte key")
    p.add_argument("--tlog", default=None, metavar="FILE", help="write a .tlog of all traffic")
    p.add_argument(
        "--gcs-timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="GCS heartbeat failsafe (wall s, <= 0 disables)",
    )
    p.set_defaults(func=run)


def build_config(args: argparse.Namespace) -> EmulatorConfig:
    """The EmulatorConfig for parsed ``fleet emulate`` arguments (ValueError if invalid)."""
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
            signing_key=args.signing_key,
            tlog_path=args.tlog,
            gcs_failsafe_timeout_s=args.gcs_timeout if args.gcs_timeout > 0 else None,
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
