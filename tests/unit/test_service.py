"""systemd notify protocol against a real AF_UNIX datagram socket standing in for systemd."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from avapp.messages import AppEvent
from avapp.runtime import Inputs, Rate
from avapp.service import Notifier, ServiceNode, watchdog_s
from avapp.topics import EVENTS, Bus, TopicSpec

LOOP = TopicSpec("loop", AppEvent, 10.0, "loop", "a critical topic (stale after 0.5 s)")
CAMERA = TopicSpec("camera_front", AppEvent, 10.0, "camera_front", "a device topic")


@pytest.fixture
def systemd(tmp_path: Path) -> Iterator[tuple[str, socket.socket]]:
    """A bound datagram socket and its NOTIFY_SOCKET address."""
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "notify")
    server.bind(path)
    server.settimeout(1.0)
    yield path, server
    server.close()


def _received(server: socket.socket) -> list[str]:
    server.setblocking(False)
    out = []
    while True:
        try:
            out.append(server.recv(4096).decode())
        except BlockingIOError:
            return out


def test_notify_to_a_path_and_to_an_abstract_socket(systemd: tuple[str, socket.socket]) -> None:
    path, server = systemd
    notifier = Notifier.from_env({"NOTIFY_SOCKET": path})
    assert notifier is not None and notifier.notify(READY="1", STATUS="running")
    assert server.recv(4096) == b"READY=1\nSTATUS=running"
    notifier.close()
    name = f"avapp-test-{os.getpid()}"
    abstract = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    abstract.bind("\0" + name)
    abstract.settimeout(1.0)
    try:
        other = Notifier(f"@{name}")
        assert other.notify(WATCHDOG="1")
        assert abstract.recv(4096) == b"WATCHDOG=1"
        other.close()
    finally:
        abstract.close()
    assert Notifier.from_env({}) is None
    assert Notifier.from_env({"NOTIFY_SOCKET": "vsock:2:1234"}) is None  # not a form this build speaks


def test_a_vanished_service_manager_is_not_an_error(tmp_path: Path) -> None:
    notifier = Notifier(str(tmp_path / "gone"))
    assert notifier.notify(READY="1") is False
    notifier.close()


def test_watchdog_interval_from_the_environment() -> None:
    assert watchdog_s({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert watchdog_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}) == 2.0
    assert watchdog_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}) is None  # meant for another process
    assert watchdog_s({}) is None and watchdog_s({"WATCHDOG_USEC": "x"}) is None


def test_ready_when_every_device_is_up_and_watchdog_only_while_the_loop_lives(
    systemd: tuple[str, socket.socket],
) -> None:
    path, server = systemd
    node = ServiceNode(Notifier(path), devices=(CAMERA,), critical=(LOOP,), watchdog_s=2.0)
    assert node.trigger == Rate(2.0)  # four pings per WatchdogSec
    bus = Bus((LOOP, CAMERA, EVENTS))
    inputs = Inputs(bus, node)

    def step(now_s: float) -> dict[str, object]:
        inputs.now_s = now_s
        return {spec.name: message for spec, message in node.step(inputs, now_s).items()}

    bus.publish(LOOP, AppEvent(0.0, "start", "loop"), 0.0)
    step(0.0)
    assert _received(server) == ["STATUS=starting: waiting for camera_front"]
    step(0.1)
    assert _received(server) == []  # unchanged: nothing sent, no watchdog before ready
    bus.publish(CAMERA, AppEvent(0.2, "start", "camera"), 0.2)
    step(0.2)
    assert _received(server) == ["READY=1\nWATCHDOG=1\nSTATUS=running"]
    bus.publish(LOOP, AppEvent(0.3, "start", "loop"), 0.3)
    step(0.5)
    assert _received(server) == ["WATCHDOG=1"]
    # The loop's topic older than 5 periods (0.5 s): no ping, one warning event.
    out = step(0.9)
    assert _received(server) == ["STATUS=control loop stale: loop; watchdog withheld"]
    assert isinstance(out["events"], AppEvent) and out["events"].detail == "watchdog withheld: loop stale"
    assert step(1.0) == {} and _received(server) == []
    # A lost camera after start is the gate's business, not the watchdog's.
    bus.publish(LOOP, AppEvent(1.1, "start", "loop"), 1.1)
    step(1.1)
    assert _received(server) == ["WATCHDOG=1\nSTATUS=running"]
    node.close()
    assert _received(server) == ["STOPPING=1\nSTATUS=stopping: the car is stopped, writing the run's outputs"]
