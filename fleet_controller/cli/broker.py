"""``fleet broker-config``: a mosquitto setup with one account per UAV and an ACL.

See :mod:`fleet_controller.transports.broker` for what the files hold and
``docs/deployment.md`` for the whole secure setup.
"""

from __future__ import annotations

import argparse
import json
import sys

from fleet_controller.cli.formatting import DefaultsFormatter
from fleet_controller.transports.broker import BrokerSetup, BrokerTls, write_broker_config
from fleet_controller.transports.mqtt import check_topic_prefix

__all__ = ["register"]

_LOOPBACK = ("127.0.0.1", "::1", "localhost")


def _roles(prefix: str, users: tuple[str, ...]) -> dict[str, str]:
    slug = prefix.replace("/", "-")
    roles = {}
    for user in users:
        role = user.removeprefix(f"{slug}-")
        if role == "fc":
            roles[user] = "fleet fc"
        elif role.startswith("agent-"):
            roles[user] = f"fleet agent --uav-id {role.removeprefix('agent-')}"
        elif role.startswith("orders"):
            roles[user] = "publishes orders, reads rejections"
        else:
            roles[user] = "reads everything, publishes nothing"
    return roles


def run_broker_config(args: argparse.Namespace) -> int:
    """Run ``fleet broker-config``."""
    check_topic_prefix(args.prefix, "--prefix")
    tls = None
    if args.tls_cert or args.tls_key or args.tls_ca or args.require_certificate:
        if not (args.tls_cert and args.tls_key):
            raise ValueError("a TLS listener needs --tls-cert and --tls-key")
        tls = BrokerTls(
            cert_file=args.tls_cert,
            key_file=args.tls_key,
            ca_file=args.tls_ca,
            require_certificate=args.require_certificate,
            host=args.tls_host,
            port=args.tls_port,
        )
    setup = BrokerSetup(
        uavs=args.uavs,
        prefix=args.prefix,
        submitters=tuple(args.submitter),
        host=None if args.no_plain else args.host,
        port=args.port,
        tls=tls,
        persistence_dir=args.persistence_dir,
    )
    files = write_broker_config(
        setup, args.out, broker_dir=args.broker_dir, renew=True if args.new_passwords else ()
    )
    if setup.host is not None and setup.host not in _LOOPBACK:
        print(
            f"fleet broker-config: warning: the plain listener on {setup.host} sends passwords "
            "in clear; keep it on 127.0.0.1 and give remote clients the TLS listener",
            file=sys.stderr,
        )
    roles = _roles(setup.prefix, setup.users)
    if args.json:
        print(
            json.dumps(
                {
                    "conf": str(files.conf),
                    "password_file": str(files.password_file),
                    "acl_file": str(files.acl_file),
                    "accounts": {
                        u: {
                            "password_file": str(p),
                            "role": roles[u],
                            "new": u in files.new_passwords,
                        }
                        for u, p in files.secrets.items()
                    },
                }
            )
        )
        return 0
    print(f"wrote {files.conf}, {files.password_file} and {files.acl_file}")
    print(f"accounts (password in {files.conf.parent / 'secrets'}/USER.password, mode 600):")
    width = max(len(u) for u in files.secrets)
    for user in files.secrets:
        kept = "" if user in files.new_passwords else "  (password kept)"
        print(f"  {user:<{width}}  {roles[user]}{kept}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``fleet broker-config``."""
    p = sub.add_parser(
        "broker-config",
        formatter_class=DefaultsFormatter,
        help="write a mosquitto config, password file and ACL with one account per UAV",
        description="Write a mosquitto 2.x setup for a split deployment: fleet.conf "
        "(listeners, no anonymous clients, client id = user name), passwd (PBKDF2-SHA512), "
        "acl (each UAV publishes only its own topics, only the FC tasks and awards) and "
        "secrets/USER.password (mode 600) for --mqtt-password-file. Running it again keeps "
        "the existing passwords.",
    )
    p.add_argument("--uavs", "--vehicles", dest="uavs", type=int, required=True, metavar="N")
    p.add_argument("--prefix", default="fleet", help="topic prefix (default fleet)")
    p.add_argument("--out", required=True, metavar="DIR", help="where to write the files")
    p.add_argument(
        "--submitter",
        action="append",
        default=[],
        metavar="NAME",
        help="an extra order-submitter account PREFIX-orders-NAME (repeatable)",
    )
    g = p.add_argument_group("listeners")
    g.add_argument("--host", default="127.0.0.1", help="plain MQTT address (default 127.0.0.1)")
    g.add_argument("--port", type=int, default=1883, help="plain MQTT port (default 1883)")
    g.add_argument("--no-plain", action="store_true", help="no plain-MQTT listener (TLS only)")
    g.add_argument("--tls-cert", metavar="PEM", help="broker certificate: adds a TLS listener")
    g.add_argument("--tls-key", metavar="PEM", help="its private key")
    g.add_argument("--tls-ca", metavar="PEM", help="CA trusted for client certificates")
    g.add_argument(
        "--require-certificate",
        action="store_true",
        help="TLS clients must present a certificate signed by --tls-ca",
    )
    g.add_argument("--tls-host", default="0.0.0.0", help="TLS address (default 0.0.0.0)")
    g.add_argument("--tls-port", type=int, default=8883, help="TLS port (default 8883)")
    g = p.add_argument_group("files")
    g.add_argument(
        "--broker-dir",
        metavar="DIR",
        help="where the broker will read passwd and acl (default: --out)",
    )
    g.add_argument(
        "--persistence-dir",
        metavar="DIR",
        help="add persistence true with this location (default: the main config's)",
    )
    g.add_argument("--new-passwords", action="store_true", help="replace every existing password")
    p.add_argument("--json", action="store_true", help="print the files and accounts as JSON")
    p.set_defaults(func=run_broker_config)
