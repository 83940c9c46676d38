"""``fleet fc`` and ``fleet agent``: the split deployment over MQTT (one agent per UAV)."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from collections.abc import Awaitable, Callable
from typing import Any

from fleet_controller._cli_run import print_result
from fleet_controller._cli_sim import add_config_arguments, config_from_args
from fleet_controller.live import LIVE_DEFAULT_XI
from fleet_controller.mqtt import parse_mqtt_url

__all__ = ["register"]


def _positive(name: str, value: float | None) -> None:
    if value is not None and not value > 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")


def _live(args: argparse.Namespace, **kw: Any) -> Any:
    from fleet_controller.split import live_config

    parse_mqtt_url(args.mqtt)  # a bad URL exits 2 before anything starts
    _positive("--speedup", args.speedup)
    sim = config_from_args(args, **({"xi": LIVE_DEFAULT_XI} if args.xi is None else {}))
    return live_config(sim, hours=args.hours, **kw)


def _with_signals(main: Callable[[asyncio.Event], Awaitable[dict[str, Any]]]) -> dict[str, Any]:
    async def wrapped() -> dict[str, Any]:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        return await main(stop)

    return asyncio.run(wrapped())


def _ready(what: str, run: Any) -> None:
    print(
        f"fleet {what}: ready on {run.bus.url} at sim {run.sim_time_s():.0f} s",
        file=sys.stderr,
        flush=True,
    )


def run_fc_command(args: argparse.Namespace) -> int:
    """Run ``fleet fc``."""
    from fleet_controller.split import run_fc

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    cfg = _live(
        args,
        bid_window_s=args.bid_window,
        store_path=args.store,
        orders_file=args.orders_file,
        speedup=args.speedup,
    )
    metrics = _with_signals(
        lambda stop: run_fc(
            cfg,
            mqtt_url=args.mqtt,
            speedup=args.speedup,
            client_id=args.client_id,
            stop=stop,
            on_start=lambda run: _ready("fc", run),
        )
    )
    return print_result(metrics, as_json=args.json)


def run_agent_command(args: argparse.Namespace) -> int:
    """Run ``fleet agent``."""
    from fleet_controller.split import run_agent

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    cfg = _live(
        args,
        speedup=args.speedup or 1.0,
        state_dir=args.state_dir,
        cruise_alt_m=args.cruise_alt,
    )
    result = _with_signals(
        lambda stop: run_agent(
            cfg,
            uav_id=args.uav_id,
            mavlink_url=args.mavlink,
            mqtt_url=args.mqtt,
            sysid=args.sysid,
            client_id=args.client_id,
            stop=stop,
            on_start=lambda run: _ready(f"agent {args.uav_id}", run),
        )
    )
    print(json.dumps(result), flush=True)
    return 1 if result["airborne_at_end"] else 0


def _common(p: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    add_config_arguments(p, horizon=False)
    p.set_defaults(xi=None)
    g = p.add_argument_group("deployment")
    g.add_argument(
        "--mqtt", required=True, metavar="URL", help="mqtt://[user:pw@]host[:port][/prefix]"
    )
    g.add_argument("--uavs", "--vehicles", dest="uavs", type=int, metavar="N", help="fleet size")
    g.add_argument("--hours", type=float, default=24.0, help="sim hours of the run (default 24)")
    g.add_argument("--client-id", metavar="ID", help="MQTT client id (default: from the prefix)")
    return g


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``fleet fc`` and ``fleet agent``."""
    p = sub.add_parser(
        "fc",
        help="run the fulfilment centre alone, talking to its agents over MQTT",
        description="Run the FC of a split deployment: orders, queue and auctions over an "
        "MQTT broker (persistent session); with --store it resumes after a restart.",
    )
    g = _common(p)
    g.add_argument(
        "--speedup", type=float, metavar="S", help="sim/wall (default 1, or the stored run's)"
    )
    g.add_argument("--store", metavar="FILE.sqlite", help="keep the orders here; resume from it")
    g.add_argument("--orders-file", metavar="FILE", help="JSON lines of extra orders (tailed)")
    g.add_argument("--bid-window", type=float, default=0.5, metavar="S", help="wall seconds")
    g.add_argument("--json", action="store_true", help="print one JSON object (as fleet run)")
    p.set_defaults(func=run_fc_command)

    a = sub.add_parser(
        "agent",
        help="run one UAV's bidding agent over MQTT, flying its vehicle over MAVLink",
        description="Run the agent of UAV --uav-id on its companion computer: bids and reports "
        "over MQTT, the vehicle over MAVLink. The experiment flags must match the FC's.",
    )
    g = _common(a)
    g.add_argument("--uav-id", type=int, required=True, metavar="I", help="this UAV's id")
    g.add_argument(
        "--mavlink", required=True, metavar="URL", help="e.g. udpin:127.0.0.1:14540, tcp:H:P"
    )
    g.add_argument("--sysid", type=int, metavar="N", help="vehicle system id (default: first)")
    g.add_argument("--speedup", type=float, metavar="S", help="sim/wall, as the FC's (default 1)")
    g.add_argument("--state-dir", metavar="DIR", help="save/resume the policy here")
    g.add_argument("--cruise-alt", type=float, default=10.0, metavar="M")
    a.set_defaults(func=run_agent_command)
