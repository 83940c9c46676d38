"""Command-line options shared by the commands that talk MAVLink: signing keys from files."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import Any

__all__ = [
    "SIGNING_KEY_FILE_HELP",
    "add_signing_arguments",
    "check_backend_tlog",
    "home_arg",
    "pair_arg",
    "signing_from_args",
]


def home_arg(text: str) -> tuple[float, ...]:
    """``--home LAT,LON[,ALT_AMSL]`` (argparse type): in range, or a usage error naming it."""
    try:
        parts = tuple(float(x) for x in text.split(","))
    except ValueError:
        parts = ()
    if (
        len(parts) not in (2, 3)
        or not all(math.isfinite(x) for x in parts)
        or not (-90.0 <= parts[0] <= 90.0 and -180.0 <= parts[1] <= 180.0)
    ):
        raise argparse.ArgumentTypeError(
            f"--home must be LAT,LON[,ALT_AMSL] (degrees, metres), got {text!r}"
        )
    return parts


def pair_arg(option: str, form: str = "LOW,HIGH") -> Callable[[str], tuple[float, float]]:
    """An argparse type for ``option LOW,HIGH`` (or another ``form`` of two numbers): two
    numbers, or a usage error naming the option."""

    def parse(text: str) -> tuple[float, float]:
        try:
            low, high = (float(x) for x in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{option} must be {form}, got {text!r}") from None
        return low, high

    return parse


def add_flight_rates_argument(group: Any) -> None:
    """``--flight-rates BATT,POS``, for ``fleet run`` and ``fleet agent``."""
    from fleet_controller.core.vehicle import FLIGHT_RATES_HZ

    battery, position = FLIGHT_RATES_HZ
    group.add_argument(
        "--flight-rates",
        type=pair_arg("--flight-rates", "BATT,POS"),
        metavar="BATT,POS",
        help="telemetry asked of a flying vehicle, Hz wall clock (battery; position and "
        f"status); lower them for large fleets (default {battery:g},{position:g})",
    )


def check_backend_tlog(backend: str, tlog: str | None) -> None:
    """The MAVSDK backend records no controller-side tlog: say so instead of ignoring it."""
    if backend == "mavsdk" and tlog:
        from fleet_controller.core.errors import ConfigError

        raise ConfigError(
            "--tlog records the controller's MAVLink traffic only with --vehicle-backend "
            "mavlink (the MAVSDK backend does not expose its frames)"
        )


SIGNING_KEY_FILE_HELP = (
    "MAVLink 2 signing key file: 32 raw bytes, 64 hex digits, or a passphrase (its SHA-256 "
    "is the key); never on the command line"
)


def add_signing_arguments(g: Any) -> None:
    """``--signing-key-file PATH`` (and the refused ``--signing-key``) on a parser group."""
    g.add_argument("--signing-key-file", metavar="PATH", help=SIGNING_KEY_FILE_HELP)
    g.add_argument("--signing-key", dest="signing_key_argv", help=argparse.SUPPRESS)


def signing_from_args(
    args: argparse.Namespace, *, state_dir: str | None = None
) -> tuple[bytes | None, str | None]:
    """``(key, timestamp state path)`` from ``--signing-key-file`` (ConfigError if bad)."""
    from fleet_controller.core.errors import ConfigError
    from fleet_controller.transports.mavlink.signing import load_signing_key, signing_state_path

    if getattr(args, "signing_key_argv", None) is not None:
        raise ConfigError(
            "--signing-key is not accepted: a key in argv is visible to every user (ps); "
            "write it to a file (chmod 600) and pass --signing-key-file PATH"
        )
    path = getattr(args, "signing_key_file", None)
    if not path:
        return None, None
    return load_signing_key(path), signing_state_path(path, state_dir)
