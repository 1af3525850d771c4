"""Control timing with the live view and three viewers, against the same run without the view.

Runs the app on the simulator in real time with the rendered cameras, once
without the view and once with ``[view]`` on and three viewers connected
(each in its own process, as a phone would be: the top-view MJPEG stream, the
status events and the front camera's frames fetched one by one, as the page
does), and prints the controller's tick-interval percentiles of both runs and
what each viewer received.

    python -m benchmarks.live_view [--seconds S] [--clients N]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import os
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from avapp import log
from avapp.app import App, build_app
from avapp.config import load_config
from avapp.platform import RunOptions
from avapp.sim.platform import TRUTH_PERCEPTION
from avapp.view.nodes import LiveViewNode, TopViewNode

CAMERAS = ("sim.cameras.enabled=true", "drivers.camera_rate_hz=10")
VIEW = ("view.enabled=true", "view.port=0")


def _get(port: int, path: str) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
    sock.sendall(f"GET {path} HTTP/1.1\r\nHost: car\r\n\r\n".encode())
    return sock


def _count(port: int, path: str, marker: bytes, until_s: float, out: dict[str, int], key: str) -> None:
    sock = _get(port, path)
    tail = b""
    received = 0
    try:
        while time.monotonic() < until_s:
            chunk = sock.recv(65536)
            if not chunk:
                break
            data = tail + chunk
            received += data.count(marker)
            tail = data[-len(marker) :]
    except OSError:
        pass
    finally:
        sock.close()
    out[key] = received


def _poll(port: int, path: str, until_s: float, out: dict[str, int], key: str) -> None:
    fetched = 0
    while time.monotonic() < until_s:
        try:
            sock = _get(port, path)
            while sock.recv(65536):
                pass
            sock.close()
            fetched += 1
        except OSError:
            pass
        time.sleep(0.1)
    out[key] = fetched


def viewer(port: int, seconds: float, results: Any) -> None:
    """One viewer for ``seconds``: the page's connections, counted."""
    until = time.monotonic() + seconds
    counts: dict[str, int] = {}
    threads = [
        threading.Thread(
            target=_count, args=(port, "/topview.mjpg", b"Content-Type: image/jpeg", until, counts, "top")
        ),
        threading.Thread(target=_count, args=(port, "/events", b"data: ", until, counts, "status")),
        threading.Thread(target=_poll, args=(port, "/camera/front.jpg", until, counts, "front")),
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    results.put(counts)


def run(seconds: float, overrides: tuple[str, ...], clients: int) -> tuple[App, list[dict[str, int]]]:
    with tempfile.TemporaryDirectory() as out:
        app = build_app(
            load_config(None, [TRUTH_PERCEPTION, *overrides]),
            RunOptions(scenario="cone-track", duration_s=seconds + 3.0, out_dir=Path(out)),
        )
        context = multiprocessing.get_context("spawn")
        results = context.Queue()
        processes: list[Any] = []

        async def main() -> int:
            task = asyncio.create_task(app.run())
            if clients:
                live = app.node("live_view")
                assert isinstance(live, LiveViewNode)
                while not live.server.listening and not task.done():
                    await asyncio.sleep(0.05)
                for _ in range(clients):
                    process = context.Process(target=viewer, args=(live.server.port, seconds, results))
                    process.start()
                    processes.append(process)
            return await task

        asyncio.run(main())
        counts = [results.get(timeout=10.0) for _ in processes]
        for process in processes:
            process.join(timeout=5.0)
    return app, counts


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--clients", type=int, default=3)
    args = parser.parse_args()
    log.configure("error")
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}; cone-track in real time, rendered cameras")
    plain, _ = run(args.seconds, CAMERAS, 0)
    viewed, counts = run(args.seconds, (*CAMERAS, *VIEW), args.clients)
    print(f"{'control period (100 Hz)':40s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} {'overruns':>9s}")
    for name, app in (("without the view", plain), (f"with the view, {args.clients} viewers", viewed)):
        p = app.control_stats.percentiles_ms()
        print(f"{name:40s} {p['p50']:8.2f} {p['p99']:8.2f} {p['max']:8.2f} {app.control_stats.overruns:9d}")
    top = viewed.node("top_view")
    assert isinstance(top, TopViewNode)
    print(f"top view: {top.frames} frames composed, {top.skipped} ticks skipped (previous frame not done)")
    for k, c in enumerate(counts):
        print(
            f"viewer {k + 1}: {c.get('top', 0)} top-view frames, {c.get('status', 0)} status updates,"
            f" {c.get('front', 0)} front camera frames in {args.seconds:.0f} s"
        )


if __name__ == "__main__":
    main()
