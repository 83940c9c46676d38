"""The ``fleet`` command.

Each sub-command lives next to the code it drives and registers itself through a
``register(subparsers)`` function that adds its parser and sets ``func=run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

__all__ = ["main"]

# (module, attribute) of every sub-command's ``register`` function, in --help order.
_COMMANDS: tuple[str, ...] = (
    "fleet_controller._cli_sim",
    "fleet_controller._cli_run",
    "fleet_controller._cli_split",
    "fleet_controller.sweep",
    "fleet_controller.report",
    "mav_sim.cli",
    "fleet_controller.inspect",
)


class _Parser(argparse.ArgumentParser):
    """argparse exits with 2 on bad input, which is what we want; keep messages on stderr."""


def build_parser() -> argparse.ArgumentParser:
    """The full ``fleet`` parser with every available sub-command."""
    parser = _Parser(prog="fleet", description="Ready, Bid, Go! fleet controller")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _COMMANDS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fleet`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # e.g. ``fleet sim | head``: the reader left, nothing to say
        sys.stderr.close()
        return 0
    except ValueError as exc:  # bad configuration values found after parsing
        print(f"fleet {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
