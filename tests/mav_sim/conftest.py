"""Shared helpers for the mav_sim tests: free UDP ports and a blocking pymavlink client."""

from __future__ import annotations

import os
import random
import socket
from collections.abc import Callable

os.environ["MAVLINK20"] = "1"  # before pymavlink's mavutil is imported anywhere

import pytest


def _udp_port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_udp_ports(n: int = 1) -> int:
    """First of ``n`` consecutive UDP ports that are free on 127.0.0.1."""
    if n == 1:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            return int(s.getsockname()[1])
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(20000, 60000 - n)
        if all(_udp_port_free(base + k) for k in range(n)):
            return base
    raise RuntimeError(f"no {n} consecutive free UDP ports found")


@pytest.fixture
def udp_ports() -> Callable[[int], int]:
    """``udp_ports(n)`` returns the first of ``n`` consecutive free UDP ports."""
    return free_udp_ports


class Gcs:
    """A plain, blocking pymavlink ground station (run it in a thread next to the loop)."""

    def __init__(self, url: str, *, signing_key: bytes | None = None) -> None:
        from pymavlink import mavutil

        self.m = mavutil.mavlink_connection(url, source_system=250, source_component=190)
        if signing_key is not None:
            self.m.setup_signing(signing_key, sign_outgoing=True)

    def close(self) -> None:
        self.m.close()

    def wait(
        self, types, cond=lambda msg: True, *, sysid: int | None = None, timeout: float = 10.0
    ):
        """Next message of ``types`` from ``sysid`` that satisfies ``cond`` (None on timeout)."""
        import time

        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            msg = self.m.recv_match(type=types, blocking=True, timeout=min(left, 0.5))
            if msg is None:
                continue
            if sysid is not None and msg.get_srcSystem() != sysid:
                continue
            if cond(msg):
                return msg
        return None

    def command(self, sysid: int, command: int, *params: float, timeout: float = 2.0):
        """COMMAND_LONG with params 1-7; the COMMAND_ACK result, or None if none came."""
        p = list(params) + [0.0] * (7 - len(params))
        self.m.mav.command_long_send(sysid, 1, command, 0, *p)
        ack = self.wait("COMMAND_ACK", lambda a: a.command == command, sysid=sysid, timeout=timeout)
        return None if ack is None else ack.result

    def command_int(self, sysid: int, command: int, frame: int, p1_4, x: int, y: int, z: float):
        """COMMAND_INT; the COMMAND_ACK result, or None."""
        self.m.mav.command_int_send(sysid, 1, frame, command, 0, 0, *p1_4, x, y, z)
        ack = self.wait("COMMAND_ACK", lambda a: a.command == command, sysid=sysid, timeout=2.0)
        return None if ack is None else ack.result

    def set_param(self, sysid: int, name: str, value: float):
        """PARAM_SET and the echoed PARAM_VALUE."""
        self.m.mav.param_set_send(sysid, 1, name.encode(), value, 9)
        return self.wait("PARAM_VALUE", lambda p: p.param_id == name, sysid=sysid, timeout=3.0)


@pytest.fixture
def gcs_class() -> type[Gcs]:
    """The blocking pymavlink ground station class."""
    return Gcs
