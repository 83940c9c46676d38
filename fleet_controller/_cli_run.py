"""``fleet run``: the controller in the loop with MAVLink vehicles (emulated by default)."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from typing import Any

from fleet_controller._cli_sim import add_config_arguments, config_from_args, format_summary
from fleet_controller.live import LIVE_DEFAULT_XI, LiveConfig, LiveRun, run_live

__all__ = ["print_result", "register"]


def _live_config(args: argparse.Namespace) -> LiveConfig:
    extra: dict[str, Any] = {}
    if args.xi is None:
        extra["xi"] = LIVE_DEFAULT_XI
    sim = config_from_args(args, **extra)
    key = None
    if args.signing_key:
        try:
            key = bytes.fromhex(args.signing_key)
        except ValueError:
            raise ValueError(f"--signing-key must be hex, got {args.signing_key!r}") from None
        if len(key) != 32:
            raise ValueError(f"--signing-key must be 32 bytes (64 hex digits), got {len(key)}")
    return LiveConfig(
        sim=sim,
        hours=args.hours,
        speedup=args.speedup,
        autopilot=args.autopilot,
        tlog=args.tlog,
        base_port=args.base_port,
        connect=tuple(args.connect or ()),
        cruise_alt_m=args.cruise_alt,
        bid_window_s=args.bid_window,
        state_dir=args.state_dir,
        orders_file=args.orders_file,
        store_path=args.store,
        signing_key=key,
    )


async def _main(cfg: LiveConfig, args: argparse.Namespace) -> dict[str, Any]:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    holder: dict[str, LiveRun] = {}

    async def progress() -> None:
        while "run" not in holder:
            await asyncio.sleep(0.1)
        run = holder["run"]
        if args.dashboard:
            from fleet_controller.dashboard import live_dashboard

            await live_dashboard(run)
            return
        while True:
            await asyncio.sleep(2.0)
            fc = run.fc
            if fc is None:
                continue
            recs = fc.fc.records.values()
            delivered = sum(1 for r in recs if r.status == "delivered")
            air = sum(1 for s in run.agents if s.agent.state.value in ("deliver", "return"))
            print(
                f"\rsim {run.sim_time_s() / 3600:7.2f} h / {cfg.hours:g} h  "
                f"orders {len(fc.fc.records):5d}  delivered {delivered:5d}  "
                f"queued {len(fc.fc.queue):4d}  in air {air:2d}  aborted {fc.stats.aborted:4d}",
                end="",
                file=sys.stderr,
                flush=True,
            )

    task = asyncio.create_task(progress(), name="fleet[run].progress")
    try:
        return await run_live(cfg, stop=stop, on_start=lambda r: holder.__setitem__("run", r))
    finally:
        task.cancel()
        with __import__("contextlib").suppress(asyncio.CancelledError):
            await task
        if not args.dashboard:
            print(file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Run ``fleet run``."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    cfg = _live_config(args)
    return print_result(asyncio.run(_main(cfg, args)), as_json=args.json)


def print_result(metrics: dict[str, Any], *, as_json: bool) -> int:
    """Print a run's metrics (JSON or the summary table); the exit status (130 if stopped)."""
    if as_json:
        json.dump(metrics, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(format_summary(metrics))
        if metrics.get("stopped_early"):
            print("  stopped early (interrupted)")
        if metrics.get("airborne_at_end"):
            print(f"  STILL IN THE AIR: UAVs {metrics['airborne_at_end']}")
    sys.stdout.flush()
    return 130 if metrics.get("stopped_early") else 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``fleet run``."""
    p = sub.add_parser(
        "run",
        help="run the FC and the bidding agents against MAVLink vehicles (emulated by default)",
        description="Start a fulfilment centre and one bidding agent per UAV; the agents fly "
        "their vehicles over MAVLink: the embedded emulator by default, or existing vehicles "
        "(SITL, hardware) with --connect.",
    )
    add_config_arguments(p, horizon=False)
    p.set_defaults(xi=None)
    r = p.add_argument_group("run")
    r.add_argument("--vehicles", dest="uavs", type=int, metavar="N", help="fleet size")
    r.add_argument("--hours", type=float, default=24.0, help="sim hours to run (default 24)")
    r.add_argument("--speedup", type=float, default=200.0, help="sim time / wall time")
    r.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    r.add_argument("--tlog", metavar="FILE", help="record all MAVLink traffic (.tlog)")
    r.add_argument("--base-port", type=int, help="emulator: vehicle i sends to this + i")
    r.add_argument(
        "--connect", nargs="+", metavar="URL", help="fly existing vehicles (one URL each)"
    )
    r.add_argument("--cruise-alt", type=float, default=10.0, metavar="M")
    r.add_argument("--bid-window", type=float, default=0.5, metavar="S", help="wall seconds")
    r.add_argument("--state-dir", metavar="DIR", help="save/resume each agent's policy here")
    r.add_argument("--orders-file", metavar="FILE", help="JSON lines of extra orders (tailed)")
    r.add_argument("--store", metavar="FILE.sqlite", help="keep the FC's orders in SQLite")
    r.add_argument("--signing-key", metavar="HEX", help="MAVLink 2 signing key (32 bytes)")
    r.add_argument("--json", action="store_true", help="print one JSON object (as fleet sim)")
    r.add_argument("--dashboard", action="store_true", help="live terminal view")
    p.set_defaults(func=run)
