"""``--web`` and ``--web-tiles``, shared by ``fleet run`` and ``fleet fc``."""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import sys
from collections.abc import AsyncIterator
from typing import Any

__all__ = ["add_web_arguments", "check_web_arguments", "web_view"]


def add_web_arguments(group: Any, what: str) -> None:
    """Add ``--web [HOST:PORT]`` and ``--web-tiles URL`` to ``group``."""
    group.add_argument(
        "--web",
        nargs="?",
        const="",
        metavar="HOST:PORT",
        help=f"serve a live map of {what} (default 127.0.0.1 and a free port, printed on stderr)",
    )
    group.add_argument(
        "--web-tiles",
        metavar="URL",
        help="XYZ tile URL template for the map, e.g. https://tile.example/{z}/{x}/{y}.png "
        "(default: a plain metric grid, nothing loaded from the internet)",
    )


def check_web_arguments(args: argparse.Namespace) -> None:
    """Refuse bad ``--web``/``--web-tiles`` before anything starts.

    Raises:
        ValueError: ``--web-tiles`` without ``--web``, aiohttp missing, a bad address or
            tile URL.
    """
    if args.web is None and args.web_tiles:
        raise ValueError("--web-tiles needs --web")
    if args.web is None:
        return
    if importlib.util.find_spec("aiohttp") is None:
        raise ValueError(
            "--web needs aiohttp, which is not installed (pip install 'ready-bid-go[web]')"
        )
    from fleet_controller.ui.web import parse_address, validate_tile_url

    parse_address(args.web)
    validate_tile_url(args.web_tiles)


@contextlib.asynccontextmanager
async def web_view(args: argparse.Namespace, command: str, title: str) -> AsyncIterator[Any]:
    """The live view of ``--web`` (its :class:`~fleet_controller.ui.web.LiveSource`, to
    ``attach`` the run to), or None without ``--web``; the page is told the run finished
    and the server stops on exit."""
    if args.web is None:
        yield None
        return
    from fleet_controller.ui.web import LiveSource, WebView, parse_address

    host, port = parse_address(args.web)
    source = LiveSource(title=title)
    view = await WebView(source, host=host, port=port, tiles=args.web_tiles).__aenter__()
    print(f"fleet {command}: web view at {view.url}", file=sys.stderr, flush=True)
    try:
        yield source
    finally:
        await source.close()
        await view.finish()
        await view.close()
