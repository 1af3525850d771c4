"""The app under systemd: the service node added with one call, READY, watchdog and STOPPING."""

from __future__ import annotations

import asyncio
import socket
from pathlib import Path

from avapp.service import attach
from tests.sim.conftest import sim_app


def test_the_app_reports_ready_pings_the_watchdog_and_stopping(tmp_path: Path) -> None:
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(tmp_path / "notify"))
    app = sim_app(tmp_path / "run", duration_s=1.0)
    environ = {"NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "1000000"}
    assert attach(app, environ) is not None
    assert attach(sim_app(tmp_path / "other", duration_s=1.0), {}) is None  # not under systemd: no node
    assert asyncio.run(app.run()) == 0
    server.setblocking(False)
    messages = []
    while True:
        try:
            messages.append(server.recv(4096).decode())
        except BlockingIOError:
            break
    server.close()
    assert messages[0].startswith("STATUS=starting: waiting for ")
    assert messages[1] == "READY=1\nWATCHDOG=1\nSTATUS=running"
    assert messages[2:-1] and set(messages[2:-1]) == {"WATCHDOG=1"}  # 4 Hz over the run
    assert messages[-1].startswith("STOPPING=1\n")
