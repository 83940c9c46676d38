"""Helpers for the mav_sim tests that are not fixtures (importable by name)."""

from __future__ import annotations

import random
import socket
from typing import Any


def wait_ready(gcs: Any, sysid: int, *, timeout: float = 30.0) -> None:
    """Request SYS_STATUS and wait for the pre-arm health bit, as a SITL script does."""
    prearm = 0x10000000
    assert gcs.command(sysid, 511, 1, 50_000) == 0
    msg = gcs.wait(
        "SYS_STATUS", lambda m: m.onboard_control_sensors_health & prearm, sysid=sysid,
        timeout=timeout,
    )  # fmt: skip
    assert msg is not None, "pre-arm checks never passed"


def _tcp_port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_tcp_port_block(n: int) -> int:
    """First of ``n`` consecutive free TCP ports on 127.0.0.1 (away from SITL's 57xx)."""
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(20000, 60000 - n)
        if all(_tcp_port_free(base + k) for k in range(n)):
            return base
    raise RuntimeError(f"no {n} consecutive free TCP ports found")
