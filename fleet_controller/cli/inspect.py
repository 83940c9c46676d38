"""``fleet inspect``: the MAVLink traffic inspector on a live URL, a serial port or a .tlog."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Iterator
from typing import Any

from fleet_controller.cli.formatting import DefaultsFormatter
from fleet_controller.transports.mavlink.inspector import (
    TLOG_STAMP_BYTES,
    NotMavlinkError,
    TrafficStats,
    check_mavlink,
    describe,
    is_tlog,
    iter_messages,
    parse_serial,
)

_EPILOG = """\
sources:
  udpin:127.0.0.1:14550          listen for UDP (SITL sends to 14540+i, 14550)
  tcp:127.0.0.1:5760             ArduPilot SITL's TCP port
  serial:/dev/ttyUSB0:57600      a telemetry radio or USB autopilot (pyserial: the serial extra)
  day.tlog                       a telemetry log (fleet run --tlog, QGroundControl, MAVProxy)

Rates: arrivals less than 1 ms apart count once; the whole-span rate needs >= 1 s of a type,
peak_rate_hz (--json, tlog) is the highest rate over any 5 s window of log time.
exit status: 0, or 2 for bad input (including a source that is not MAVLink).
"""


def register(subparsers: Any) -> None:
    """Add the ``inspect`` sub-command to the ``fleet`` parser."""
    p = subparsers.add_parser(
        "inspect",
        help="MAVLink traffic inspector (live URL or .tlog)",
        description="Message rates and latest values per system id and message type, enum "
        "values by name (MAV_CMD_..., MAV_RESULT_..., modes per autopilot).",
        epilog=_EPILOG,
        formatter_class=DefaultsFormatter,
    )
    p.add_argument(
        "source",
        metavar="SOURCE",
        help="MAVLink URL (udpin:127.0.0.1:14550), serial:DEVICE[:BAUD] or a .tlog",
    )
    p.add_argument("--sysid", type=int, action="append", default=[], help="only this system id")
    p.add_argument("--type", action="append", default=[], help="only this message type")
    p.add_argument("--json", action="store_true", help="print one JSON summary and exit")
    p.add_argument("--dump", action="store_true", help="print every decoded message")
    p.add_argument(
        "--duration", type=float, default=None, metavar="SECONDS", help="stop a live view after"
    )
    p.add_argument("--baud", type=int, default=57600, help="serial ports given without a baud rate")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``fleet inspect``."""
    source: str = args.source
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration must be > 0, got {args.duration!r}")
    if args.baud <= 0:
        raise ValueError(f"--baud must be > 0, got {args.baud!r}")
    for sysid in args.sysid:
        if not 0 <= sysid <= 255:
            raise ValueError(f"--sysid must be in [0, 255], got {sysid!r}")
    serial = parse_serial(source, args.baud)
    tlog = serial is None and is_tlog(source)
    if tlog and not os.path.isfile(source):
        raise ValueError(f"SOURCE {source!r}: no such tlog file")
    if serial is not None and not os.path.exists(serial[0]):
        raise ValueError(f"SOURCE {source!r}: no such serial device {serial[0]!r}")
    if not tlog and serial is None and ":" not in source:
        raise ValueError(f"SOURCE {source!r} is neither a .tlog file nor a MAVLink URL")
    if args.json and not tlog and args.duration is None:
        raise ValueError("--json on a live SOURCE needs --duration SECONDS")
    stats = TrafficStats(
        sysids=args.sysid, types=args.type, framing_bytes=TLOG_STAMP_BYTES if tlog else 0
    )
    messages = iter_messages(source, duration_s=args.duration, baud=args.baud)
    try:
        if args.json or args.dump:
            for msg, t in messages:
                if msg is not None and stats.add(msg, t) and args.dump:
                    print(f"{t:.6f} {msg.get_srcSystem()}/{msg.get_srcComponent()} {describe(msg)}")
            check_mavlink(stats, source)
            if args.json:
                print(json.dumps(stats.summary(source)))
            _warn(stats)
            return 0
        _live(stats, source, messages, tlog)
    except NotMavlinkError as exc:
        text = str(exc)
        msg = text if text.startswith("SOURCE") else f"SOURCE {source!r}: {text}"
        raise ValueError(msg) from None
    except KeyboardInterrupt:
        pass
    check_mavlink(stats, source)
    _warn(stats)
    return 0


def _warn(stats: TrafficStats) -> None:
    for text in stats.warnings():
        print(f"fleet inspect: warning: {text}", file=sys.stderr)


def _live(stats: TrafficStats, source: str, messages: Iterator[Any], tlog: bool) -> None:
    from rich.console import Console
    from rich.live import Live

    console = Console()
    if tlog:
        for msg, t in messages:
            if msg is not None:
                stats.add(msg, t)
        check_mavlink(stats, source)
        console.print(_table(stats, source, stats.last_s, live=False))
        return
    last_draw = 0.0
    with Live(_table(stats, source, time.time(), True), console=console, auto_refresh=False) as lv:
        for msg, t in messages:
            if msg is not None:
                stats.add(msg, t)
            if t - last_draw >= 0.5:
                lv.update(_table(stats, source, t, live=True), refresh=True)
                last_draw = t
    sys.stdout.flush()


def _latest_text(st: Any) -> str:
    named = st.named
    parts = []
    for k, v in st.latest.items():
        parts.append(f"{k}={named[k]}" if k in named else f"{k}={v}")
    if "mode" in named and "mode" not in st.latest:
        parts.insert(0, f"mode={named['mode']}")
    return ", ".join(parts[:8])


def _table(stats: TrafficStats, source: str, now_s: float, live: bool) -> Any:
    from rich.table import Table

    bad = f", {stats.bad} bad frames" if stats.bad else ""
    dup = "".join(
        f"\nTWO VEHICLES USE SYSID {k}: {why}" for k, why in stats.duplicate_sysids.items()
    )
    table = Table(title=f"MAVLink inspector: {source} ({stats.total} messages{bad}){dup}")
    for col in ("sysid", "type", "count", "Hz", "latest"):
        table.add_column(col, justify="right" if col in ("sysid", "count", "Hz") else "left")
    for key, st in sorted(stats.by_key.items()):
        rate = stats.recent_rate_hz(key, now_s) if live else stats.rate_hz(key)
        shown = "-" if rate is None else f"{rate:.2f}"
        table.add_row(str(key[0]), key[1], str(st.count), shown, _latest_text(st)[:120])
    return table
