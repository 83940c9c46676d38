"""Root test fixtures: a private MQTT broker on 127.0.0.1 that a test can stop and restart.

``mqtt_broker`` is ``mosquitto`` with a generated configuration when it is on PATH (or in
/usr/sbin), else the pure-Python amqtt broker in a subprocess. Set
``FLEET_TEST_BROKER=amqtt`` to force the fallback. The system broker on port 1883 is
never used: each broker listens on a free port of its own.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from pathlib import Path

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

    def url_for(self, username: str, password: str, prefix: str = "fleet") -> str:
        """A URL with credentials and a topic prefix."""
        return f"mqtt://{username}:{password}@{self.host}:{self.port}/{prefix}"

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
