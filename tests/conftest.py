"""Root test fixtures: a private MQTT broker on 127.0.0.1 that a test can stop and restart,
and a real headless Chromium (``browser``) for the web view.

``mqtt_broker`` is ``mosquitto`` with a generated configuration when it is on PATH (or in
/usr/sbin), else the pure-Python amqtt broker in a subprocess. Set
``FLEET_TEST_BROKER=amqtt`` to force the fallback. The system broker on port 1883 is
never used: each broker listens on a free port of its own.

``make_secure_broker`` runs mosquitto with the setup of ``fleet broker-config`` (one
account per UAV, the ACL, a TLS listener with certificates of ``test_pki``); it skips
without mosquitto, as amqtt has no ACLs.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

_WAIT_S = 15.0  # generous: only there so that a broken broker cannot hang the run


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _mosquitto() -> str | None:
    if os.environ.get("FLEET_TEST_BROKER") == "amqtt":
        return None
    return shutil.which("mosquitto") or shutil.which("mosquitto", path="/usr/sbin:/usr/local/sbin")


class Broker:
    """A broker process of our own on ``127.0.0.1:port``; restartable on the same port.

    Attributes:
        kind: ``"mosquitto"`` or ``"amqtt"``.
        persistent: Whether sessions and queued messages survive :meth:`restart`.
        queues_offline: Whether QoS-1 messages are kept for an offline persistent session
            (amqtt 0.12 did not deliver them in our runs).
        users: ``{username: password}`` when anonymous clients are refused, else empty.
    """

    def __init__(self, workdir: Path, *, users: dict[str, str] | None = None) -> None:
        self.workdir = workdir
        self.host = "127.0.0.1"
        self.port = _free_tcp_port()
        self.users = dict(users or {})
        self.log_path = workdir / "broker.log"
        self._proc: subprocess.Popen[bytes] | None = None
        self._log = None
        exe = _mosquitto()
        if exe is not None:
            self.kind = "mosquitto"
            self.persistent = True
            self.queues_offline = True
            self._argv = [exe, "-c", str(self._mosquitto_config())]
        else:
            if self.users:
                pytest.skip("the amqtt fallback broker is run without a password file")
            self.kind = "amqtt"
            self.persistent = False
            self.queues_offline = False
            self._argv = [sys.executable, "-m", "amqtt.scripts.broker_script", "-c"]
            self._argv.append(str(self._amqtt_config()))

    @property
    def url(self) -> str:
        """``mqtt://host:port`` (no credentials: pass them to the client)."""
        return f"mqtt://{self.host}:{self.port}"

    def url_for(self, username: str, prefix: str = "fleet") -> str:
        """A URL with a user and a topic prefix (the password goes to the client apart)."""
        return f"mqtt://{username}@{self.host}:{self.port}/{prefix}"

    def _mosquitto_config(self) -> Path:
        lines = [
            f"listener {self.port} {self.host}",
            "persistence true",
            f"persistence_location {self.workdir}/",
            "persistence_file broker.db",
            "autosave_interval 0",
            f"log_dest file {self.log_path}",
            "log_type error",
            "log_type warning",
            "log_type notice",
            "max_queued_messages 100000",
            "user root" if os.geteuid() == 0 else "",
        ]
        if self.users:
            pwfile = self.workdir / "passwd"
            pwfile.write_text("".join(f"{u}:{p}\n" for u, p in self.users.items()))
            subprocess.run(["mosquitto_passwd", "-U", str(pwfile)], check=True, timeout=_WAIT_S)
            lines += ["allow_anonymous false", f"password_file {pwfile}"]
        else:
            lines.append("allow_anonymous true")
        path = self.workdir / "mosquitto.conf"
        path.write_text("\n".join(x for x in lines if x) + "\n")
        return path

    def _amqtt_config(self) -> Path:
        path = self.workdir / "amqtt.yaml"
        path.write_text(
            textwrap.dedent(
                f"""\
                listeners:
                  default:
                    type: tcp
                    bind: {self.host}:{self.port}
                plugins:
                  amqtt.plugins.authentication.AnonymousAuthPlugin:
                    allow_anonymous: true
                """
            )
        )
        return path

    @property
    def running(self) -> bool:
        """Whether the broker process is alive."""
        return self._proc is not None and self._proc.poll() is None

    def start(self) -> None:
        """Start the broker and wait until it accepts TCP connections."""
        if self.running:
            return
        self._log = open(self.workdir / "broker.out", "ab")  # noqa: SIM115 - closed in stop()
        self._proc = subprocess.Popen(
            self._argv, stdout=self._log, stderr=subprocess.STDOUT, cwd=self.workdir
        )
        deadline = time.monotonic() + _WAIT_S
        while True:
            if self._proc.poll() is not None:
                self._close_log()
                raise RuntimeError(
                    f"{self.kind} exited with {self._proc.returncode}: {self._tail()}"
                )
            try:
                with socket.create_connection((self.host, self.port), timeout=1.0):
                    return
            except OSError:
                if time.monotonic() > deadline:
                    self.stop()
                    raise RuntimeError(f"{self.kind} did not listen on {self.port}") from None
                time.sleep(0.02)

    def stop(self) -> None:
        """Stop the broker (a clean shutdown, so a persistent broker saves its state)."""
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM if self.kind == "mosquitto" else signal.SIGINT)
            try:
                proc.wait(timeout=_WAIT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=_WAIT_S)
        self._close_log()

    def restart(self) -> None:
        """Stop and start again on the same port."""
        self.stop()
        self.start()

    def _close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None

    def _tail(self) -> str:
        texts = []
        for p in (self.workdir / "broker.out", self.log_path):
            if p.exists():
                texts.append(p.read_text(errors="replace")[-2000:])
        return "\n".join(texts)


@pytest.fixture
def make_mqtt_broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[..., Broker]]:
    """``make_mqtt_broker(users={...})`` starts a private broker; all are stopped at the end."""
    brokers: list[Broker] = []

    def make(*, users: dict[str, str] | None = None) -> Broker:
        broker = Broker(tmp_path_factory.mktemp("broker"), users=users)
        brokers.append(broker)
        broker.start()
        return broker

    yield make
    for broker in brokers:
        broker.stop()


@pytest.fixture
def mqtt_broker(make_mqtt_broker: Callable[..., Broker]) -> Broker:
    """A running private broker accepting anonymous clients."""
    return make_mqtt_broker()


# -- a real headless browser for the web view's tests ---------------------------------------

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def _find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    return "/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None


def _say(text: str) -> None:
    """Tell the person running the tests (past pytest's capture)."""
    sys.__stderr__.write(f"\n[tests] {text}\n")
    sys.__stderr__.flush()


def _install_chromium() -> str | None:
    """Debian's chromium through apt-get, when we are root and apt-get is there."""
    apt = shutil.which("apt-get")
    if apt is None or os.geteuid() != 0:
        return None
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    # (and wait for dpkg's lock if something else installs meanwhile)
    cmd = [apt, "-o", "DPkg::Lock::Timeout=600", "install", "-y", "--no-install-recommends"]
    cmd.append("chromium")
    _say(f"chromium not found; installing it: {' '.join(cmd)}")
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    if done.returncode != 0:  # a fresh machine may have no package lists yet
        _say("apt-get install failed; running apt-get update and trying once more")
        subprocess.run([apt, "update"], env=env, capture_output=True, timeout=600)
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    if done.returncode != 0:
        _say(f"apt-get install chromium failed: {done.stderr.strip()[-500:]}")
        return None
    found = _find_chromium()
    _say(f"chromium installed at {found}")
    return found


@pytest.fixture(scope="session")
def chromium_path() -> str:
    """Path of a Chromium binary (Debian's), installed once with apt-get if missing and
    we are root; the test is skipped with the reason otherwise."""
    found = _find_chromium()
    if found is None:
        # One install for every xdist worker: the others wait for it (two apt-gets at once
        # fail on dpkg's lock, and the loser's browser tests were skipped).
        with open(Path(tempfile.gettempdir()) / "fleet-tests-chromium.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            found = _find_chromium() or _install_chromium()
    if found is None:
        pytest.skip(
            "no chromium: install Debian's package (apt-get install chromium) "
            "or run the tests as root with apt-get so that they install it"
        )
    return found


@pytest.fixture(scope="module")
def browser(chromium_path: str) -> Iterator[object]:
    """A headless Chromium driven by playwright (its own browser download is never used).

    Module scope: playwright's sync API keeps an event loop of its own, which must be
    gone before other modules' asyncio tests run.
    """
    sync_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=chromium_path, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


# -- test certificates -------------------------------------------------------------------


@dataclass(frozen=True)
class Pki:
    """A test CA, a broker certificate for IP 127.0.0.1 (only) and client certificates.

    Made with the ``openssl`` command when it is there, else with ``cryptography``.
    """

    workdir: Path
    method: str  #: ``"openssl"`` or ``"cryptography"``
    ca_cert: Path
    ca_key: Path
    server_cert: Path
    server_key: Path

    def client(self, name: str) -> tuple[Path, Path]:
        """``(cert, key)`` of a client certificate with CN ``name`` (made once)."""
        cert, key = self.workdir / f"client-{name}.crt", self.workdir / f"client-{name}.key"
        if not cert.exists():
            _issue(self, name, cert, key, server=False)
        return cert, key


_EXT = """\
[server]
basicConstraints = critical,CA:FALSE
keyUsage = critical,digitalSignature,keyEncipherment
extendedKeyUsage = serverAuth
subjectAltName = IP:127.0.0.1
[client]
basicConstraints = critical,CA:FALSE
keyUsage = critical,digitalSignature,keyEncipherment
extendedKeyUsage = clientAuth
"""


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=_WAIT_S)


def _issue(pki: Pki, cn: str, cert: Path, key: Path, *, server: bool) -> None:
    if pki.method == "openssl":
        csr = cert.with_suffix(".csr")
        _openssl(
            "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
            "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={cn}", cwd=pki.workdir,
        )  # fmt: skip
        (pki.workdir / "ext.cnf").write_text(_EXT)
        _openssl(
            "x509", "-req", "-in", str(csr), "-CA", str(pki.ca_cert), "-CAkey", str(pki.ca_key),
            "-CAcreateserial", "-days", "2", "-out", str(cert), "-extfile", "ext.cnf",
            "-extensions", "server" if server else "client", cwd=pki.workdir,
        )  # fmt: skip
        return
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    ca_key = serialization.load_pem_private_key(pki.ca_key.read_bytes(), password=None)
    ca_cert = x509.load_pem_x509_certificate(pki.ca_cert.read_bytes())
    k = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
    b = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
        .issuer_name(ca_cert.subject)
        .public_key(k.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=2))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
    )
    if server:
        san = x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))])
        b = b.add_extension(san, critical=False)
    c = b.sign(ca_key, hashes.SHA256())  # type: ignore[arg-type]
    key.write_bytes(
        k.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    cert.write_bytes(c.public_bytes(serialization.Encoding.PEM))


def make_test_pki(workdir: Path, method: str | None = None) -> Pki:
    """A fresh :class:`Pki` in ``workdir`` (``method`` None: openssl if installed)."""
    method = method or ("openssl" if shutil.which("openssl") else "cryptography")
    workdir.mkdir(parents=True, exist_ok=True)
    ca_cert, ca_key = workdir / "ca.crt", workdir / "ca.key"
    if method == "openssl":
        _openssl(
            "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
            "-keyout", str(ca_key), "-out", str(ca_cert), "-days", "2",
            "-subj", "/CN=fleet test CA", "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=workdir,
        )  # fmt: skip
    else:
        import datetime

        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        k = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "fleet test CA")])
        now = datetime.datetime.now(datetime.UTC)
        usage = x509.KeyUsage(
            digital_signature=False, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
            encipher_only=False, decipher_only=False,
        )  # fmt: skip
        c = (
            x509.CertificateBuilder()
            .subject_name(name)
            .issuer_name(name)
            .public_key(k.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=2))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(usage, critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(k.public_key()), False)
            .sign(k, hashes.SHA256())
        )
        ca_key.write_bytes(
            k.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            )
        )
        ca_cert.write_bytes(c.public_bytes(serialization.Encoding.PEM))
    pki = Pki(workdir, method, ca_cert, ca_key, workdir / "server.crt", workdir / "server.key")
    _issue(pki, "broker", pki.server_cert, pki.server_key, server=True)
    return pki


@pytest.fixture(scope="session")
def test_pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    """One test CA with a broker certificate for 127.0.0.1, for the whole session."""
    return make_test_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture
def make_pki(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Pki]:
    """``make_pki(method=None)``: another, fresh test CA (``"openssl"``/``"cryptography"``)."""
    return lambda method=None: make_test_pki(tmp_path_factory.mktemp("pki"), method)


# -- a broker with the setup of fleet broker-config ---------------------------------------


class SecureBroker(Broker):
    """mosquitto with the files of ``fleet broker-config`` (accounts, ACL, TLS listener).

    ``port`` is the plain listener (127.0.0.1), ``tls_port`` the TLS one; every client's
    id is its user name. :meth:`bus` makes a client logged in as one account.
    """

    def __init__(
        self,
        workdir: Path,
        pki: Pki,
        *,
        uavs: int = 3,
        prefix: str = "fleet",
        require_certificate: bool = False,
    ) -> None:
        if _mosquitto() is None:
            pytest.skip("needs mosquitto: amqtt, the fallback broker, has no ACLs")
        self.pki = pki
        self.uavs = uavs
        self.prefix = prefix
        self.require_certificate = require_certificate
        self.tls_port = _free_tcp_port()
        super().__init__(workdir)

    def _mosquitto_config(self) -> Path:
        from fleet_controller.transports.broker import BrokerSetup, BrokerTls, write_broker_config

        setup = BrokerSetup(
            uavs=self.uavs,
            prefix=self.prefix,
            host=self.host,
            port=self.port,
            tls=BrokerTls(
                cert_file=str(self.pki.server_cert),
                key_file=str(self.pki.server_key),
                ca_file=str(self.pki.ca_cert),
                require_certificate=self.require_certificate,
                host=self.host,
                port=self.tls_port,
            ),
            persistence_dir=str(self.workdir),
        )
        self.files = write_broker_config(setup, self.workdir / "broker-config")
        test_lines = [
            "persistence_file broker.db",
            "autosave_interval 0",
            f"log_dest file {self.log_path}",
            "log_type error",
            "log_type warning",
            "log_type notice",
            "log_type subscribe",
            "user root" if os.geteuid() == 0 else "",
        ]
        path = self.workdir / "mosquitto.conf"
        path.write_text("\n".join(x for x in test_lines if x) + "\n" + self.files.conf.read_text())
        return path

    @property
    def url(self) -> str:
        """The plain listener, no user."""
        return f"mqtt://{self.host}:{self.port}/{self.prefix}"

    def tls_url(self, user: str | None = None, host: str | None = None) -> str:
        """``mqtts://user@127.0.0.1:tls_port/prefix``."""
        who = f"{user}@" if user else ""
        return f"mqtts://{who}{host or self.host}:{self.tls_port}/{self.prefix}"

    def password_file(self, user: str) -> Path:
        """The secret file of ``user`` (mode 0600)."""
        return self.files.secrets[user]

    def password(self, user: str) -> str:
        """``user``'s password."""
        return self.password_file(user).read_text().rstrip("\n")

    def tls(self, user: str | None = None, **kw: Any) -> Any:
        """The ``MqttTls`` of a client (with ``user``'s client certificate, if required)."""
        from fleet_controller.transports.mqtt import MqttTls

        if self.require_certificate and user is not None and "cert_file" not in kw:
            cert, key = self.pki.client(user)
            kw.update(cert_file=str(cert), key_file=str(key))
        kw.setdefault("ca_file", str(self.pki.ca_cert))
        return MqttTls(**kw)

    def bus(self, user: str, *, plain: bool = False, **kw: Any) -> Any:
        """An ``MqttBus`` logged in as ``user`` (over TLS unless ``plain``)."""
        from fleet_controller.transports.mqtt import MqttBus

        kw.setdefault("password", self.password(user))
        if plain:
            return MqttBus(f"mqtt://{user}@{self.host}:{self.port}/{self.prefix}", **kw)
        kw.setdefault("tls", self.tls(user))
        return MqttBus(self.tls_url(user), **kw)


@pytest.fixture
def make_secure_broker(
    tmp_path_factory: pytest.TempPathFactory, test_pki: Pki
) -> Iterator[Callable[..., SecureBroker]]:
    """``make_secure_broker(uavs=3, require_certificate=False)``: a running SecureBroker."""
    brokers: list[SecureBroker] = []

    def make(**kw: Any) -> SecureBroker:
        broker = SecureBroker(tmp_path_factory.mktemp("secure-broker"), test_pki, **kw)
        brokers.append(broker)
        broker.start()
        return broker

    yield make
    for broker in brokers:
        broker.stop()
