"""The Bus seam over MQTT (aiomqtt): :class:`MqttBus`.

Topics are the layout of :mod:`fleet_controller.transports.bus` (``{prefix}/fc/task``,
``{prefix}/uav/{uav_id}/bid``, ...); payloads are ``msg.to_dict()`` as UTF-8 JSON, sent
with QoS 1 (at least once: a message may arrive twice after a reconnection, never zero
times while the bus is open).

Connection and session semantics:

- ``async with MqttBus(...)`` connects (retrying with backoff for up to
  ``connect_timeout_s``) and raises :class:`~fleet_controller.core.errors.BusError` if the
  broker cannot be reached, refuses the credentials or presents a certificate that does
  not verify (the last two fail at once, for good).
- Credentials: the user may be in the URL (``mqtt://fleet-fc@host/fleet``), the password
  never is (:func:`parse_mqtt_url` refuses it): pass ``password=``, read from a file or
  the ``FLEET_MQTT_PASSWORD`` environment variable by :func:`load_mqtt_password`. No
  message, log line or ``repr`` shows the password.
- ``mqtts://`` is MQTT over TLS (:class:`MqttTls`: a CA file, optionally a client
  certificate, host name verification on unless switched off). Plain ``mqtt://`` is meant
  for the loopback interface; a password sent in clear to another host is logged as a
  warning.
- When the broker goes away the bus reconnects by itself with jittered, capped
  exponential backoff (:class:`Backoff`) and re-subscribes every live subscription before
  it sends anything.
- :meth:`MqttBus.publish` never waits for the network: it appends to a bounded outbox
  (``max_queued``) that one send loop drains in order, removing a message only once the
  broker has acknowledged it (PUBACK). Messages published while disconnected, and the one
  in flight when the connection dropped, are sent after reconnecting. A full outbox is a
  ``BusError``. :meth:`MqttBus.flush` waits until the outbox is empty.
- ``persistent_session=True`` (needs a fixed ``client_id``) connects with
  ``clean_session=False``: the broker keeps this client's subscriptions and queues its
  QoS-1 messages while it is away, so an FC that restarts receives what was published
  meanwhile. Subscriptions are then *not* unsubscribed when they exit (that would tell the
  broker to stop keeping messages); messages that arrive before any local subscription
  wants them are held (up to ``max_queued``) and handed to the first subscription of
  their type.
- A subscription is registered locally when ``subscribe()`` returns and at the broker when
  ``async with bus.subscribe(...)`` has been entered (SUBACK received): nothing published
  after that is missed.
- Every payload is read by :func:`fleet_controller.transports.bus.decode` (bounded size
  and depth, one schema per type, the topic must match the message). One that does not
  decode is counted by reason in :attr:`MqttBus.stats` (``invalid``), logged (the 1st,
  10th, 100th, ... of each reason) and handed, as an
  :class:`~fleet_controller.core.messages.InvalidMessage`, only to subscriptions that ask
  for that type.

Every background loop is a named task in an :class:`asyncio.TaskGroup` owned by the bus:
``mqtt[<client_id>].connection_loop`` and, per connection, ``...receive_loop`` and
``...send_loop``.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
import math
import os
import random
import secrets
import ssl
from collections import Counter, deque
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any
from urllib.parse import unquote, urlsplit

import aiomqtt

from fleet_controller.core.errors import BusError, ConfigError
from fleet_controller.core.messages import MESSAGE_TYPES, InvalidMessage, Message
from fleet_controller.core.validation import log_worthy
from fleet_controller.transports.bus import decode, note_invalid, topic_filter, topic_for

__all__ = [
    "PASSWORD_ENV",
    "SHORT_CONNECTION_S",
    "TAKEOVER_STREAK",
    "Backoff",
    "MqttBus",
    "MqttStats",
    "MqttSubscription",
    "MqttTls",
    "MqttUrl",
    "check_topic_prefix",
    "load_mqtt_password",
    "parse_mqtt_url",
]

_log = logging.getLogger(__name__)

ALL_KINDS: tuple[type[Message], ...] = MESSAGE_TYPES
_SUBSCRIBABLE: tuple[type[Message] | type[InvalidMessage], ...] = (*MESSAGE_TYPES, InvalidMessage)
_AUTH_REFUSALS = frozenset({4, 5, 134, 135})  # MQTT 3.1.1 and 5 CONNACK codes

#: A connection lost within this many wall seconds of being made is short-lived; this many
#: in a row, each made at once, is the signature of another client with our client id
#: (the broker closes the older of two connections with one id, and in MQTT 3.1.1 says
#: nothing about why). A broker that restarts refuses connections for a while instead.
SHORT_CONNECTION_S = 5.0
TAKEOVER_STREAK = 3


# -- URLs, credentials, TLS --------------------------------------------------------------

#: The environment variable a broker password is read from when no password file is given.
PASSWORD_ENV = "FLEET_MQTT_PASSWORD"
_MAX_PASSWORD_FILE_BYTES = 64 * 1024
_DEFAULT_PORTS = {"mqtt": 1883, "mqtts": 8883}


@dataclass(frozen=True, slots=True, kw_only=True)
class MqttUrl:
    """The parts of ``mqtt[s]://[user@]host[:port][/prefix]`` (a URL never holds a password)."""

    host: str
    port: int = 1883
    username: str | None = None
    prefix: str = "fleet"
    tls: bool = False  #: ``mqtts://``


def check_topic_prefix(prefix: str, where: str) -> str:
    """``prefix`` if it is a valid topic prefix; else a ``ConfigError`` naming ``where``."""
    if not isinstance(prefix, str) or not prefix or any(c in prefix for c in "+#\0"):
        raise ConfigError(f"{where}: topic prefix must be a non-empty string without + or #")
    if prefix.startswith("/") or prefix.endswith("/") or "//" in prefix:
        raise ConfigError(f"{where}: topic prefix {prefix!r} has an empty level")
    return prefix


def _redacted(url: str) -> str:
    """``url`` with whatever may be a password replaced by ``***`` (safe to show).

    Works on text that does not parse: everything between the first ``:`` of the user
    part and the last ``@`` goes, so a password containing ``/`` or ``@`` never shows.
    """
    head, sep, rest = url.partition("://")
    at = rest.rfind("@")
    colon = rest.find(":", 0, at)
    if not sep or at < 0 or colon < 0:
        return url
    return f"{head}{sep}{rest[:colon]}:***{rest[at:]}"


def parse_mqtt_url(url: str) -> MqttUrl:
    """Parse ``mqtt[s]://[user@]host[:port][/prefix]``.

    ``mqtts://`` is MQTT over TLS (default port 8883; 1883 for ``mqtt://``). The path
    (without its leading slash) is the topic prefix, ``fleet`` when empty. The user may be
    percent-encoded.

    Raises:
        ConfigError: the URL is not of that form, or it holds a password (a command line
            is visible to every user of the machine: see :func:`load_mqtt_password`); the
            message names the URL without the password.
    """
    if not isinstance(url, str):
        raise ConfigError(f"MQTT URL must be a string, got {type(url).__name__}")
    shown = _redacted(url)
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise ConfigError(f"bad MQTT URL {shown!r}: {str(exc).replace(url, shown)}") from None
    if parts.scheme not in _DEFAULT_PORTS:
        raise ConfigError(f"bad MQTT URL {shown!r}: the scheme must be mqtt:// or mqtts://")
    if parts.password is not None:
        raise ConfigError(
            f"MQTT URL {shown!r} holds a password, which is never taken from a URL (a "
            "command line is visible to every user of the machine): put the password in a "
            "file only its user can read and pass --mqtt-password-file FILE, or set the "
            f"environment variable {PASSWORD_ENV} (MqttBus: password=...)"
        )
    if not parts.hostname:
        raise ConfigError(f"bad MQTT URL {shown!r}: no host")
    if parts.query or parts.fragment:
        raise ConfigError(f"bad MQTT URL {shown!r}: query and fragment are not supported")
    if port == 0:
        raise ConfigError(f"bad MQTT URL {shown!r}: port 0")
    prefix = parts.path[1:] if parts.path.startswith("/") else parts.path
    return MqttUrl(
        host=parts.hostname,
        port=_DEFAULT_PORTS[parts.scheme] if port is None else port,
        username=None if parts.username is None else unquote(parts.username),
        prefix=check_topic_prefix(unquote(prefix), f"MQTT URL {shown!r}") if prefix else "fleet",
        tls=parts.scheme == "mqtts",
    )


def load_mqtt_password(
    password_file: str | os.PathLike[str] | None = None,
    *,
    environ: Mapping[str, str] | None = None,
) -> str | None:
    """The broker password: from ``password_file`` if given, else ``$FLEET_MQTT_PASSWORD``.

    The file holds the password alone (one trailing newline is dropped); it should be
    readable by its owner only (a warning is logged otherwise). Returns None when there
    is neither a file nor the variable (or the variable is empty).

    Raises:
        ConfigError: the file cannot be read, is empty, is not UTF-8 text or holds more
            than one line; the message names the file, never its content.
    """
    if password_file is None:
        value = (os.environ if environ is None else environ).get(PASSWORD_ENV, "")
        return value or None
    path = os.fspath(password_file)
    try:
        with open(path, "rb") as f:
            mode = os.fstat(f.fileno()).st_mode
            data = f.read(_MAX_PASSWORD_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"cannot read the MQTT password file {path!r}: {exc.strerror}") from None
    if len(data) > _MAX_PASSWORD_FILE_BYTES:
        raise ConfigError(f"MQTT password file {path!r} is larger than 64 KiB")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"MQTT password file {path!r} is not UTF-8 text") from None
    text = text.removesuffix("\n").removesuffix("\r")
    if not text:
        raise ConfigError(f"MQTT password file {path!r} is empty")
    if "\n" in text or "\r" in text:
        raise ConfigError(f"MQTT password file {path!r} holds more than one line")
    if mode & 0o077:
        _log.warning(
            "MQTT password file %r can be read by other users (mode %o); chmod 600 it",
            path,
            mode & 0o777,
        )
    return text


class _ClosingSSLSocket(ssl.SSLSocket):
    """An ``SSLSocket`` that closes itself when its handshake fails.

    paho-mqtt 2.2 drops the socket of a failed handshake (a certificate that does not
    verify) without closing it: a file descriptor and a ``ResourceWarning`` per attempt.
    """

    def do_handshake(self, block: bool = False) -> None:
        try:
            super().do_handshake(block)
        except BaseException:
            self.close()
            raise


def _no_key_passphrase() -> bytes:
    return b""  # an encrypted key then fails to load, instead of prompting on a terminal


@dataclass(frozen=True, slots=True, kw_only=True)
class MqttTls:
    """TLS settings of an ``mqtts://`` connection.

    Attributes:
        ca_file: PEM file of the CA certificates that sign the broker's certificate; None
            trusts the system's CAs.
        cert_file: PEM client certificate to present (a broker with
            ``require_certificate true`` needs one); its key in ``key_file``, or in the
            same file when ``key_file`` is None. The key must not be encrypted.
        key_file: PEM private key of ``cert_file``.
        verify_hostname: Check that the broker's certificate names the host connected to
            (the URL's host name or IP address). The chain is verified either way.
    """

    ca_file: str | None = None
    cert_file: str | None = None
    key_file: str | None = None
    verify_hostname: bool = True

    def context(self) -> ssl.SSLContext:
        """A client ``SSLContext`` (TLS 1.2 or later) with these settings.

        Raises:
            ConfigError: a file cannot be loaded; the message names it.
        """
        if self.key_file is not None and self.cert_file is None:
            raise ConfigError("MQTT TLS: a client key needs its certificate (cert_file)")
        try:
            ctx = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=self.ca_file)
        except (OSError, ssl.SSLError) as exc:
            raise ConfigError(
                f"MQTT TLS: cannot load the CA file {self.ca_file!r}: {exc}"
            ) from None
        ctx.minimum_version = ssl.TLSVersion.TLSv1_2
        ctx.check_hostname = bool(self.verify_hostname)
        ctx.sslsocket_class = _ClosingSSLSocket
        if self.cert_file is not None:
            try:
                ctx.load_cert_chain(self.cert_file, self.key_file, password=_no_key_passphrase)
            except (OSError, ssl.SSLError) as exc:
                raise ConfigError(
                    f"MQTT TLS: cannot load the client certificate {self.cert_file!r} with key "
                    f"{self.key_file or self.cert_file!r} (an encrypted key is not supported): "
                    f"{exc}"
                ) from None
        return ctx


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# -- backoff ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class Backoff:
    """Reconnection delays: ``min(max_s, initial_s * factor**attempt)``, jittered down.

    The delay before attempt ``n`` (0-based, counted since the last successful connection)
    is drawn uniformly from ``[base * (1 - jitter), base]`` so that a fleet of agents
    reconnecting after a broker restart does not arrive all at once.
    """

    initial_s: float = 0.1
    max_s: float = 10.0
    factor: float = 2.0
    jitter: float = 0.5

    def __post_init__(self) -> None:
        for name in ("initial_s", "max_s", "factor", "jitter"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"Backoff.{name} must be a finite number, got {v!r}")
        if self.initial_s <= 0:
            raise ConfigError(f"Backoff.initial_s must be > 0, got {self.initial_s!r}")
        if self.max_s < self.initial_s:
            raise ConfigError(
                f"Backoff.max_s must be >= initial_s={self.initial_s!r}, got {self.max_s!r}"
            )
        if self.factor < 1:
            raise ConfigError(f"Backoff.factor must be >= 1, got {self.factor!r}")
        if not 0 <= self.jitter <= 1:
            raise ConfigError(f"Backoff.jitter must be in [0, 1], got {self.jitter!r}")

    def delay_s(self, attempt: int, rng: random.Random) -> float:
        """The delay before reconnection attempt ``attempt`` (0-based)."""
        base = (
            self.max_s if attempt > 64 else min(self.max_s, self.initial_s * self.factor**attempt)
        )
        return base * (1.0 - self.jitter * rng.random())


@dataclass(slots=True)
class MqttStats:
    """Counters of one bus (read them; the bus updates them)."""

    connects: int = 0  #: successful connections (the first one included)
    connect_failures: int = 0  #: failed connection attempts
    disconnects: int = 0  #: connections that were lost
    #: times :data:`TAKEOVER_STREAK` connections in a row were lost within
    #: :data:`SHORT_CONNECTION_S` of being made: another client with this client id
    suspected_takeovers: int = 0
    sent: int = 0  #: messages acknowledged by the broker
    received: int = 0  #: messages decoded and dispatched
    decode_errors: int = 0  #: messages that did not decode (all reasons)
    invalid: Counter[str] = field(default_factory=Counter)  #: ... by reason (InvalidMessage.code)
    backoff_s: deque[float] = field(default_factory=lambda: deque(maxlen=64))  #: last delays


# -- subscriptions ----------------------------------------------------------------------


class MqttSubscription:
    """Messages of some types from an :class:`MqttBus` (use it as an async context manager)."""

    __slots__ = ("_bus", "_entered", "_kinds", "_queue", "filters")

    def __init__(
        self, bus: MqttBus, kinds: tuple[type[Message] | type[InvalidMessage], ...]
    ) -> None:
        for k in kinds:
            if k not in _SUBSCRIBABLE:
                raise TypeError(f"cannot subscribe to {k!r}: not a bus message type")
        self._bus = bus
        self._kinds = kinds or ALL_KINDS
        self._queue: asyncio.Queue[Message | InvalidMessage | None] = asyncio.Queue()
        self._entered = False
        #: the MQTT topic filters this subscription needs
        self.filters = tuple(
            dict.fromkeys(
                topic_filter(k, bus.prefix) for k in self._kinds if k is not InvalidMessage
            )
        )

    def wants(self, msg: Message | InvalidMessage) -> bool:
        """Whether ``msg`` is of a subscribed type."""
        return isinstance(msg, self._kinds)

    def _put(self, msg: Message | InvalidMessage | None) -> None:
        self._queue.put_nowait(msg)

    async def __aenter__(self) -> MqttSubscription:
        await self._bus._subscribe_filters(self.filters)
        self._entered = True
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._entered = False
        await self._bus._release(self)

    def __aiter__(self) -> AsyncIterator[Message]:
        if not self._entered:
            raise RuntimeError("enter the subscription (async with bus.subscribe(...)) first")
        return self._iter()

    async def _iter(self) -> AsyncIterator[Message]:
        while True:
            msg = await self._queue.get()
            if msg is None:
                if self._bus._failure is not None:
                    raise self._bus._failure
                return
            yield msg


# -- the bus ----------------------------------------------------------------------------


class MqttBus:
    """Publish/subscribe of bus messages through an MQTT broker.

    Args:
        url_or_host: ``mqtt[s]://[user@]host[:port][/prefix]`` (see :func:`parse_mqtt_url`)
            or a host name.
        port: The broker's port (overrides the URL's).
        prefix: The topic prefix (overrides the URL's; default ``fleet``).
        username: Overrides the URL's user.
        password: The user's password (see :func:`load_mqtt_password`); never shown.
        tls: TLS settings; an ``mqtts://`` URL without them trusts the system's CAs. Giving
            them with an ``mqtt://`` URL is an error; with a bare host name they turn TLS on
            (default port 8883).
        client_id: The MQTT client identifier; random unless given. Required (and kept
            fixed across restarts) with ``persistent_session``. A broker with
            ``use_username_as_clientid`` replaces it with the user name.
        persistent_session: Connect with ``clean_session=False`` so the broker keeps
            subscriptions and queued QoS-1 messages while this client is away.
        qos: 1 (at least once, the default) or 0.
        backoff: Reconnection delays.
        max_queued: Bound of the outbox of unsent messages (and of the held messages of a
            persistent session).
        connect_timeout_s: How long ``__aenter__`` keeps trying to reach the broker.
        keepalive_s: MQTT keepalive interval.
        operation_timeout_s: How long one subscribe/publish waits for the broker's answer
            before the connection is considered lost.
        drain_timeout_s: How long ``__aexit__`` waits for the outbox to empty.
        rng: The random source of the backoff jitter.
    """

    def __init__(
        self,
        url_or_host: str = "127.0.0.1",
        port: int | None = None,
        *,
        prefix: str | None = None,
        username: str | None = None,
        password: str | None = None,
        tls: MqttTls | None = None,
        client_id: str | None = None,
        persistent_session: bool = False,
        qos: int = 1,
        backoff: Backoff | None = None,
        max_queued: int = 10_000,
        connect_timeout_s: float = 10.0,
        keepalive_s: int = 30,
        operation_timeout_s: float = 10.0,
        drain_timeout_s: float = 5.0,
        rng: random.Random | None = None,
    ) -> None:
        if not isinstance(url_or_host, str) or not url_or_host:
            raise ConfigError(f"MqttBus needs a host or mqtt:// URL, got {url_or_host!r}")
        if tls is not None and not isinstance(tls, MqttTls):
            raise ConfigError(f"MqttBus tls must be an MqttTls, got {type(tls).__name__}")
        if "://" in url_or_host:
            url = parse_mqtt_url(url_or_host)
            if tls is not None and not url.tls:
                raise ConfigError(
                    f"MqttBus: TLS settings given for the plain URL {url_or_host!r}; use mqtts://"
                )
        else:
            url = MqttUrl(host=url_or_host, port=8883 if tls else 1883, tls=tls is not None)
        self.tls = (tls or MqttTls()) if url.tls else None
        self._ssl_context = None if self.tls is None else self.tls.context()
        self.host = url.host
        self.port = url.port if port is None else port
        if isinstance(self.port, bool) or not isinstance(self.port, int):
            raise ConfigError(f"MqttBus port must be an integer, got {self.port!r}")
        if not 0 < self.port < 65536:
            raise ConfigError(f"MqttBus port must be in 1..65535, got {self.port!r}")
        self.prefix = check_topic_prefix(url.prefix if prefix is None else prefix, "MqttBus")
        self.username = url.username if username is None else username
        if password is not None and not isinstance(password, str):
            raise ConfigError(f"MqttBus password must be a string, got {type(password).__name__}")
        if password is not None and self.username is None:
            raise ConfigError(
                "MqttBus: a password needs a user name (mqtt[s]://USER@host/... or username=)"
            )
        self._password = password
        if persistent_session and not client_id:
            raise ConfigError("MqttBus persistent_session=True needs a fixed client_id")
        if client_id is not None and (not isinstance(client_id, str) or not client_id):
            raise ConfigError(f"MqttBus client_id must be a non-empty string, got {client_id!r}")
        self.client_id = client_id or f"fleet-{secrets.token_hex(6)}"
        self.persistent_session = bool(persistent_session)
        if qos not in (0, 1):
            raise ConfigError(f"MqttBus qos must be 0 or 1, got {qos!r}")
        self.qos = qos
        self.backoff = Backoff() if backoff is None else backoff
        if not isinstance(self.backoff, Backoff):
            raise ConfigError(f"MqttBus backoff must be a Backoff, got {backoff!r}")
        if isinstance(max_queued, bool) or not isinstance(max_queued, int) or max_queued < 1:
            raise ConfigError(f"MqttBus max_queued must be an integer >= 1, got {max_queued!r}")
        self.max_queued = max_queued
        for name, v in (
            ("connect_timeout_s", connect_timeout_s),
            ("keepalive_s", keepalive_s),
            ("operation_timeout_s", operation_timeout_s),
            ("drain_timeout_s", drain_timeout_s),
        ):
            if isinstance(v, bool) or not isinstance(v, int | float) or not v >= 0:
                raise ConfigError(f"MqttBus {name} must be a number >= 0, got {v!r}")
        self.connect_timeout_s = float(connect_timeout_s)
        self.keepalive_s = int(keepalive_s)
        self.operation_timeout_s = float(operation_timeout_s)
        self.drain_timeout_s = float(drain_timeout_s)
        self._rng = rng if rng is not None else random.Random()
        self.stats = MqttStats()
        if self._password is not None and self.tls is None and not _is_loopback(self.host):
            _log.warning(
                "%s: the password of user %r travels in clear text to %s; use mqtts://",
                self.url,
                self.username,
                self.host,
            )

        self._tg: asyncio.TaskGroup | None = None
        self._conn_task: asyncio.Task[None] | None = None
        self._used = False
        self._client: aiomqtt.Client | None = None  # set while connected and subscribed
        self._failure: BusError | None = None
        self._last_error: BaseException | None = None
        self._changed = asyncio.Event()  # replaced after each set(): a broadcast
        self._outbox: deque[tuple[str, bytes]] = deque()
        self._outbox_ready = asyncio.Event()
        self._subs: list[MqttSubscription] = []
        self._filter_refs: dict[str, int] = {}
        self._held: deque[Message | InvalidMessage] = deque(maxlen=max_queued)

    def __repr__(self) -> str:
        state = "connected" if self.connected else "disconnected"
        return f"MqttBus({self.url!r}, client_id={self.client_id!r}, {state})"

    @property
    def url(self) -> str:
        """The broker URL (``mqtts://`` with TLS); it never holds the password."""
        user = f"{self.username}@" if self.username else ""
        scheme = "mqtt" if self.tls is None else "mqtts"
        return f"{scheme}://{user}{self.host}:{self.port}/{self.prefix}"

    @property
    def connected(self) -> bool:
        """Whether the bus has a live, subscribed connection right now."""
        return self._client is not None

    @property
    def queued(self) -> int:
        """Messages published but not yet acknowledged by the broker."""
        return len(self._outbox)

    # -- lifecycle ----------------------------------------------------------------------

    async def __aenter__(self) -> MqttBus:
        if self._used:
            raise RuntimeError(f"{self!r} was already entered; make a new MqttBus")
        self._used = True
        tg = asyncio.TaskGroup()
        await tg.__aenter__()
        self._tg = tg
        self._conn_task = tg.create_task(
            self._connection_loop(), name=f"mqtt[{self.client_id}].connection_loop"
        )
        try:
            async with asyncio.timeout(self.connect_timeout_s):
                await self.wait_connected()
        except TimeoutError:
            await self._close()
            raise BusError(
                f"could not connect to MQTT broker {self.host}:{self.port} within "
                f"{self.connect_timeout_s:g} s: {self._last_error}"
            ) from self._last_error
        except BaseException:
            await self._close()
            raise
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._outbox and self._failure is None:
            try:
                await self.flush(timeout_s=self.drain_timeout_s)
            except BusError as err:
                _log.warning("%s", err)
        await self._close()

    async def _close(self) -> None:
        tg, self._tg = self._tg, None
        if tg is None:
            return
        if self._conn_task is not None:
            self._conn_task.cancel()
        try:
            await tg.__aexit__(None, None, None)
        finally:
            self._client = None
            for sub in self._subs:
                sub._put(None)
            self._subs.clear()
            self._notify()

    def _notify(self) -> None:
        self._changed.set()
        self._changed = asyncio.Event()

    async def wait_connected(self) -> None:
        """Wait until the bus is connected and subscribed.

        Raises:
            BusError: the bus failed for good (e.g. the broker refused the credentials)
                or is closed.
        """
        while self._client is None:
            if self._failure is not None:
                raise self._failure
            if self._tg is None:
                raise BusError(f"{self!r} is not open")
            await self._changed.wait()

    async def flush(self, timeout_s: float | None = None) -> None:
        """Wait until every published message has been acknowledged by the broker.

        Raises:
            BusError: not done within ``timeout_s``, or the bus failed.
        """
        try:
            async with asyncio.timeout(timeout_s):
                while self._outbox:
                    if self._failure is not None:
                        raise self._failure
                    await self._changed.wait()
        except TimeoutError:
            raise BusError(
                f"{len(self._outbox)} messages still unsent to {self.host}:{self.port} "
                f"after {timeout_s:g} s"
            ) from None

    # -- the Bus API --------------------------------------------------------------------

    async def publish(self, msg: Message) -> None:
        """Queue ``msg`` for sending (in order, at least once); returns at once.

        Raises:
            BusError: the outbox already holds ``max_queued`` messages, or the bus is
                closed or failed.
            TypeError: ``msg`` is not a bus message.
        """
        if self._failure is not None:
            raise self._failure
        if self._tg is None:
            raise BusError(f"{self!r} is not open (use async with)")
        if type(msg) not in ALL_KINDS:
            raise TypeError(f"cannot publish {msg!r}: not a bus message")
        if len(self._outbox) >= self.max_queued:
            raise BusError(
                f"MQTT outbox full: {len(self._outbox)} messages (max_queued="
                f"{self.max_queued}) wait for broker {self.host}:{self.port}"
            )
        payload = json.dumps(msg.to_dict(), separators=(",", ":")).encode()
        self._outbox.append((topic_for(msg, self.prefix), payload))
        self._outbox_ready.set()

    def subscribe(self, *kinds: type[Message] | type[InvalidMessage]) -> MqttSubscription:
        """A subscription to ``kinds`` (all types if none), registered immediately.

        Enter it (``async with``) to subscribe at the broker before relying on it.
        """
        sub = MqttSubscription(self, kinds)
        self._subs.append(sub)
        if self._held:
            keep: deque[Message | InvalidMessage] = deque(maxlen=self.max_queued)
            for msg in self._held:
                (sub._put if sub.wants(msg) else keep.append)(msg)
            self._held = keep
        return sub

    async def _subscribe_filters(self, filters: tuple[str, ...]) -> None:
        if not filters:
            return
        for f in filters:
            self._filter_refs[f] = self._filter_refs.get(f, 0) + 1
        # From here on every new connection subscribes them before it counts as made.
        client = self._client
        if client is not None and await self._subscribe_on(client, filters):
            return
        # Not connected, or that connection dropped or was replaced before its SUBACK:
        # wait for the next one (it has subscribed them).
        while self._client is None or self._client is client:
            if self._failure is not None:
                raise self._failure
            if self._tg is None:
                raise BusError(f"{self!r} is not open")
            await self._changed.wait()

    async def _subscribe_on(self, client: aiomqtt.Client, filters: tuple[str, ...]) -> bool:
        """Subscribe ``filters`` on ``client``; False if that connection dropped, or was
        replaced, first. (A SUBSCRIBE sent on a connection the broker has just closed gets
        no SUBACK, and waiting for it while another client with this id keeps taking the
        session over left ``fleet fc`` trying for ever, never ready.)"""
        task = asyncio.ensure_future(client.subscribe([(f, self.qos) for f in filters]))
        try:
            while not task.done() and self._client is client:
                changed = asyncio.ensure_future(self._changed.wait())
                try:
                    await asyncio.wait([task, changed], return_when=asyncio.FIRST_COMPLETED)
                finally:
                    changed.cancel()
        finally:
            if not task.done():
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)
        if task.cancelled():
            return False
        exc = task.exception()
        if exc is None:
            return True
        if isinstance(exc, aiomqtt.MqttError):
            return False
        raise exc

    async def _release(self, sub: MqttSubscription) -> None:
        if sub in self._subs:
            self._subs.remove(sub)
        sub._put(None)
        unused = []
        for f in sub.filters:
            self._filter_refs[f] = self._filter_refs.get(f, 1) - 1
            if self._filter_refs[f] <= 0:
                del self._filter_refs[f]
                unused.append(f)
        client = self._client
        if unused and client is not None and not self.persistent_session:
            try:
                await client.unsubscribe(unused, timeout=self.operation_timeout_s)
            except aiomqtt.MqttError as exc:
                _log.debug("unsubscribe %s failed (ignored): %s", unused, exc)

    # -- background loops ---------------------------------------------------------------

    def _new_client(self) -> aiomqtt.Client:
        return aiomqtt.Client(
            self.host,
            self.port,
            username=self.username,
            password=self._password,
            identifier=self.client_id,
            clean_session=not self.persistent_session,
            keepalive=self.keepalive_s,
            timeout=self.operation_timeout_s,
            tls_context=self._ssl_context,
        )

    async def _connection_loop(self) -> None:
        attempt = 0
        serial = 0
        short = 0  # connections in a row lost soon after they were made, each at once
        clock = asyncio.get_running_loop().time
        connected_at = 0.0
        while True:
            client = self._new_client()
            try:
                async with client:
                    if self._filter_refs:
                        await client.subscribe([(f, self.qos) for f in self._filter_refs])
                    serial += 1
                    if attempt > 1:  # not at the first try after a loss: the broker was away
                        short = 0
                    attempt = 0
                    self.stats.connects += 1
                    _log.info("%r: connected (connection %d)", self, serial)
                    connected_at = clock()
                    self._client = client
                    self._notify()
                    await self._serve(client, serial)
            except* aiomqtt.MqttError as group:
                exc = group.exceptions[0]
                self._last_error = exc
                if self._client is client:
                    self.stats.disconnects += 1
                    short = short + 1 if clock() - connected_at < SHORT_CONNECTION_S else 0
                    if short >= TAKEOVER_STREAK and short % TAKEOVER_STREAK == 0:
                        self._suspect_takeover(short)
                    _log.warning("%r: connection lost: %s (%s)", self, exc, exc.__cause__)
                else:
                    self.stats.connect_failures += 1
                    if _is_auth_refusal(exc):
                        self._fail(
                            BusError(
                                f"MQTT broker {self.host}:{self.port} refused the credentials "
                                f"of user {self.username!r}: {exc}"
                            ),
                            exc,
                        )
                    elif _is_certificate_failure(exc):
                        tls = self.tls or MqttTls()
                        check = "on" if tls.verify_hostname else "off"
                        self._fail(
                            BusError(
                                f"the TLS certificate of MQTT broker {self.host}:{self.port} "
                                f"does not verify (CA file {tls.ca_file!r}, host name check "
                                f"{check}): {exc}"
                            ),
                            exc,
                        )
                    else:
                        _log.info("%r: connection attempt failed: %s", self, exc)
            finally:
                if self._client is client:
                    self._client = None
                    self._notify()
                _close_socket(client)
            if self._failure is not None:
                return
            delay = self.backoff.delay_s(attempt, self._rng)
            attempt += 1
            self.stats.backoff_s.append(delay)
            await asyncio.sleep(delay)

    def _suspect_takeover(self, short: int) -> None:
        self.stats.suspected_takeovers += 1
        if log_worthy(self.stats.suspected_takeovers):
            _log.error(
                "%r: %d connections in a row were lost within %.0f s of being made: another "
                "client is probably connected with client id %r, and the broker closes the "
                "older of the two each time (two `fleet fc` on one prefix, or two `fleet "
                "agent` for one UAV, share one session and split its messages). Stop the "
                "other, or give each its own prefix (mqtt://HOST/PREFIX) or --client-id",
                self,
                short,
                SHORT_CONNECTION_S,
                self.client_id,
            )

    def _fail(self, err: BusError, cause: BaseException) -> None:
        err.__cause__ = cause
        self._failure = err
        _log.error("%s", err)
        for sub in self._subs:
            sub._put(None)
        self._notify()

    async def _serve(self, client: aiomqtt.Client, serial: int) -> None:
        name = f"mqtt[{self.client_id}]"
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self._receive_loop(client), name=f"{name}.receive_loop#{serial}")
            tg.create_task(self._send_loop(client), name=f"{name}.send_loop#{serial}")

    async def _send_loop(self, client: aiomqtt.Client) -> None:
        outbox = self._outbox
        while True:
            while not outbox:
                self._outbox_ready.clear()
                await self._outbox_ready.wait()
            topic, payload = outbox[0]
            await client.publish(topic, payload, qos=self.qos)
            outbox.popleft()  # only now: a message in flight when the link drops is re-sent
            self.stats.sent += 1
            if not outbox:
                self._notify()

    async def _receive_loop(self, client: aiomqtt.Client) -> None:
        async for m in client.messages:
            msg = self._decode(m.topic.value, m.payload)
            if isinstance(msg, InvalidMessage):
                self.stats.decode_errors += 1
                note_invalid(self.stats.invalid, msg, self)
            else:
                self.stats.received += 1
            wanted = False
            for sub in self._subs:
                if sub.wants(msg):
                    sub._put(msg)
                    wanted = True
            if not wanted and self.persistent_session:
                self._held.append(msg)
        raise aiomqtt.MqttError("the message stream ended")  # pragma: no cover

    def _decode(self, topic: str, payload: Any) -> Message | InvalidMessage:
        if not isinstance(payload, bytes | bytearray | str):
            payload = b"" if payload is None else str(payload)  # paho gives bytes; be safe
        return decode(payload, topic=topic, prefix=self.prefix)


def _is_auth_refusal(exc: BaseException) -> bool:
    if not isinstance(exc, aiomqtt.MqttCodeError):
        return False
    rc = getattr(exc.rc, "value", exc.rc)
    return rc in _AUTH_REFUSALS


def _is_certificate_failure(exc: BaseException) -> bool:
    # aiomqtt turns the ssl.SSLCertVerificationError of a connection into MqttError(str)
    return isinstance(exc, ssl.SSLCertVerificationError) or "CERTIFICATE_VERIFY_FAILED" in str(exc)


def _close_socket(client: aiomqtt.Client) -> None:
    """Close paho's socket if a dropped connection left it open (no ResourceWarning)."""
    sock = client._client.socket()  # paho keeps it after an unexpected disconnect
    if sock is not None:
        try:
            client._loop.remove_reader(sock.fileno())
            client._loop.remove_writer(sock.fileno())
        except (ValueError, OSError):
            pass
        sock.close()
