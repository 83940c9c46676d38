"""Each UAV speaks only for itself on the broker: accounts, ACL, client ids, TLS, secrets.

Against a real mosquitto started with the files of ``fleet broker-config`` (see
``SecureBroker`` in conftest): a TLS listener with certificates the test makes, one account
per UAV. amqtt, the fallback broker of the other tests, has no ACLs, so these tests skip
without mosquitto. The last two run ``fleet fc`` and ``fleet agent`` processes over TLS,
one of them with their broker connections cut again and again by a :class:`TcpCutter`.

Timeouts here only stop a hang; no assertion depends on how fast something happened.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import shutil
import signal
import ssl
import stat
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import aiomqtt
import numpy as np
import pytest
import pytest_asyncio

import mav_sim
from fleet_controller.cli import main
from fleet_controller.core.config import SimConfig
from fleet_controller.core.errors import BusError, ConfigError
from fleet_controller.core.messages import (
    Award,
    Bid,
    DeliveryReport,
    Message,
    OrderRejected,
    OrderRequest,
    TaskAnnouncement,
    UavStatus,
)
from fleet_controller.runtime.live import free_udp_base_port
from fleet_controller.runtime.split import agent_client_id, fc_client_id
from fleet_controller.sim import fleet_soh, order_schedule
from fleet_controller.testing import TcpCutter
from fleet_controller.transports.broker import (
    BrokerSetup,
    acl_rules,
    acl_text,
    agent_username,
    fc_username,
    monitor_username,
    mosquitto_password_hash,
    orders_username,
    verify_mosquitto_password,
    write_broker_config,
)
from fleet_controller.transports.bus import topic_for
from fleet_controller.transports.mqtt import (
    PASSWORD_ENV,
    MqttBus,
    MqttTls,
    load_mqtt_password,
    parse_mqtt_url,
)
from fleet_controller.transports.store import OrderStore

if TYPE_CHECKING:
    from conftest import Broker, Pki, SecureBroker

P = "fleet"
FC, ORDERS, MONITOR = fc_username(P), orders_username(P), monitor_username(P)
UAV = [agent_username(P, i) for i in range(4)]
_WAIT_S = 30.0  # only against hangs


async def _take(sub: Any, n: int) -> list[Message]:
    got: list[Message] = []
    async with asyncio.timeout(_WAIT_S):
        async for msg in sub:
            got.append(msg)
            if len(got) == n:
                break
    return got


def _samples(uav: int) -> list[Message]:
    """One message of every type, those of a UAV for ``uav``."""
    return [
        Bid(task_id=7, uav_id=uav, value=0.5, soc_percent=80.0),
        DeliveryReport(order_id=1, uav_id=uav, outcome="delivered", time_s=10.0),
        UavStatus(uav_id=uav, state="wait", available=True, soc_percent=90.0),
        TaskAnnouncement(task_id=7, order_id=1, distance_m=1000.0, mass_kg=1.0, time_s=5.0),
        Award(task_id=7, order_id=1, uav_id=uav, distance_m=1000.0, mass_kg=1.0),
        OrderRequest(distance_m=1000.0, mass_kg=1.0, request_id="r1"),
        OrderRejected(reason="test", request={}, request_id="r1"),
    ]


# -- files: hashes, ACL, modes -------------------------------------------------------------


def test_password_hash_is_mosquittos_format() -> None:
    h = mosquitto_password_hash("s3cret", salt=b"0123456789ab")
    assert h.startswith("$7$101$MDEyMzQ1Njc4OWFi$")  # base64 of the salt
    assert verify_mosquitto_password("s3cret", h)
    assert not verify_mosquitto_password("s3creT", h)
    assert mosquitto_password_hash("s3cret") != mosquitto_password_hash("s3cret")  # salted
    with pytest.raises(ConfigError, match=r"\$7\$"):
        verify_mosquitto_password("x", "$6$abc$def")


@pytest.mark.skipif(shutil.which("mosquitto_passwd") is None, reason="needs mosquitto_passwd")
def test_our_verifier_reads_what_mosquitto_passwd_writes(tmp_path: Path) -> None:
    f = tmp_path / "passwd"
    subprocess.run(["mosquitto_passwd", "-c", "-b", str(f), "alice", "pa:ss w0rd"], check=True)
    user, _, encoded = f.read_text().strip().partition(":")
    assert user == "alice" and encoded.startswith("$7$")
    assert verify_mosquitto_password("pa:ss w0rd", encoded)
    assert not verify_mosquitto_password("pa:ss w0rD", encoded)


def _writers_and_readers(prefix: str, uavs: int, topic: str) -> tuple[set[str], set[str]]:
    """Who the ACL lets publish / receive ``topic`` (MQTT filter matching, as mosquitto)."""

    def matches(flt: str, t: str) -> bool:
        f_levels, t_levels = flt.split("/"), t.split("/")
        for i, f in enumerate(f_levels):
            if f == "#":
                return True
            if i >= len(t_levels) or (f != "+" and f != t_levels[i]):
                return False
        return len(f_levels) == len(t_levels)

    writers, readers = set(), set()
    for user, rules in acl_rules(prefix, uavs, ("shop",)).items():
        for r in rules:
            if matches(r.topic, topic):
                (writers if r.access == "write" else readers).add(user)
    return writers, readers


@pytest.mark.parametrize("prefix", ["fleet", "depot/north"])
def test_acl_grants_each_topic_to_its_one_speaker(prefix: str) -> None:
    fc, monitor = fc_username(prefix), monitor_username(prefix)
    orders = {orders_username(prefix), orders_username(prefix, "shop")}
    for uav in range(3):
        agent = agent_username(prefix, uav)
        others = {agent_username(prefix, u) for u in range(3)}
        for msg in _samples(uav):
            writers, readers = _writers_and_readers(prefix, 3, topic_for(msg, prefix))
            if isinstance(msg, Bid | DeliveryReport | UavStatus):
                assert writers == {agent}, msg
                assert readers == {fc, monitor}, msg
            elif isinstance(msg, TaskAnnouncement):
                assert writers == {fc}, msg
                # the FC hears its own: another FC's announcements on the prefix are noticed
                assert readers == others | {monitor, fc}, msg
            elif isinstance(msg, Award):
                assert writers == {fc}, msg
                assert readers == others | {monitor}, msg
            elif isinstance(msg, OrderRequest):
                assert writers == orders, msg
                assert readers == {fc, monitor}, msg
            else:
                assert writers == {fc}, msg
                assert readers == orders | {monitor}, msg
    text = acl_text(prefix, 3)
    assert "pattern" not in text and "\ntopic readwrite" not in text
    rules = [line.split() for line in text.splitlines() if line.startswith("topic")]
    assert rules and all(len(r) == 3 for r in rules)  # mosquitto takes no trailing comment


def test_client_ids_are_the_user_names() -> None:
    for prefix in ("fleet", "depot/north"):
        assert fc_client_id(prefix) == fc_username(prefix)
        assert agent_client_id(prefix, 4) == agent_username(prefix, 4)
    assert fc_username("depot/north") == "depot-north-fc"


def test_broker_config_command_writes_private_files(tmp_path: Path, capsys: Any) -> None:
    out = tmp_path / "broker"
    argv = ["broker-config", "--uavs", "2", "--out", str(out), "--json"]
    assert main([*argv, "--submitter", "shop"]) == 0
    first = json.loads(capsys.readouterr().out)
    accounts = first["accounts"]
    assert list(accounts) == [FC, ORDERS, orders_username(P, "shop"), MONITOR, UAV[0], UAV[1]]
    assert stat.S_IMODE((out / "secrets").stat().st_mode) == 0o700
    assert stat.S_IMODE((out / "passwd").stat().st_mode) == 0o640
    passwd = dict(line.split(":", 1) for line in (out / "passwd").read_text().splitlines())
    for user, info in accounts.items():
        f = Path(info["password_file"])
        assert stat.S_IMODE(f.stat().st_mode) == 0o600
        pw = load_mqtt_password(f)
        assert pw is not None and len(pw) >= 32
        assert verify_mosquitto_password(pw, passwd[user])
        assert pw not in json.dumps(first)
    conf = (out / "fleet.conf").read_text()
    for line in (
        "allow_anonymous false",
        "use_username_as_clientid true",
        "listener 1883 127.0.0.1",
    ):
        assert line in conf
    assert f"password_file {out.resolve()}/passwd" in conf
    assert "certfile" not in conf

    # again with one more UAV: the passwords are kept, the new account gets one
    old = {u: Path(i["password_file"]).read_text() for u, i in accounts.items()}
    assert main(["broker-config", "--uavs", "3", "--out", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)["accounts"]
    assert [u for u, i in again.items() if i["new"]] == [UAV[2]]
    for user, text in old.items():
        if user in again:
            assert Path(again[user]["password_file"]).read_text() == text
    assert main(["broker-config", "--uavs", "3", "--out", str(out), "--new-passwords"]) == 0
    printed = capsys.readouterr().out
    assert Path(again[FC]["password_file"]).read_text() != old[FC]
    assert "(password kept)" not in printed and FC in printed


@pytest.mark.parametrize(
    ("extra", "word"),
    [
        (["--prefix", "a b"], "a b"),
        (["--tls-cert", "c.pem"], "--tls-key"),
        (["--tls-cert", "c", "--tls-key", "k", "--require-certificate"], "CA file"),
        (["--port", "0"], "port"),
        (["--uavs", "0"], "UAVs"),
        (["--no-plain"], "no listener"),
        (["--submitter", "a:b"], "a:b"),
    ],
)
def test_broker_config_bad_input_exits_2(tmp_path: Path, capsys: Any, extra: list, word: str):
    assert main(["broker-config", "--uavs", "2", "--out", str(tmp_path), *extra]) == 2
    assert word in capsys.readouterr().err


def test_tls_listener_lines(tmp_path: Path) -> None:
    from fleet_controller.transports.broker import BrokerTls

    tls = BrokerTls(cert_file="/c.pem", key_file="/k.pem", ca_file="/ca.pem", host="10.0.0.2",
                    require_certificate=True)  # fmt: skip
    files = write_broker_config(BrokerSetup(uavs=1, host=None, tls=tls), tmp_path)
    conf = files.conf.read_text()
    assert "listener 1883" not in conf
    tail = conf[conf.index("listener 8883 10.0.0.2") :].splitlines()
    assert tail[1:] == [
        "# the client id is the user name: no one can take over another account's",
        "# session (a client id that differs is replaced, not refused)",
        "use_username_as_clientid true",
        "certfile /c.pem",
        "keyfile /k.pem",
        "cafile /ca.pem",
        "require_certificate true",
    ]


# -- secrets never in argv, never shown -----------------------------------------------------


def test_a_url_with_a_password_is_refused_and_says_how_to_pass_it() -> None:
    with pytest.raises(ConfigError) as info:
        parse_mqtt_url("mqtts://fleet-fc:hunter2@broker.local/fleet")
    text = str(info.value)
    assert "hunter2" not in text
    assert "--mqtt-password-file" in text and PASSWORD_ENV in text
    assert "mqtts://fleet-fc:***@broker.local/fleet" in text
    with pytest.raises(ConfigError, match="password"):
        MqttBus("mqtt://u:@127.0.0.1")  # an empty password is a password too


def test_load_mqtt_password(tmp_path: Path, caplog: Any) -> None:
    f = tmp_path / "pw"
    f.write_text("s3cret\n")
    f.chmod(0o600)
    env = {PASSWORD_ENV: "from-env"}
    assert load_mqtt_password(f, environ=env) == "s3cret"  # the file wins
    assert load_mqtt_password(None, environ=env) == "from-env"
    assert load_mqtt_password(None, environ={}) is None
    assert load_mqtt_password(None, environ={PASSWORD_ENV: ""}) is None
    assert not caplog.records
    f.chmod(0o644)
    with caplog.at_level(logging.WARNING):
        assert load_mqtt_password(f) == "s3cret"
    assert "chmod 600" in caplog.text and "s3cret" not in caplog.text
    for content, word in ((b"", "empty"), (b"a\nb\n", "more than one line"), (b"\xff", "UTF-8")):
        f.write_bytes(content)
        with pytest.raises(ConfigError, match=word) as info:
            load_mqtt_password(f)
        assert str(f) in str(info.value)
    with pytest.raises(ConfigError, match="cannot read"):
        load_mqtt_password(tmp_path / "missing")


def test_password_needs_a_user_and_tls_needs_mqtts() -> None:
    with pytest.raises(ConfigError, match="user name"):
        MqttBus("mqtt://127.0.0.1", password="x")
    with pytest.raises(ConfigError, match="mqtts://"):
        MqttBus("mqtt://u@127.0.0.1", tls=MqttTls())
    assert MqttBus("127.0.0.1", tls=MqttTls()).url == "mqtts://127.0.0.1:8883/fleet"
    with pytest.raises(ConfigError, match="/nonexistent/ca"):
        MqttBus("mqtts://u@127.0.0.1", tls=MqttTls(ca_file="/nonexistent/ca.pem"))


def test_a_clear_text_password_to_another_host_is_warned(caplog: Any) -> None:
    with caplog.at_level(logging.WARNING):
        MqttBus("mqtt://u@127.0.0.1", password="s3cret")
        assert not caplog.records
        MqttBus("mqtt://u@192.0.2.1", password="s3cret")
        MqttBus("mqtts://u@192.0.2.1", password="s3cret")
    assert len(caplog.records) == 1 and "clear text" in caplog.text
    assert "s3cret" not in caplog.text


@pytest.mark.parametrize(
    ("argv", "env", "word"),
    [
        (["--mqtt", "mqtt://fleet-fc:hunter2@127.0.0.1:1/fleet"], {}, "--mqtt-password-file"),
        (["--mqtt", "mqtt://127.0.0.1:1/fleet"], {PASSWORD_ENV: "hunter2"}, "no user"),
        (["--mqtt", "mqtt://u@127.0.0.1:1", "--mqtt-password-file", "/no/pw"], {}, "/no/pw"),
        (["--mqtt", "mqtt://127.0.0.1:1", "--mqtt-ca-file", "ca.pem"], {}, "mqtts://"),
        (["--mqtt", "mqtts://127.0.0.1:1", "--mqtt-ca-file", "/no/ca"], {}, "/no/ca"),
        (["--mqtt", "mqtt://fleet-agent-1@127.0.0.1:1/fleet"], {}, "not the account of the FC"),
    ],
)  # fmt: skip
def test_fc_refuses_bad_credentials_options(
    argv: list, env: dict, word: str, capsys: Any, monkeypatch: Any
) -> None:
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert main(["fc", *argv]) == 2
    err = capsys.readouterr().err
    assert word in err and "hunter2" not in err


def test_agent_refuses_another_uavs_account(capsys: Any) -> None:
    base = ["agent", "--uavs", "3", "--mavlink", "udpin:127.0.0.1:1"]
    url = "mqtt://fleet-agent-2@127.0.0.1:1/fleet"
    assert main([*base, "--uav-id", "1", "--mqtt", url]) == 2
    assert "lets only 'fleet-agent-1' publish" in capsys.readouterr().err
    assert main([*base, "--uav-id", "1", "--mqtt", "mqtt://fleet-fc@127.0.0.1:1/fleet"]) == 2


# -- against mosquitto ----------------------------------------------------------------------


@pytest.mark.network
@pytest.mark.asyncio
async def test_wrong_password_unknown_user_and_anonymous_are_refused(
    make_secure_broker: Callable[..., SecureBroker], caplog: Any
) -> None:
    broker = make_secure_broker(uavs=2)
    good = broker.password(UAV[1])
    caplog.set_level(logging.DEBUG)
    async with broker.bus(UAV[1]) as bus:  # the generated hash is accepted by mosquitto
        assert bus.connected
    async with broker.bus(UAV[1], plain=True) as bus:
        assert bus.connected
    for kw in (
        {"password": broker.password(UAV[0])},  # another account's password
        {"password": good + "x"},
    ):
        with pytest.raises(BusError, match=f"refused the credentials of user '{UAV[1]}'") as e:
            async with broker.bus(UAV[1], **kw):
                pass  # pragma: no cover
        assert good not in str(e.value)
    with pytest.raises(BusError, match="refused the credentials of user 'nobody'"):
        async with MqttBus(broker.tls_url("nobody"), password=good, tls=broker.tls()):
            pass  # pragma: no cover
    with pytest.raises(BusError, match="refused the credentials of user None"):
        async with MqttBus(broker.tls_url(), tls=broker.tls()):
            pass  # pragma: no cover
    assert good not in caplog.text  # nothing logged (paho's debug lines included) shows it


@pytest.mark.network
@pytest.mark.asyncio
async def test_a_uav_cannot_speak_for_another_uav_or_the_fc(
    make_secure_broker: Callable[..., SecureBroker],
) -> None:
    """UAV 2's account publishes as UAV 3, as the FC and as the orders account: the broker
    acknowledges and drops every one (subscribers as the FC, UAV 3 and the monitor never
    receive them); what it then sends as itself on the same connection arrives."""
    broker = make_secure_broker(uavs=4)
    async with (
        broker.bus(FC, client_id=FC, persistent_session=True) as fc,
        broker.bus(UAV[3]) as uav3,
        broker.bus(MONITOR) as monitor,
        fc.subscribe(Bid, DeliveryReport, UavStatus, OrderRequest) as fc_sub,
        uav3.subscribe(TaskAnnouncement, Award) as uav3_sub,
        monitor.subscribe() as all_sub,
    ):
        # UAV 3's payload on UAV 2's own topic: the broker lets it through, the receiving
        # buses drop it (its uav_id is not the topic's)
        async with aiomqtt.Client(
            broker.host, broker.tls_port, username=UAV[2], password=broker.password(UAV[2]),
            tls_context=broker.tls().context(),
        ) as raw:  # fmt: skip
            body = json.dumps(Bid(task_id=9, uav_id=3, value=0.9, soc_percent=8.0).to_dict())
            await raw.publish(f"{P}/uav/2/bid", body.encode(), qos=1)
        forged = [m for m in _samples(3) if not isinstance(m, OrderRejected)]
        forged.append(OrderRejected(reason="forged", request={}, request_id="r1"))
        mine = [m for m in _samples(2) if isinstance(m, Bid | DeliveryReport | UavStatus)]
        async with broker.bus(UAV[2]) as uav2:
            # as UAV 3 (bid, report, status), as the FC (task, award, rejection) and an
            # order, which only order accounts may submit; then as itself
            for msg in [*forged, *mine]:
                await uav2.publish(msg)
            await uav2.flush(timeout_s=_WAIT_S)
            # one connection, every message acknowledged by the broker, in order
            assert (uav2.stats.connects, uav2.stats.disconnects) == (1, 0)
            assert uav2.stats.sent == len(forged) + len(mine)
        assert await _take(fc_sub, 3) == mine
        # the FC's own messages reach UAV 3: its subscription works, it just got no forgery
        task, award = _samples(3)[3], _samples(3)[4]
        await fc.publish(task)
        await fc.publish(award)
        assert await _take(uav3_sub, 2) == [task, award]
        assert await _take(all_sub, 5) == [*mine, task, award]
        assert fc.stats.decode_errors == monitor.stats.decode_errors == 1  # the raw one


@pytest.mark.network
@pytest.mark.asyncio
async def test_a_uav_cannot_read_other_uavs_or_the_orders(
    make_secure_broker: Callable[..., SecureBroker],
) -> None:
    broker = make_secure_broker(uavs=4)
    async with (
        broker.bus(UAV[3]) as uav3,
        broker.bus(ORDERS) as orders,
        broker.bus(FC) as fc,
        fc.subscribe(Bid, OrderRequest) as fc_sub,
        aiomqtt.Client(
            broker.host, broker.tls_port, username=UAV[2], password=broker.password(UAV[2]),
            tls_context=broker.tls().context(),
        ) as spy,
    ):  # fmt: skip
        for flt in (f"{P}/uav/3/#", f"{P}/uav/+/bid", f"{P}/orders/#", f"{P}/#", "#"):
            await spy.subscribe(flt, qos=1)  # mosquitto 2.0 grants it, then filters delivery
        bid3 = Bid(task_id=1, uav_id=3, value=0.3, soc_percent=80.0)
        order = OrderRequest(distance_m=1500.0, mass_kg=1.0, request_id="secret-shop-order")
        await uav3.publish(bid3)
        await orders.publish(order)
        assert await _take(fc_sub, 2) == [bid3, order]  # they were published
        task = TaskAnnouncement(task_id=1, order_id=1, distance_m=1.0, mass_kg=1.0, time_s=0.0)
        await fc.publish(task)  # what UAV 2 may read, published last
        async with asyncio.timeout(_WAIT_S):
            async for m in spy.messages:
                assert m.topic.value == f"{P}/fc/task", m.topic.value  # nothing before it
                break


@pytest.mark.network
@pytest.mark.asyncio
async def test_the_fcs_client_id_under_another_user_does_not_take_its_session(
    make_secure_broker: Callable[..., SecureBroker],
) -> None:
    broker = make_secure_broker(uavs=3)
    fc = broker.bus(FC, client_id=FC, persistent_session=True)
    async with fc, fc.subscribe(Bid) as bids, broker.bus(UAV[1]) as uav1:
        # an intruder with UAV 2's account and the FC's client id, persistent session
        intruder = broker.bus(UAV[2], client_id=FC, persistent_session=True)
        async with intruder:
            await uav1.publish(Bid(task_id=1, uav_id=1, value=0.1, soc_percent=80.0))
            assert await _take(bids, 1) == [Bid(task_id=1, uav_id=1, value=0.1, soc_percent=80.0)]
            assert (fc.stats.connects, fc.stats.disconnects) == (1, 0)  # not kicked off
            assert intruder.connected
    # the FC away: what is queued for its session stays queued for it, even when a
    # client that may read every topic connects with its client id and clean_session off
    async with broker.bus(UAV[1]) as uav1:
        await uav1.publish(Bid(task_id=2, uav_id=1, value=0.2, soc_percent=80.0))
        await uav1.flush(timeout_s=_WAIT_S)
    marker = Bid(task_id=3, uav_id=1, value=0.3, soc_percent=80.0)
    async with aiomqtt.Client(
        broker.host, broker.tls_port, username=MONITOR, password=broker.password(MONITOR),
        identifier=FC, clean_session=False, tls_context=broker.tls().context(),
    ) as raw:  # fmt: skip
        await raw.subscribe(f"{P}/uav/+/bid", qos=1)
        async with broker.bus(UAV[1]) as uav1:
            await uav1.publish(marker)
        async with asyncio.timeout(_WAIT_S):
            async for m in raw.messages:  # the FC's queued bid would have come first
                assert json.loads(m.payload)["task_id"] == 3
                break
    fc2 = broker.bus(FC, client_id=FC, persistent_session=True)
    async with fc2, fc2.subscribe(Bid) as bids2:
        got = await _take(bids2, 2)
    assert got == [Bid(task_id=2, uav_id=1, value=0.2, soc_percent=80.0), marker]


@pytest.mark.network
@pytest.mark.asyncio
async def test_without_the_setup_a_client_id_takes_the_fc_off(
    make_mqtt_broker: Callable[..., Broker],
) -> None:
    """The control of the test above: a broker with passwords but without
    ``use_username_as_clientid`` lets any account kick the FC off with its client id."""
    broker = make_mqtt_broker(users={"fc": "a", "uav-2": "b"})
    if broker.kind != "mosquitto":
        pytest.skip("needs mosquitto")
    fc = MqttBus(broker.url_for("fc"), password="a", client_id="fleet-fc", persistent_session=True)
    async with fc:
        intruder = MqttBus(broker.url_for("uav-2"), password="b", client_id="fleet-fc")
        async with intruder:
            async with asyncio.timeout(_WAIT_S):
                while fc.stats.disconnects == 0:
                    await asyncio.sleep(0.01)


@pytest.mark.network
@pytest.mark.asyncio
async def test_tls_verifies_the_broker_and_requires_client_certificates(
    make_secure_broker: Callable[..., SecureBroker], test_pki: Pki, make_pki: Callable[..., Pki]
) -> None:
    broker = make_secure_broker(uavs=1, require_certificate=True)
    pw = broker.password(FC)
    async with broker.bus(FC) as bus:  # with its client certificate
        assert bus.url.startswith("mqtts://")
    with pytest.raises(BusError, match="could not connect"):
        async with broker.bus(FC, tls=MqttTls(ca_file=str(test_pki.ca_cert)), connect_timeout_s=2):
            pass  # pragma: no cover - no client certificate: the handshake fails
    other = make_pki()
    with pytest.raises(BusError, match="does not verify") as info:
        async with broker.bus(FC, tls=broker.tls(FC, ca_file=str(other.ca_cert))):
            pass  # pragma: no cover - a CA that did not sign the broker's certificate
    assert pw not in str(info.value)
    # the broker's certificate is for 127.0.0.1 only: "localhost" is the wrong name
    url = broker.tls_url(FC, host="localhost")
    with pytest.raises(BusError, match=r"does not verify.*host name check on"):
        async with MqttBus(url, password=pw, tls=broker.tls(FC)):
            pass  # pragma: no cover
    async with MqttBus(url, password=pw, tls=broker.tls(FC, verify_hostname=False)) as bus:
        assert bus.connected


@pytest.mark.parametrize("method", ["openssl", "cryptography"])
@pytest.mark.asyncio
async def test_both_ways_of_making_test_certificates_verify(
    make_pki: Callable[..., Pki], method: str
) -> None:
    if method == "openssl" and shutil.which("openssl") is None:
        pytest.skip("no openssl command")
    if method == "cryptography":
        pytest.importorskip("cryptography")
    pki = make_pki(method)
    cert, key = pki.client("alice")
    server = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH, cafile=str(pki.ca_cert))
    server.load_cert_chain(str(pki.server_cert), str(pki.server_key))
    server.verify_mode = ssl.CERT_REQUIRED
    client = MqttTls(ca_file=str(pki.ca_cert), cert_file=str(cert), key_file=str(key)).context()
    peer: list[Any] = []

    async def serve(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        peer.append(w.get_extra_info("peercert"))
        w.close()

    srv = await asyncio.start_server(serve, "127.0.0.1", 0, ssl=server)
    port = srv.sockets[0].getsockname()[1]
    async with srv:
        _, w = await asyncio.open_connection("127.0.0.1", port, ssl=client)
        await w.drain()
        await asyncio.sleep(0)
        w.close()
        with contextlib.suppress(ConnectionError, ssl.SSLError):
            await w.wait_closed()
        async with asyncio.timeout(_WAIT_S):
            while not peer:
                await asyncio.sleep(0.01)
    assert dict(x[0] for x in peer[0]["subject"])["commonName"] == "alice"


# -- the connection cutter -------------------------------------------------------------------


@pytest.mark.network
@pytest.mark.asyncio
async def test_cutter_cuts_and_the_bus_comes_back_without_losing_messages(
    make_secure_broker: Callable[..., SecureBroker],
) -> None:
    broker = make_secure_broker(uavs=1)
    async with (
        TcpCutter(broker.host, broker.tls_port) as cutter,
        broker.bus(FC, client_id=FC, persistent_session=True) as fc,
        fc.subscribe(OrderRequest) as sub,
    ):
        url = f"mqtts://{ORDERS}@{cutter.host}:{cutter.port}/{P}"
        from fleet_controller.transports.mqtt import Backoff

        sender = MqttBus(url, password=broker.password(ORDERS), tls=broker.tls(),
                         backoff=Backoff(initial_s=0.01, max_s=0.1))  # fmt: skip
        async with sender:
            sent = [OrderRequest(distance_m=1000.0 + i, mass_kg=1.0, request_id=f"o{i}")
                    for i in range(300)]  # fmt: skip
            for i, msg in enumerate(sent):
                await sender.publish(msg)
                if i in (50, 150):
                    async with asyncio.timeout(_WAIT_S):  # connected (again) before a cut
                        while sender.stats.connects < (1 if i == 50 else 2):
                            await asyncio.sleep(0.01)
                    assert await cutter.cut() == 1
                if i == 150:
                    cutter.refuse = True
                    await asyncio.sleep(0.3)
                    cutter.refuse = False
            await sender.flush(timeout_s=_WAIT_S)
            got: set[str] = set()
            async with asyncio.timeout(_WAIT_S):
                async for m in sub:
                    got.add(m.request_id)  # type: ignore[attr-defined]
                    if len(got) == len(sent):
                        break
            assert sender.stats.disconnects == 2
        assert cutter.cuts == 2 and cutter.accepted >= 3 and cutter.refused >= 1


# -- whole runs: fleet fc + fleet agent over TLS, per-UAV accounts ----------------------------

UAVS = 2
SPEEDUP = 400.0
HOURS = 2.0
SEED = 7
TAU_MIN = 6.0
HANG_S = 180.0
EXPERIMENT = ["--uavs", str(UAVS), "--seed", str(SEED), "--tau", str(TAU_MIN)]


def _sim() -> SimConfig:
    return SimConfig.from_mapping(
        {"uavs": UAVS, "seed": SEED, "tau_min": TAU_MIN, "weeks": HOURS / 168.0}
    )


class Procs:
    """Child processes of one test; each its own environment; all stopped at the end."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def spawn(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> Any:
        full_env = {k: v for k, v in os.environ.items() if k != PASSWORD_ENV}
        full_env.update(PYTHONUNBUFFERED="1", **(env or {}))
        with (
            (self.workdir / f"{name}.out").open("ab") as out,
            (self.workdir / f"{name}.err").open("ab") as err,
        ):
            p = subprocess.Popen(
                [sys.executable, "-m", "fleet_controller.cli", *argv],
                stdout=out,
                stderr=err,
                env=full_env,
            )
        self.procs[name] = p
        return p

    def text(self, name: str) -> str:
        return "".join(
            (self.workdir / f"{name}.{ext}").read_text(errors="replace")
            for ext in ("out", "err")
            if (self.workdir / f"{name}.{ext}").exists()
        )

    async def wait(self, name: str) -> int:
        p = self.procs[name]
        deadline = time.monotonic() + HANG_S
        while p.poll() is None:
            if time.monotonic() > deadline:
                raise AssertionError(f"hang: {name} did not exit: {self.text(name)[-3000:]}")
            await asyncio.sleep(0.1)
        return p.returncode

    async def wait_ready(self, name: str) -> None:
        deadline = time.monotonic() + HANG_S
        while ": ready on " not in self.text(name):
            if self.procs[name].poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"{name} never got ready: {self.text(name)[-3000:]}")
            await asyncio.sleep(0.1)

    async def stop_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 60.0
        for p in self.procs.values():
            while p.poll() is None and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)

    def result(self, name: str) -> dict[str, Any]:
        lines = (self.workdir / f"{name}.out").read_text().strip().splitlines()
        assert lines, self.text(name)
        return json.loads(lines[-1])


@pytest_asyncio.fixture
async def procs(tmp_path: Path) -> AsyncIterator[Procs]:
    ps = Procs(tmp_path)
    try:
        yield ps
    finally:
        await ps.stop_all()


@contextlib.asynccontextmanager
async def emulated_fleet() -> AsyncIterator[mav_sim.EmulatedFleet]:
    sim = _sim()
    cfg = mav_sim.EmulatorConfig(
        n_vehicles=UAVS,
        base_port=free_udp_base_port(UAVS),
        speedup=SPEEDUP,
        seed=SEED,
        soh=tuple(float(s) for s in fleet_soh(sim)[:UAVS]),
        energy=sim.energy,
    )
    async with mav_sim.EmulatedFleet(cfg) as fleet:
        yield fleet


class Monitor:
    """The read-only account, recording every message of the fleet."""

    def __init__(self, bus: MqttBus) -> None:
        self.bus = bus
        self.messages: list[Message] = []
        self._task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> Monitor:
        await self.bus.__aenter__()
        ready = asyncio.Event()

        async def listen() -> None:
            async with self.bus.subscribe() as sub:
                ready.set()
                async for msg in sub:
                    self.messages.append(msg)

        self._task = asyncio.create_task(listen())
        await ready.wait()
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        await self.bus.__aexit__(None, None, None)

    def reports(self, outcome: str | None = None) -> list[DeliveryReport]:
        return [
            m
            for m in self.messages
            if isinstance(m, DeliveryReport) and (outcome is None or m.outcome == outcome)
        ]

    async def wait_for(
        self, pred: Callable[[], bool], what: str, unless: subprocess.Popen[bytes] | None = None
    ) -> None:
        """Wait for ``pred``; fail if process ``unless`` exits first."""
        deadline = time.monotonic() + HANG_S
        while not pred():
            if unless is not None and unless.poll() is not None:
                raise AssertionError(f"{unless.args[3]} exited while waiting for {what}")
            if time.monotonic() > deadline:
                raise AssertionError(f"hang: waiting for {what}")
            await asyncio.sleep(0.1)


def _tls_args(broker: SecureBroker, user: str) -> list[str]:
    args = ["--mqtt-ca-file", str(broker.pki.ca_cert)]
    if broker.require_certificate:
        cert, key = broker.pki.client(user)
        args += ["--mqtt-cert", str(cert), "--mqtt-key", str(key)]
    return args


def _start_run(
    procs: Procs,
    broker: SecureBroker,
    fleet: mav_sim.EmulatedFleet,
    store: Path,
    *,
    fc_port: int | None = None,
    agent_ports: dict[int, int] | None = None,
) -> None:
    """``fleet fc`` (password from a file) and one ``fleet agent`` per UAV (from the
    environment), all over TLS; a port given is where that client connects instead."""
    fc_url = f"mqtts://{FC}@127.0.0.1:{fc_port or broker.tls_port}/{P}"
    procs.spawn(
        "fc",
        ["fc", "--mqtt", fc_url, "--mqtt-password-file", str(broker.password_file(FC)),
         *_tls_args(broker, FC), "--store", str(store), "--speedup", str(SPEEDUP),
         "--hours", str(HOURS), "--json", *EXPERIMENT],
    )  # fmt: skip
    for i, ep in enumerate(fleet.endpoints):
        port = (agent_ports or {}).get(i, broker.tls_port)
        procs.spawn(
            f"agent{i}",
            ["agent", "--uav-id", str(i), "--mavlink", ep.pymavlink_url,
             "--mqtt", f"mqtts://{UAV[i]}@127.0.0.1:{port}/{P}", *_tls_args(broker, UAV[i]),
             "--speedup", str(SPEEDUP), "--hours", str(HOURS), *EXPERIMENT],
            env={PASSWORD_ENV: broker.password(UAV[i])},
        )  # fmt: skip


def _check_accounting(procs: Procs, store: Path, monitor: Monitor) -> dict[str, Any]:
    """Every seeded order once, none delivered twice; what each agent did is what the FC
    recorded; every vehicle on the ground."""
    m = procs.result("fc")
    assert m["stopped_early"] is False
    for u in m["uavs"]:
        agent = procs.result(f"agent{u['uav_id']}")
        assert (agent["delivered"], agent["aborted"]) == (u["delivered"], u["aborted"]), m
        assert agent["airborne_at_end"] == []
    with OrderStore(store) as st:
        orders = st.load()
    arrival = order_schedule(_sim())[0]
    expected = set(np.flatnonzero(arrival <= HOURS * 3600).tolist())
    generated = [s.order.order_id for s in orders if s.source == "generated"]
    assert sorted(generated) == sorted(expected), "lost or duplicated seeded orders"
    for s in orders:
        holder, delivered = None, 0
        for _, event, uav in s.history:
            if event == "allocated":
                assert holder is None and delivered == 0, s.history
                holder = uav
            elif event in ("returned", "released", "lost"):
                holder = None
            elif event == "delivered":
                assert holder == uav, s.history
                delivered += 1
                holder = None
        assert delivered <= 1, s.history
        assert (s.status == "delivered") == (delivered == 1), s
    assert m["orders"] == len(orders) == m["delivered"] + m["pending"]
    assert sum(u["delivered"] for u in m["uavs"]) == m["delivered"] > 0
    by_order: dict[int, set[int]] = {}
    for r in monitor.reports("delivered"):
        by_order.setdefault(r.order_id, set()).add(r.uav_id)
    assert all(len(u) == 1 for u in by_order.values()), by_order
    return m


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.asyncio
async def test_split_run_over_tls_with_an_account_per_uav(
    make_secure_broker: Callable[..., SecureBroker], procs: Procs, tmp_path: Path
) -> None:
    broker = make_secure_broker(uavs=UAVS, require_certificate=True)
    store = tmp_path / "fc.sqlite"
    secrets = {u: broker.password(u) for u in (FC, *UAV[:UAVS])}
    async with (
        emulated_fleet() as fleet,
        Monitor(broker.bus(MONITOR, client_id=MONITOR, persistent_session=True)) as monitor,
        broker.bus(ORDERS) as orders,
    ):
        _start_run(procs, broker, fleet, store)
        await procs.wait_ready("fc")
        for name in ("fc", "agent0", "agent1"):  # no password on any command line
            cmdline = Path(f"/proc/{procs.procs[name].pid}/cmdline").read_bytes()
            assert not any(pw.encode() in cmdline for pw in secrets.values()), name
        for i in range(2):
            await orders.publish(
                OrderRequest(distance_m=1200.0, mass_kg=1.0, request_id=f"shop-{i}")
            )
        await orders.flush(timeout_s=_WAIT_S)
        assert await procs.wait("fc") == 0, procs.text("fc")[-3000:]
        await procs.stop_all()  # SIGTERM: each agent lands and prints its counts
    _check_accounting(procs, store, monitor)
    with OrderStore(store) as st:
        shop = sorted(s.request_id for s in st.load() if s.source == "submitted")
    assert shop == ["shop-0", "shop-1"]
    for name in procs.procs:
        text = procs.text(name)
        assert not any(pw in text for pw in secrets.values()), name
        assert "ready on mqtts://" in text or name != "fc"


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.asyncio
async def test_cut_connections_mid_run_lose_and_double_nothing(
    make_secure_broker: Callable[..., SecureBroker], procs: Procs, tmp_path: Path
) -> None:
    """The FC's and agent 0's broker connections go through cutters, cut four times each
    (twice with the broker unreachable for a while) as deliveries go on."""
    broker = make_secure_broker(uavs=UAVS)
    store = tmp_path / "fc.sqlite"
    async with (
        emulated_fleet() as fleet,
        Monitor(broker.bus(MONITOR, client_id=MONITOR, persistent_session=True)) as monitor,
        TcpCutter(broker.host, broker.tls_port) as fc_cut,
        TcpCutter(broker.host, broker.tls_port) as agent_cut,
    ):
        _start_run(procs, broker, fleet, store, fc_port=fc_cut.port,
                   agent_ports={0: agent_cut.port})  # fmt: skip
        await procs.wait_ready("fc")
        for k in range(4):
            seen = len(monitor.reports())
            await monitor.wait_for(
                lambda seen=seen: len(monitor.reports()) > seen,
                f"a report before cut {k}",
                unless=procs.procs["fc"],
            )
            await fc_cut.wait_connections(1, timeout_s=HANG_S)
            await agent_cut.wait_connections(1, timeout_s=HANG_S)
            cutters = (fc_cut, agent_cut) if k % 2 == 0 else (agent_cut, fc_cut)
            for c in cutters:
                c.refuse = k >= 2
                assert await c.cut() == 1
            if k >= 2:
                await asyncio.sleep(1.0)  # 400 s of sim time without a broker
                for c in cutters:
                    c.refuse = False
        assert await procs.wait("fc") == 0, procs.text("fc")[-3000:]
        await procs.stop_all()
    assert (fc_cut.cuts, agent_cut.cuts) == (4, 4)
    assert fc_cut.accepted >= 5 and agent_cut.accepted >= 5  # each came back every time
    m = _check_accounting(procs, store, monitor)
    assert m["uavs"][0]["delivered"] + m["uavs"][0]["aborted"] > 0  # agent 0 took part
