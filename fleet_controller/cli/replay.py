"""``fleet replay``: a finished run on the web view's map (from its .tlog and/or record)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import signal
import sys
import time
from pathlib import Path

from fleet_controller.cli.formatting import DefaultsFormatter
from fleet_controller.experiments.run_report import load_run_record
from fleet_controller.ui.web import (  # aiohttp: without it, fleet replay names the extra
    ReplaySource,
    WebView,
    parse_address,
    read_tlog,
    validate_tile_url,
)

__all__ = ["register", "run"]


def _speed(text: str) -> float:
    if text.strip().lower() in ("max", "end", "inf"):
        return math.inf
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'max', got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be a number > 0 (or 'max'), got {text!r}")
    return v


def _is_tlog(path: Path) -> bool:
    if path.suffix.lower() in (".tlog", ".raw"):
        return True
    if path.suffix.lower() in (".json", ".jsonl"):
        return False
    try:
        with path.open("rb") as f:
            head = f.read(64).lstrip()
    except OSError:
        return False
    return not head.startswith(b"{")


async def _serve(args: argparse.Namespace, source: object) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    host, port = parse_address(args.web)
    async with WebView(source, host=host, port=port, tiles=args.web_tiles) as view:
        print(f"fleet replay: web view at {view.url}", file=sys.stderr, flush=True)
        while not stop.is_set() and not getattr(source, "finished", False):
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), 0.25)
        if getattr(source, "finished", False):
            await view.finish()
            if args.exit_at_end:
                return
            print("fleet replay: at the end (Ctrl-C to stop serving)", file=sys.stderr, flush=True)
            await stop.wait()


def run(args: argparse.Namespace) -> int:
    """Run ``fleet replay``."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    parse_address(args.web)
    validate_tile_url(args.web_tiles)
    tlog = record = None
    for name in args.sources:
        path = Path(name)
        if not path.is_file():
            raise ValueError(f"SOURCE {name!r}: no such file")
        if _is_tlog(path):
            if tlog is not None:
                raise ValueError(f"SOURCE {name!r}: give one .tlog (got {tlog.path!r} too)")
            t0 = time.monotonic()
            tlog = read_tlog(path)
            print(
                f"fleet replay: {name}: {tlog.messages} messages from {len(tlog.vehicles)} "
                f"vehicles, {tlog.last_s - tlog.first_s:.0f} s of log "
                f"(read in {time.monotonic() - t0:.1f} s)",
                file=sys.stderr,
                flush=True,
            )
        else:
            if record is not None:
                raise ValueError(f"SOURCE {name!r}: give one record (got {record.path} too)")
            record = load_run_record(path)
    source = ReplaySource(tlog=tlog, record=record, speed=args.speed)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(_serve(args, source))
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``fleet replay``."""
    p = sub.add_parser(
        "replay",
        help="show a finished run on the web view's map (its .tlog and/or record)",
        description="Play a finished run on the same page as fleet run --web: the tracks, "
        "modes and battery of every vehicle from its .tlog (fleet run --tlog), the counters, "
        "states and customers from its record (fleet run --record FILE.jsonl) or its final "
        "counters from fleet run --json. Give either or both.",
        formatter_class=DefaultsFormatter,
    )
    p.add_argument(
        "sources", nargs="+", metavar="RUN.tlog|RUN.jsonl|RUN.json", help="what to replay"
    )
    p.add_argument(
        "--web",
        default="127.0.0.1:0",
        metavar="HOST:PORT",
        help="where to serve the page (port 0: a free one, printed on stderr)",
    )
    p.add_argument(
        "--speed",
        type=_speed,
        default=10.0,
        metavar="X",
        help="playback speed relative to the recording's wall time; 'max': the end at once",
    )
    p.add_argument("--web-tiles", metavar="URL", help="XYZ tile URL template (as fleet run)")
    p.add_argument(
        "--exit-at-end", action="store_true", help="stop serving when the replay has finished"
    )
    p.set_defaults(func=run)
