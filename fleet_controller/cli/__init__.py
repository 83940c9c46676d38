"""The ``fleet`` command.

Each sub-command lives in its own module here and registers itself through a
``register(subparsers)`` function that adds its parser and sets ``func=run(args) -> int``.
Only the module of the command being run is imported (``fleet sim`` never imports
matplotlib, MQTT or MAVLink code); ``fleet --help`` imports none of them.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

from fleet_controller.core.errors import BusError, LinkError

__all__ = ["build_parser", "main"]

# Every sub-command: (name, module, one-line help, the extra its dependencies come from),
# in --help order. A module may register several commands (fc and agent).
_COMMANDS: tuple[tuple[str, str, str, str], ...] = (
    ("sim", "fleet_controller.cli.sim", "run one trial in the fast event-driven simulator", ""),
    (
        "run",
        "fleet_controller.cli.run",
        "run the FC and the bidding agents against MAVLink vehicles (emulated by default)",
        "",
    ),
    (
        "fc",
        "fleet_controller.cli.split",
        "run the fulfilment centre alone, talking to its agents over MQTT",
        "",
    ),
    (
        "agent",
        "fleet_controller.cli.split",
        "run one UAV's bidding agent over MQTT, flying its vehicle over MAVLink",
        "",
    ),
    (
        "broker-config",
        "fleet_controller.cli.broker",
        "write a mosquitto config, password file and ACL with one account per UAV",
        "",
    ),
    (
        "sweep",
        "fleet_controller.cli.sweep",
        "run a grid of trials (process pool or Dask), resumable, to Parquet",
        "sweep",
    ),
    (
        "report",
        "fleet_controller.cli.report",
        "the paper's figures (PNG, SVG) and summary.md from sweep records",
        "sweep",
    ),
    (
        "replay",
        "fleet_controller.cli.replay",
        "show a finished run on the web view's map (its .tlog and/or record)",
        "web",
    ),
    (
        "emulate",
        "fleet_controller.cli.emulate",
        "run emulated MAVLink multicopters (PX4/ArduPilot SITL style) until Ctrl-C",
        "",
    ),
    (
        "inspect",
        "fleet_controller.cli.inspect",
        "MAVLink traffic inspector (live URL or .tlog)",
        "",
    ),
    (
        "sitl",
        "fleet_controller.cli.sitl",
        "start ArduPilot or PX4 SITL copters with a ground charger, until Ctrl-C",
        "",
    ),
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


def _selected(argv: Sequence[str]) -> str | None:
    """The sub-command named on the command line (the first word that is not an option)."""
    for word in argv:
        if not word.startswith("-"):
            return word
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``fleet`` parser, with the full options of the command ``argv`` selects.

    The other commands get a placeholder that only carries their help line, so their
    modules are not imported. ``argv`` None: every command fully (for docs and tests).
    """
    chosen = None if argv is None else _selected(argv)
    chosen_module = next((m for n, m, _, _ in _COMMANDS if n == chosen), None)
    parser = _Parser(prog="fleet", description="Ready, Bid, Go! fleet controller")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    done: set[str] = set()
    for name, module_name, help_text, extra in _COMMANDS:
        if name in done:
            continue
        if argv is not None and module_name != chosen_module:
            sub.add_parser(name, help=help_text, add_help=False)
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                raise
            p = sub.add_parser(name, help=f"(needs {exc.name}: not installed)")
            p.set_defaults(func=_missing(name, exc.name or "?", extra))
            continue
        before = set(sub.choices)
        module.register(sub)
        done |= set(sub.choices) - before
    return parser


#: Exit status of a run that failed at run time on I/O: a vehicle, broker or file it could
#: not reach, read or write (one line on stderr; the traceback with ``--debug``)
EXIT_IO = 4


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fleet`` console script; returns the exit status.

    0 done, 2 bad configuration, :data:`EXIT_IO` a run-time I/O failure (a link, a broker,
    a file), 130 interrupted; ``fleet run`` adds its own (``fleet run --help``). ``--debug``
    (anywhere on the line) shows debug logs and the traceback of any error.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [a for a in argv if a != "--debug"]
    if debug:
        import logging

        logging.basicConfig(level=logging.DEBUG, format="%(levelname)s %(name)s: %(message)s")
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # e.g. ``fleet sim | head``: the reader left, nothing to say
        sys.stderr.close()
        return 0
    except ValueError as exc:  # bad configuration values found after parsing
        if debug:
            raise
        print(f"fleet {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except _IO_ERRORS as exc:  # what the world did at run time
        if debug:
            raise
        _say_io(args.command, exc)
        return EXIT_IO
    except BaseExceptionGroup as group:  # from a TaskGroup: I/O errors only, the first said
        io, rest = group.split(_IO_ERRORS)
        if debug or io is None or rest is not None:
            raise
        _say_io(args.command, _leaves(io)[0])
        return EXIT_IO


_IO_ERRORS = (OSError, LinkError, BusError, TimeoutError)


def _say_io(command: str, exc: BaseException) -> None:
    what = str(exc) or type(exc).__name__
    print(f"fleet {command}: error: {what} (--debug shows the traceback)", file=sys.stderr)


def _leaves(group: BaseExceptionGroup) -> list[BaseException]:
    out: list[BaseException] = []
    for e in group.exceptions:
        out.extend(_leaves(e) if isinstance(e, BaseExceptionGroup) else [e])
    return out
