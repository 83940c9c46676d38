"""The ``fleet`` command.

Each sub-command lives next to the code it drives and registers itself through a
``register(subparsers)`` function that adds its parser and sets ``func=run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

__all__ = ["main"]

# Every sub-command module (with the commands it adds and the extra it may need), in
# --help order.
_COMMANDS: tuple[tuple[str, tuple[str, ...], str], ...] = (
    ("fleet_controller._cli_sim", ("sim",), ""),
    ("fleet_controller._cli_run", ("run",), ""),
    ("fleet_controller._cli_split", ("fc", "agent"), ""),
    ("fleet_controller.sweep", ("sweep",), "sweep"),
    ("fleet_controller.report", ("report",), "sweep"),
    ("mav_sim.cli", ("emulate",), ""),
    ("fleet_controller.inspect", ("inspect",), ""),
)


class _Parser(argparse.ArgumentParser):
    """argparse exits with 2 on bad input, which is what we want; keep messages on stderr."""


def _missing(name: str, dependency: str, extra: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        hint = f"pip install 'ready-bid-go[{extra}]'" if extra else f"pip install {dependency}"
        print(
            f"fleet {name}: needs {dependency!r}, which is not installed ({hint})", file=sys.stderr
        )
        return 2

    return run


def build_parser() -> argparse.ArgumentParser:
    """The full ``fleet`` parser; a command whose optional dependency is missing says so."""
    parser = _Parser(prog="fleet", description="Ready, Bid, Go! fleet controller")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module_name, names, extra in _COMMANDS:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue
            for name in names:
                p = sub.add_parser(name, help=f"(needs {exc.name}: not installed)")
                p.set_defaults(func=_missing(name, exc.name or "?", extra))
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
