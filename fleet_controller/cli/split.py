"""``fleet fc`` and ``fleet agent``: the split deployment over MQTT (one agent per UAV).

Broker credentials never come from the command line: the user is in the URL
(``mqtts://fleet-agent-3@broker/fleet``), the password in ``--mqtt-password-file`` or the
``FLEET_MQTT_PASSWORD`` environment variable; a URL with a password is refused (exit 2).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from collections.abc import Awaitable, Callable
from typing import Any

from fleet_controller.cli.formatting import DefaultsFormatter
from fleet_controller.cli.linkopts import (
    add_flight_rates_argument,
    add_signing_arguments,
    check_backend_tlog,
    home_arg,
    signing_from_args,
)
from fleet_controller.cli.run import print_result
from fleet_controller.cli.sim import add_config_arguments, config_from_args
from fleet_controller.cli.webopts import add_web_arguments, check_web_arguments, web_view
from fleet_controller.core.errors import BusError, ConfigError
from fleet_controller.runtime.live import LIVE_DEFAULT_XI
from fleet_controller.transports.broker import (
    agent_username,
    fc_username,
    monitor_username,
    orders_username,
)
from fleet_controller.transports.mqtt import (
    PASSWORD_ENV,
    MqttTls,
    MqttUrl,
    load_mqtt_password,
    parse_mqtt_url,
)

__all__ = ["register"]


def _positive(name: str, value: float | None) -> None:
    if value is not None and not value > 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")


def _check_account(url: MqttUrl, expected: str, what: str) -> None:
    """Refuse another role's account of ``fleet broker-config`` (the ACL would drop it all)."""
    if url.username is None or url.username == expected:
        return
    generated = {fc_username(url.prefix), orders_username(url.prefix)}
    generated.add(monitor_username(url.prefix))
    uav = url.username.removeprefix(f"{url.prefix.replace('/', '-')}-agent-")
    if url.username in generated or (uav != url.username and uav.isdigit()):
        raise ConfigError(
            f"MQTT user {url.username!r} is not the account of {what}: the broker's ACL "
            f"(fleet broker-config) lets only {expected!r} publish for it"
        )


def mqtt_options(args: argparse.Namespace) -> tuple[str | None, MqttTls | None]:
    """The broker password and TLS settings of the ``--mqtt*`` options.

    Raises:
        ConfigError: a bad URL, a URL with a password, an unreadable password file,
            TLS options with a plain ``mqtt://`` URL, or TLS files that do not load.
    """
    url = parse_mqtt_url(args.mqtt)
    password = load_mqtt_password(args.mqtt_password_file)
    if password is not None and url.username is None:
        source = args.mqtt_password_file or f"${PASSWORD_ENV}"
        raise ConfigError(
            f"a broker password is given ({source}) but no user: put it in the URL, "
            "mqtt[s]://USER@host[:port]/prefix"
        )
    tls_flags = [
        flag
        for flag, value in (
            ("--mqtt-ca-file", args.mqtt_ca_file),
            ("--mqtt-cert", args.mqtt_cert),
            ("--mqtt-key", args.mqtt_key),
            ("--mqtt-no-verify-hostname", args.mqtt_no_verify_hostname),
        )
        if value
    ]
    if not url.tls:
        if tls_flags:
            raise ConfigError(f"{', '.join(tls_flags)} need an mqtts:// URL, got mqtt://")
        return password, None
    tls = MqttTls(
        ca_file=args.mqtt_ca_file,
        cert_file=args.mqtt_cert,
        key_file=args.mqtt_key,
        verify_hostname=not args.mqtt_no_verify_hostname,
    )
    tls.context()  # files that do not load exit 2 before anything starts
    return password, tls


def _live(args: argparse.Namespace, **kw: Any) -> Any:
    """The run's LiveConfig; with ``--fcs``, the one of FC ``--fc-index``."""
    from fleet_controller.runtime.region import cell_live_config
    from fleet_controller.runtime.split import live_config

    _positive("--speedup", args.speedup)
    sim = config_from_args(args, **({"xi": LIVE_DEFAULT_XI} if args.xi is None else {}))
    if sim.fcs is None and args.fc_index is not None:
        raise ConfigError(f"--fc-index {args.fc_index} needs --fcs (several FCs)")
    if sim.fcs is not None and args.fc_index is None:
        raise ConfigError(f"--fcs {sim.n_fcs}: say which FC this is with --fc-index J")
    cfg = live_config(sim, hours=args.hours, **kw)
    if sim.fcs is None:
        return cfg
    return cell_live_config(cfg, args.fc_index, default_home=False)


def _fc_schedule(args: argparse.Namespace) -> Any:
    """FC ``--fc-index``'s routed orders up to ``--hours``, or None (the paper's draw)."""
    if args.fc_index is None:
        return None
    from fleet_controller.core.region import region_orders

    sim = config_from_args(args, **({"xi": LIVE_DEFAULT_XI} if args.xi is None else {}))
    return region_orders(sim.replace(weeks=args.hours / 168.0)).schedule(args.fc_index)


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


def _bus_failed(what: str, err: BusError) -> int:
    print(f"fleet {what}: error: {err}", file=sys.stderr)
    return 1


def run_fc_command(args: argparse.Namespace) -> int:
    """Run ``fleet fc``."""
    from fleet_controller.runtime.split import run_fc

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    password, tls = mqtt_options(args)
    url = parse_mqtt_url(args.mqtt)
    _check_account(url, fc_username(url.prefix), "the FC")
    cfg = _live(
        args,
        bid_window_s=args.bid_window,
        store_path=args.store,
        orders_file=args.orders_file,
        speedup=args.speedup,
        home=args.home,
    )
    check_web_arguments(args)

    async def main(stop: asyncio.Event) -> dict[str, Any]:
        title = f"fleet fc: {cfg.sim.uavs} UAVs, {cfg.sim.strategy}"
        async with web_view(args, "fc", title) as source:

            def started(run: Any) -> None:
                _ready("fc", run)
                if source is not None:
                    source.attach(run)

            return await run_fc(
                cfg,
                schedule=_fc_schedule(args),
                mqtt_url=args.mqtt,
                mqtt_password=password,
                mqtt_tls=tls,
                speedup=args.speedup,
                client_id=args.client_id,
                stop=stop,
                on_start=started,
            )

    try:
        metrics = _with_signals(main)
    except BusError as err:
        return _bus_failed("fc", err)
    return print_result(metrics, as_json=args.json)


def run_agent_command(args: argparse.Namespace) -> int:
    """Run ``fleet agent``."""
    from fleet_controller.runtime.split import run_agent

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    password, tls = mqtt_options(args)
    url = parse_mqtt_url(args.mqtt)
    if isinstance(args.uav_id, int) and args.uav_id >= 0:
        _check_account(url, agent_username(url.prefix, args.uav_id), f"UAV {args.uav_id}")
    key, state_path = signing_from_args(args, state_dir=args.state_dir)
    check_backend_tlog(args.vehicle_backend, args.tlog)
    cfg = _live(
        args,
        speedup=args.speedup or 1.0,
        state_dir=args.state_dir,
        cruise_alt_m=args.cruise_alt,
        tlog=args.tlog,
        signing_key=key,
        signing_state_path=state_path,
        vehicle_backend=args.vehicle_backend,
        flight_rates_hz=args.flight_rates,
    )
    try:
        result = _with_signals(
            lambda stop: run_agent(
                cfg,
                uav_id=args.uav_id,
                mavlink_url=args.mavlink,
                mqtt_url=args.mqtt,
                mqtt_password=password,
                mqtt_tls=tls,
                sysid=args.sysid,
                client_id=args.client_id,
                stop=stop,
                on_start=lambda run: _ready(f"agent {args.uav_id}", run),
            )
        )
    except BusError as err:
        return _bus_failed(f"agent {args.uav_id}", err)
    print(json.dumps(result), flush=True)
    return 1 if result["airborne_at_end"] else 0


def _fc_index(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--fc-index",
        type=int,
        metavar="J",
        help="with --fcs: which FC this is (0..N-1; its position, fleet and orders); give "
        "each FC its own --mqtt prefix",
    )


def _common(p: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    add_config_arguments(p, horizon=False)
    p.set_defaults(xi=None)
    _fc_index(p)
    g = p.add_argument_group("deployment")
    g.add_argument(
        "--mqtt",
        required=True,
        metavar="URL",
        help="mqtt[s]://[user@]host[:port][/prefix]; mqtts:// is MQTT over TLS (never put "
        "the password here)",
    )
    g.add_argument(
        "--mqtt-password-file",
        metavar="FILE",
        help=f"the broker password (file mode 600); default: ${PASSWORD_ENV}",
    )
    g.add_argument("--mqtt-ca-file", metavar="PEM", help="CA of the broker (default: system's)")
    g.add_argument("--mqtt-cert", metavar="PEM", help="client certificate (mqtts://)")
    g.add_argument("--mqtt-key", metavar="PEM", help="its key (default: in --mqtt-cert)")
    g.add_argument(
        "--mqtt-no-verify-hostname",
        action="store_true",
        help="do not check the broker certificate's host name (the chain still is)",
    )
    g.add_argument("--uavs", "--vehicles", dest="uavs", type=int, metavar="N", help="fleet size")
    g.add_argument("--hours", type=float, default=24.0, help="sim hours of the run (default 24)")
    g.add_argument("--client-id", metavar="ID", help="MQTT client id (default: from the prefix)")
    return g


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``fleet fc`` and ``fleet agent``."""
    p = sub.add_parser(
        "fc",
        formatter_class=DefaultsFormatter,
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
    g.add_argument(
        "--home",
        type=home_arg,
        metavar="LAT,LON[,ALT]",
        help="where the FC is: orders may then give their customer as lat_deg/lon_deg",
    )
    g.add_argument("--json", action="store_true", help="print one JSON object (as fleet run)")
    add_web_arguments(p.add_argument_group("seeing it (docs/web.md)"), "the FC's fleet")
    p.set_defaults(func=run_fc_command)

    a = sub.add_parser(
        "agent",
        formatter_class=DefaultsFormatter,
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
    g.add_argument(
        "--cruise-alt", type=float, default=10.0, metavar="M", help="flight altitude above home (m)"
    )
    g.add_argument(
        "--tlog", metavar="FILE", help="record this agent's MAVLink traffic, both directions"
    )
    add_flight_rates_argument(g)
    add_signing_arguments(g)
    g.add_argument(
        "--vehicle-backend",
        choices=["mavlink", "mavsdk"],
        default="mavlink",
        help="Vehicle implementation: pymavlink codec (default) or MAVSDK 4.x (no signing)",
    )
    a.set_defaults(func=run_agent_command)
