"""Stand-ins for SITL binaries (tests of the launcher without ArduPilot or PX4).

Each fake records its command line, working directory and PX4_* environment in
``args.json``, binds the ports its real counterpart binds, answers with a HEARTBEAT from
``sysid = instance + 1`` (ArduPilot: on each TCP client; PX4: to whoever sends to its GCS
port) and exits on SIGTERM.
"""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

FAKE_ARDUCOPTER = textwrap.dedent(
    """\
    #!{python}
    import json, os, signal, socket, sys, threading, time
    from pymavlink.dialects.v20 import ardupilotmega as m
    inst = int(next(a[2:] for a in sys.argv if a.startswith("-I")))
    with open("args.json", "w") as f:
        json.dump({{"argv": sys.argv[1:], "cwd": os.getcwd()}}, f)
    mav = m.MAVLink(None, srcSystem=inst + 1, srcComponent=1)
    def serve(port):
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("0.0.0.0", port))
        s.listen()
        while True:
            c, _ = s.accept()
            threading.Thread(target=talk, args=(c,), daemon=True).start()
    def talk(c):
        try:
            while True:
                c.sendall(mav.heartbeat_encode(2, 3, 1, 0, 3, 3).pack(mav))
                time.sleep(0.05)
        except OSError:
            pass
    for port in (5760 + 10 * inst, 5762 + 10 * inst, 5763 + 10 * inst):
        threading.Thread(target=serve, args=(port,), daemon=True).start()
    signal.signal(signal.SIGTERM, lambda *a: os._exit(0))
    while True:
        time.sleep(1)
    """
)

FAKE_PX4 = textwrap.dedent(
    """\
    #!{python}
    import json, os, signal, socket, sys, time
    from pymavlink.dialects.v20 import ardupilotmega as m
    inst = int(sys.argv[sys.argv.index("-i") + 1])
    env = {{k: v for k, v in os.environ.items() if k.startswith("PX4_")}}
    with open("args.json", "w") as f:
        json.dump({{"argv": sys.argv[1:], "cwd": os.getcwd(), "env": env}}, f)
    mav = m.MAVLink(None, srcSystem=inst + 1, srcComponent=1)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 18570 + inst))
    s.settimeout(0.1)
    signal.signal(signal.SIGTERM, lambda *a: os._exit(0))
    peers = set()
    while True:
        try:
            _, addr = s.recvfrom(4096)
            peers.add(addr)
        except TimeoutError:
            pass
        for p in peers:
            s.sendto(mav.heartbeat_encode(2, 12, 1, 0, 3, 3).pack(mav), p)
    """
)


def write_fake(tmp: Path, kind: str) -> Path:
    """An executable fake ``arducopter`` or ``px4`` in ``tmp``."""
    text = FAKE_ARDUCOPTER if kind == "ardupilot" else FAKE_PX4
    path = tmp / ("arducopter" if kind == "ardupilot" else "px4")
    path.write_text(text.format(python=sys.executable))
    path.chmod(0o755)
    return path
