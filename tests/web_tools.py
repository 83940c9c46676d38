"""Helpers for the web view's end-to-end tests: a ``fleet`` sub-process whose stderr is read
in the background, for the URL of the web view it prints."""

from __future__ import annotations

import asyncio
import subprocess
import threading
from typing import Any


async def record_frames(source: Any, frames: list[dict[str, Any]], period_s: float) -> None:
    """Append ``source.frame()`` to ``frames`` every ``period_s`` until cancelled."""
    while True:
        frames.append(source.frame())
        await asyncio.sleep(period_s)


class FleetProc:
    """A ``fleet`` sub-process; the web view's URL from its stderr."""

    def __init__(self, argv: list[str]) -> None:
        self.proc = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self.err: list[str] = []
        self.url: str | None = None
        self._seen = threading.Event()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.err.append(line)
            if "web view at " in line and self.url is None:
                self.url = line.split("web view at ", 1)[1].strip()
                self._seen.set()

    def wait_url(self, timeout_s: float = 60.0) -> str:
        """The URL the process printed; it is killed if none came in ``timeout_s``."""
        if not self._seen.wait(timeout_s):
            self.proc.kill()
            raise AssertionError("no web view URL on stderr: " + "".join(self.err)[-2000:])
        assert self.url is not None
        return self.url

    def finish(self, timeout_s: float = 180.0) -> tuple[int, str, str]:
        """Wait for the process: its exit status, stdout and every line of its stderr."""
        assert self.proc.stdout is not None
        out = self.proc.stdout.read()  # stderr is _read's alone
        self.proc.wait(timeout_s)
        self._t.join(5)
        self.proc.stdout.close()
        if self.proc.stderr is not None:
            self.proc.stderr.close()
        return self.proc.returncode, out, "".join(self.err)
