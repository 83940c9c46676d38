"""The broker side of a split deployment: one account per UAV, an ACL, a mosquitto config.

:func:`write_broker_config` (``fleet broker-config``) writes, for one topic prefix and a
fleet of N UAVs, the files a mosquitto 2.x broker needs so that every UAV speaks only for
itself:

- ``fleet.conf``: listeners (plain MQTT on the loopback interface, optionally MQTT over
  TLS), ``allow_anonymous false``, ``password_file``, ``acl_file`` and, on every listener,
  ``use_username_as_clientid true``;
- ``passwd``: the accounts with PBKDF2-SHA512 hashes in mosquitto's ``$7$`` format (what
  ``mosquitto_passwd`` writes; :func:`mosquitto_password_hash`);
- ``acl``: what each account may publish and read (:func:`acl_rules`);
- ``secrets/<user>.password``: each account's random password, mode 0600, for
  ``--mqtt-password-file`` (kept when the command runs again, so adding UAVs does not
  change the others' passwords).

The accounts, for prefix ``P`` (``/`` in the prefix becomes ``-`` in a name). The user
name is the client id the ``fleet`` commands use by default, and the listeners replace
whatever client id a client sends with its user name, so nobody can take over another
account's (persistent) session, the FC's included:

=====================  =====================================  ==========================
user                   publishes                              reads
=====================  =====================================  ==========================
``P-fc``               ``P/fc/task``, ``P/fc/award``,         ``P/uav/+/bid|report|status``,
                       ``P/orders/rejected``                  ``P/orders/submit``, ``P/fc/task``
``P-agent-I``          ``P/uav/I/bid|report|status``          ``P/fc/task``, ``P/fc/award``
``P-orders[-NAME]``    ``P/orders/submit``                    ``P/orders/rejected``
``P-monitor``          nothing                                ``P/#``
=====================  =====================================  ==========================

mosquitto's ``%u``/``%c`` ACL patterns substitute a whole topic level with the user name
or client id; the UAV's level is its number (``P/uav/3/bid``), not a user name, so the
ACL has explicit lines per account instead. The FC also checks that a message's UAV id is
the one in its topic (see :mod:`fleet_controller.transports.mqtt`), so with this ACL a
UAV's account can only ever speak for that UAV.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import posixpath
import re
import secrets
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from fleet_controller.core.errors import ConfigError
from fleet_controller.core.messages import (
    Award,
    Bid,
    DeliveryReport,
    OrderRejected,
    OrderRequest,
    TaskAnnouncement,
    UavStatus,
)
from fleet_controller.transports.bus import topic_filter
from fleet_controller.transports.mqtt import check_topic_prefix, load_mqtt_password

__all__ = [
    "AclRule",
    "BrokerFiles",
    "BrokerSetup",
    "BrokerTls",
    "acl_rules",
    "acl_text",
    "agent_username",
    "fc_username",
    "monitor_username",
    "mosquitto_conf_text",
    "mosquitto_password_hash",
    "orders_username",
    "verify_mosquitto_password",
    "write_broker_config",
]

#: mosquitto_passwd's default; the generated passwords are random (192 bits), so the
#: iteration count is not what protects them.
PBKDF2_ITERATIONS = 101
_SALT_BYTES = 12
_HASH_BYTES = 64
_PREFIX_RE = re.compile(r"[A-Za-z0-9._-]+(/[A-Za-z0-9._-]+)*")
_NAME_RE = re.compile(r"[A-Za-z0-9._-]+")


# -- account names ------------------------------------------------------------------------


def _slug(prefix: str) -> str:
    return prefix.replace("/", "-")


def fc_username(prefix: str) -> str:
    """The FC's account (and client id) for a topic prefix: ``{prefix}-fc``."""
    return f"{_slug(prefix)}-fc"


def agent_username(prefix: str, uav_id: int) -> str:
    """UAV ``uav_id``'s agent account (and client id): ``{prefix}-agent-{uav_id}``."""
    return f"{_slug(prefix)}-agent-{uav_id}"


def orders_username(prefix: str, submitter: str | None = None) -> str:
    """An account of order submitters: ``{prefix}-orders``, or ``{prefix}-orders-{submitter}``.

    Each connection needs an account of its own (the listeners make the client id the
    user name, so a second connection with the same user replaces the first): give each
    order source (a web shop, an operator's tool) its own submitter name.
    """
    return f"{_slug(prefix)}-orders" + ("" if submitter is None else f"-{submitter}")


def monitor_username(prefix: str) -> str:
    """A read-only account that sees every message of the fleet: ``{prefix}-monitor``."""
    return f"{_slug(prefix)}-monitor"


# -- the ACL ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AclRule:
    """One ``topic read|write TOPIC`` line of a mosquitto ACL, with why it is there."""

    access: str  #: ``"read"`` or ``"write"``
    topic: str
    why: str


def _one_uav(kind: type, prefix: str, uav_id: int) -> str:
    """The topic of UAV ``uav_id``'s messages of ``kind`` (the ``+`` level filled in)."""
    levels = topic_filter(kind, prefix).split("/")
    assert levels.count("+") == 1, levels
    return "/".join(str(uav_id) if level == "+" else level for level in levels)


def _check_setup_prefix(prefix: str) -> str:
    check_topic_prefix(prefix, "broker config")
    if not _PREFIX_RE.fullmatch(prefix):
        raise ConfigError(
            f"broker config: topic prefix {prefix!r} may only hold letters, digits, '.', '_', "
            "'-' and '/' (it becomes part of user names and ACL lines)"
        )
    return prefix


def _check_uavs(uavs: int) -> int:
    if isinstance(uavs, bool) or not isinstance(uavs, int) or uavs < 1:
        raise ConfigError(
            f"broker config: the number of UAVs must be an integer >= 1, got {uavs!r}"
        )
    return uavs


def _check_submitters(submitters: Sequence[str]) -> tuple[str, ...]:
    names = tuple(submitters)
    for name in names:
        if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
            raise ConfigError(
                f"broker config: submitter name {name!r} may only hold letters, digits, '.', "
                "'_' and '-'"
            )
    if len(set(names)) != len(names):
        raise ConfigError(f"broker config: submitter names repeat: {list(names)}")
    return names


def acl_rules(prefix: str, uavs: int, submitters: Sequence[str] = ()) -> dict[str, list[AclRule]]:
    """Every account's ACL lines: ``{user: [rule, ...]}``.

    The FC first, then the order submitters (``P-orders`` and one per name in
    ``submitters``), the monitor and the agents in UAV order. Anything not listed is
    denied.
    """
    _check_setup_prefix(prefix)
    _check_uavs(uavs)
    orders = [
        AclRule("write", topic_filter(OrderRequest, prefix), "orders"),
        AclRule("read", topic_filter(OrderRejected, prefix), "why an order was refused"),
    ]
    per_uav = ((Bid, "bids"), (DeliveryReport, "delivery reports"), (UavStatus, "status"))
    rules: dict[str, list[AclRule]] = {
        fc_username(prefix): [
            *(AclRule("read", topic_filter(k, prefix), f"every UAV's {w}") for k, w in per_uav),
            AclRule("read", topic_filter(OrderRequest, prefix), "submitted orders"),
            AclRule("write", topic_filter(TaskAnnouncement, prefix), "task announcements"),
            AclRule(
                "read",
                topic_filter(TaskAnnouncement, prefix),
                "task announcements: its own, and another FC's on this prefix (noticed)",
            ),
            AclRule("write", topic_filter(Award, prefix), "awards"),
            AclRule("write", topic_filter(OrderRejected, prefix), "answers to invalid orders"),
        ],
        orders_username(prefix): orders,
    }
    for name in _check_submitters(submitters):
        rules[orders_username(prefix, name)] = list(orders)
    rules[monitor_username(prefix)] = [AclRule("read", f"{prefix}/#", "everything")]
    for i in range(uavs):
        rules[agent_username(prefix, i)] = [
            *(AclRule("write", _one_uav(k, prefix, i), f"UAV {i}'s {w} only") for k, w in per_uav),
            AclRule("read", topic_filter(TaskAnnouncement, prefix), "task announcements"),
            AclRule("read", topic_filter(Award, prefix), "awards (it acts on its own only)"),
        ]
    return rules


def acl_text(prefix: str, uavs: int, submitters: Sequence[str] = ()) -> str:
    """The mosquitto ``acl_file`` of :func:`acl_rules`, commented."""
    lines = [
        f"# mosquitto ACL of the fleet with topic prefix {prefix!r} ({uavs} UAVs),",
        "# written by `fleet broker-config`. Anything not granted here is denied; there are",
        "# no lines before the first `user`, so an anonymous client may do nothing.",
    ]
    for user, rules in acl_rules(prefix, uavs, submitters).items():
        lines += ["", f"user {user}"]
        for r in rules:  # mosquitto takes no comment after a rule: each goes above its rule
            lines += [f"# {r.access}: {r.why}", f"topic {r.access} {r.topic}"]
    return "\n".join(lines) + "\n"


# -- password hashes ----------------------------------------------------------------------


def mosquitto_password_hash(
    password: str, *, salt: bytes | None = None, iterations: int = PBKDF2_ITERATIONS
) -> str:
    """``$7$ITERATIONS$SALT$HASH``: PBKDF2-HMAC-SHA512 as mosquitto 2.x verifies it.

    Salt (12 random bytes unless given) and the 64-byte hash are base64 encoded, as
    ``mosquitto_passwd`` writes them.
    """
    if not isinstance(password, str) or not password:
        raise ConfigError("a broker password must be a non-empty string")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ConfigError(f"PBKDF2 iterations must be an integer >= 1, got {iterations!r}")
    salt = secrets.token_bytes(_SALT_BYTES) if salt is None else salt
    digest = hashlib.pbkdf2_hmac("sha512", password.encode("utf-8"), salt, iterations, _HASH_BYTES)
    b64 = base64.b64encode
    return f"$7${iterations}${b64(salt).decode()}${b64(digest).decode()}"


def verify_mosquitto_password(password: str, encoded: str) -> bool:
    """Whether ``password`` matches a ``$7$`` hash (of a password file line's second field).

    Raises:
        ConfigError: ``encoded`` is not a ``$7$`` hash.
    """
    parts = encoded.split("$")
    try:
        if len(parts) != 5 or parts[0] or parts[1] != "7":
            raise ValueError("not $7$ITERATIONS$SALT$HASH")
        iterations = int(parts[2])
        salt = base64.b64decode(parts[3], validate=True)
        expected = base64.b64decode(parts[4], validate=True)
    except ValueError as exc:
        raise ConfigError(f"not a mosquitto $7$ password hash: {exc}") from None
    got = hashlib.pbkdf2_hmac("sha512", password.encode("utf-8"), salt, iterations, len(expected))
    return hmac.compare_digest(got, expected)


# -- mosquitto.conf -----------------------------------------------------------------------


def _check_port(name: str, port: int) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
        raise ConfigError(f"broker config: {name} must be in 1..65535, got {port!r}")
    return port


def _check_host(name: str, host: str) -> str:
    if not isinstance(host, str) or not host or any(c.isspace() for c in host):
        raise ConfigError(f"broker config: {name} must be a host name or address, got {host!r}")
    return host


def _check_path(name: str, path: str | None) -> str | None:
    if path is not None and (not path or "\n" in path or "\r" in path):
        raise ConfigError(f"broker config: {name} is not a usable path: {path!r}")
    return path


@dataclass(frozen=True, slots=True, kw_only=True)
class BrokerTls:
    """An MQTT-over-TLS listener.

    Attributes:
        cert_file: The broker's PEM certificate (its names must include the host name or
            address clients connect to, as they verify it).
        key_file: Its PEM private key (readable by the broker's user).
        ca_file: PEM CA certificates trusted for *client* certificates (needed with
            ``require_certificate``).
        require_certificate: Refuse clients without a certificate signed by ``ca_file``
            (they still log in with user name and password).
        host: The address the listener binds.
        port: Its port.
    """

    cert_file: str
    key_file: str
    ca_file: str | None = None
    require_certificate: bool = False
    host: str = "0.0.0.0"
    port: int = 8883

    def __post_init__(self) -> None:
        _check_path("the TLS certificate", self.cert_file)
        _check_path("the TLS key", self.key_file)
        _check_path("the TLS CA file", self.ca_file)
        if not self.cert_file or not self.key_file:
            raise ConfigError("broker config: a TLS listener needs a certificate and its key")
        if self.require_certificate and not self.ca_file:
            raise ConfigError(
                "broker config: require_certificate needs the CA file that signs the "
                "client certificates"
            )
        _check_host("the TLS listener's host", self.host)
        _check_port("the TLS listener's port", self.port)


@dataclass(frozen=True, slots=True, kw_only=True)
class BrokerSetup:
    """What :func:`write_broker_config` writes for.

    Attributes:
        uavs: The fleet size (accounts ``P-agent-0`` .. ``P-agent-{uavs-1}``).
        prefix: The topic prefix.
        submitters: Names of extra order-submitter accounts (``P-orders-NAME``).
        host: The address of the plain-MQTT listener (loopback by default: passwords
            travel in clear on it); None for no plain listener.
        port: Its port.
        tls: An MQTT-over-TLS listener, if any.
        persistence_dir: Where mosquitto keeps sessions and queued messages over its own
            restart (``persistence true``); None leaves persistence to the main config.
        max_queued_messages: QoS-1 messages kept per client that is away.
    """

    uavs: int
    prefix: str = "fleet"
    submitters: tuple[str, ...] = ()
    host: str | None = "127.0.0.1"
    port: int = 1883
    tls: BrokerTls | None = None
    persistence_dir: str | None = None
    max_queued_messages: int = 100_000

    def __post_init__(self) -> None:
        _check_uavs(self.uavs)
        _check_setup_prefix(self.prefix)
        _check_submitters(self.submitters)
        if self.host is not None:
            _check_host("the listener's host", self.host)
            _check_port("the listener's port", self.port)
        if self.host is None and self.tls is None:
            raise ConfigError("broker config: no listener (neither plain nor TLS)")
        if self.tls is not None and not isinstance(self.tls, BrokerTls):
            raise ConfigError(f"broker config: tls must be a BrokerTls, got {self.tls!r}")
        if (
            self.tls is not None
            and self.host is not None
            and self.port == self.tls.port
            and self.host == self.tls.host
        ):
            raise ConfigError(f"broker config: both listeners on {self.host}:{self.port}")
        _check_path("the persistence directory", self.persistence_dir)
        n = self.max_queued_messages
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"broker config: max_queued_messages must be >= 1, got {n!r}")

    @property
    def users(self) -> tuple[str, ...]:
        """Every account, in ACL order."""
        return tuple(acl_rules(self.prefix, self.uavs, self.submitters))


def mosquitto_conf_text(setup: BrokerSetup, *, password_file: str, acl_file: str) -> str:
    """The mosquitto configuration of ``setup`` (paths as the broker will read them)."""
    out = [
        f"# mosquitto configuration of the fleet with topic prefix {setup.prefix!r} "
        f"({setup.uavs} UAVs),",
        "# written by `fleet broker-config`. Use it as the broker's only configuration",
        "# (mosquitto -c FILE) or drop it in /etc/mosquitto/conf.d/.",
        "",
        "# Every client logs in with its own account; the ACL says what each may",
        "# publish and read (anything else is dropped).",
        "allow_anonymous false",
        f"password_file {password_file}",
        f"acl_file {acl_file}",
        "# QoS-1 messages the broker keeps for a persistent session that is away",
        f"max_queued_messages {setup.max_queued_messages}",
    ]
    if setup.persistence_dir is not None:
        out += [
            "# sessions and queued messages survive a broker restart",
            "persistence true",
            f"persistence_location {setup.persistence_dir.rstrip('/')}/",
        ]
    same_id = [
        "# the client id is the user name: no one can take over another account's",
        "# session (a client id that differs is replaced, not refused)",
        "use_username_as_clientid true",
    ]
    if setup.host is not None:
        out += ["", "# plain MQTT (passwords in clear: keep it on the loopback interface)"]
        out += [f"listener {setup.port} {setup.host}", *same_id]
    if setup.tls is not None:
        t = setup.tls
        out += ["", "# MQTT over TLS", f"listener {t.port} {t.host}", *same_id]
        out += [f"certfile {t.cert_file}", f"keyfile {t.key_file}"]
        if t.ca_file:
            out.append(f"cafile {t.ca_file}")
        out.append(f"require_certificate {'true' if t.require_certificate else 'false'}")
    return "\n".join(out) + "\n"


# -- writing the files ---------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BrokerFiles:
    """What :func:`write_broker_config` wrote."""

    conf: Path
    password_file: Path
    acl_file: Path
    secrets: dict[str, Path] = field(default_factory=dict)  #: user -> its password file
    new_passwords: tuple[str, ...] = ()  #: users whose password was made now


def _write(path: Path, text: str, mode: int) -> None:
    """Write ``text`` to ``path`` atomically, the file created with ``mode`` from the start."""
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            fd = -1
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
    finally:
        if fd >= 0:
            os.close(fd)
    os.replace(tmp, path)


def write_broker_config(
    setup: BrokerSetup,
    out_dir: str | os.PathLike[str],
    *,
    broker_dir: str | None = None,
    renew: Sequence[str] | bool = (),
) -> BrokerFiles:
    """Write ``fleet.conf``, ``passwd``, ``acl`` and ``secrets/<user>.password`` to ``out_dir``.

    Args:
        setup: The listeners and the fleet.
        out_dir: Where to write (created if missing).
        broker_dir: The directory the broker will read ``passwd`` and ``acl`` from, if the
            files are copied elsewhere (default: ``out_dir``, absolute).
        renew: Users whose existing password file is replaced by a new password (True:
            every user). Other existing password files are kept.

    ``passwd`` and ``acl`` are mode 0640 (the broker's group must read them: ``chown
    root:mosquitto``); the secrets directory 0700 and each password file 0600.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    secrets_dir = out / "secrets"
    secrets_dir.mkdir(mode=0o700, exist_ok=True)
    os.chmod(secrets_dir, 0o700)
    where = _check_path("the broker directory", broker_dir) or str(out.resolve())
    users = setup.users
    renew_all = renew is True
    renew_set = set() if isinstance(renew, bool) else set(renew)
    unknown = renew_set - set(users)
    if unknown:
        raise ConfigError(f"broker config: cannot renew unknown users {sorted(unknown)}")
    hashes: list[str] = []
    paths: dict[str, Path] = {}
    made: list[str] = []
    for user in users:
        path = secrets_dir / f"{user}.password"
        if path.exists() and not renew_all and user not in renew_set:
            password = load_mqtt_password(path)
            assert password is not None
        else:
            password = secrets.token_urlsafe(24)
            _write(path, password + "\n", 0o600)
            made.append(user)
        paths[user] = path
        hashes.append(f"{user}:{mosquitto_password_hash(password)}\n")
    passwd = out / "passwd"
    acl = out / "acl"
    conf = out / "fleet.conf"
    _write(passwd, "".join(hashes), 0o640)
    _write(acl, acl_text(setup.prefix, setup.uavs, setup.submitters), 0o640)
    text = mosquitto_conf_text(
        setup,
        password_file=posixpath.join(where, "passwd"),
        acl_file=posixpath.join(where, "acl"),
    )
    _write(conf, text, 0o644)
    return BrokerFiles(conf, passwd, acl, paths, tuple(made))
