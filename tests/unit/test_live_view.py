"""The live view's server: who may look, view only, streams that drop frames for slow clients, the status."""

from __future__ import annotations

import asyncio
import json
import socket
from typing import Any

import pytest

from avapp.config import load_config
from avapp.errors import ConfigError
from avapp.view.config import ViewConfig, is_loopback
from avapp.view.live import BOUNDARY, LiveViewServer, access_allowed, status_json

TOKEN = "k3y-for-the-test-0123"
LAN_PEER = ("192.168.1.20", 50123)  # a phone on the car's Wi-Fi, as the server would see it
LOOPBACK_PEER = ("127.0.0.1", 50124)


class FakeWriter:
    """The writer side of a connection whose peer is ``peer``: what the server writes is kept (no socket)."""

    def __init__(self, peer: tuple[str, int]) -> None:
        self.peer = peer
        self.data = bytearray()
        self.closed = False

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return self.peer if name == "peername" else default

    def write(self, data: bytes) -> None:
        self.data += data

    async def drain(self) -> None:
        await asyncio.sleep(0)

    def close(self) -> None:
        self.closed = True

    async def wait_closed(self) -> None:
        return None


def serve_one(server: LiveViewServer, request: bytes, peer: tuple[str, int]) -> bytes:
    """The server's whole answer to ``request`` from ``peer``, through its connection handler."""

    async def run() -> bytes:
        reader = asyncio.StreamReader()
        reader.feed_data(request)
        reader.feed_eof()
        writer = FakeWriter(peer)
        await server.handle(reader, writer)  # type: ignore[arg-type]
        assert writer.closed
        return bytes(writer.data)

    return asyncio.run(run())


def status_of(answer: bytes) -> int:
    return int(answer.split(b" ", 2)[1])


def server(token: str | None = TOKEN, bind: str = "127.0.0.1") -> LiveViewServer:
    return LiveViewServer(bind=bind, port=0, token=token, cameras=("front", "rear"))


@pytest.mark.parametrize(
    ("peer", "given", "token", "allowed"),
    [
        ("127.0.0.1", None, None, True),
        ("::1", None, None, True),
        ("::ffff:127.0.0.1", None, None, True),
        ("192.168.1.20", None, None, False),
        ("10.0.0.5", None, TOKEN, False),
        ("10.0.0.5", "wrong-token-0123456", TOKEN, False),
        ("10.0.0.5", TOKEN, TOKEN, True),
        ("127.0.0.1", None, TOKEN, False),  # with a token configured, everyone shows it
        ("127.0.0.1", TOKEN, TOKEN, True),
    ],
)
def test_who_may_look(peer: str, given: str | None, token: str | None, allowed: bool) -> None:
    assert access_allowed(peer, given, token) is allowed


def test_a_request_from_the_network_without_the_token_is_refused() -> None:
    for request in (b"GET / HTTP/1.1\r\n\r\n", b"GET /topview.mjpg HTTP/1.1\r\n\r\n", b"GET /events HTTP/1.1\r\n\r\n"):
        answer = serve_one(server(), request, LAN_PEER)
        assert status_of(answer) == 403
        assert b"token" in answer
    wrong = serve_one(server(), b"GET /?token=nope-nope-nope-nope HTTP/1.1\r\n\r\n", LAN_PEER)
    assert status_of(wrong) == 403


def test_the_token_opens_the_page_by_query_or_header() -> None:
    by_query = serve_one(server(), f"GET /?token={TOKEN} HTTP/1.1\r\n\r\n".encode(), LAN_PEER)
    assert status_of(by_query) == 200 and b"<!doctype html>" in by_query
    by_header = serve_one(server(), f"GET / HTTP/1.1\r\nAuthorization: Bearer {TOKEN}\r\n\r\n".encode(), LAN_PEER)
    assert status_of(by_header) == 200


def test_without_a_token_only_the_car_itself_may_look() -> None:
    assert status_of(serve_one(server(token=None), b"GET / HTTP/1.1\r\n\r\n", LOOPBACK_PEER)) == 200
    assert status_of(serve_one(server(token=None), b"GET / HTTP/1.1\r\n\r\n", LAN_PEER)) == 403


def test_nothing_but_looking_is_served() -> None:
    for method in ("POST", "PUT", "DELETE", "PATCH"):
        request = f"{method} /?token={TOKEN} HTTP/1.1\r\nContent-Length: 0\r\n\r\n".encode()
        answer = serve_one(server(), request, LAN_PEER)
        assert status_of(answer) == 405 and b"Allow: GET, HEAD" in answer
    assert status_of(serve_one(server(), f"GET /arm?token={TOKEN} HTTP/1.1\r\n\r\n".encode(), LAN_PEER)) == 404
    assert status_of(serve_one(server(), b"garbage\r\n\r\n", LOOPBACK_PEER)) in (400, 403)


def test_binding_beyond_loopback_needs_a_token() -> None:
    with pytest.raises(ValueError, match="token"):
        server(token=None, bind="0.0.0.0")
    with pytest.raises(ConfigError, match=r"view\.bind"):
        load_config(None, ["view.enabled=true", "view.bind=0.0.0.0"])
    with pytest.raises(ConfigError, match=r"view\.token"):
        load_config(None, ["view.token=short"])
    config = load_config(None, ["view.enabled=true", "view.bind=0.0.0.0", f"view.token={TOKEN}"])
    assert config.view.resolved_token() == TOKEN


def test_the_token_can_come_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AVAPP_TEST_VIEW_TOKEN", TOKEN)
    assert ViewConfig(token="env:AVAPP_TEST_VIEW_TOKEN").resolved_token() == TOKEN
    assert ViewConfig().resolved_token() is None
    assert ViewConfig().enabled is False and is_loopback(ViewConfig().bind)


def test_the_status_is_json_with_null_for_infinite_numbers() -> None:
    data = json.loads(status_json({"contact_m": float("inf"), "x": [1.5, float("nan")], "ok": True}))
    assert data == {"contact_m": None, "x": [1.5, None], "ok": True}


async def _read_frames(port: int, path: str, *, count: int, pause_s: float) -> list[bytes]:
    client = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32 * 1024)  # a small phone, not a loopback buffer
    client.connect(("127.0.0.1", port))
    reader, writer = await asyncio.open_connection(sock=client)
    writer.write(f"GET {path}?token={TOKEN} HTTP/1.1\r\n\r\n".encode())
    await writer.drain()
    head = await reader.readuntil(b"\r\n\r\n")
    assert b"200 OK" in head and f"boundary={BOUNDARY}".encode() in head
    frames: list[bytes] = []
    while len(frames) < count:
        part = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5.0)
        length = int(part.split(b"Content-Length: ")[1].split(b"\r\n")[0])
        frames.append(await reader.readexactly(length))
        await reader.readexactly(2)
        await asyncio.sleep(pause_s)
    writer.close()
    return frames


def test_a_stream_sends_the_latest_frame_and_skips_what_a_slow_client_cannot_take() -> None:
    """Over a real loopback socket: frames of 20 kB published 1 ms apart, a client that takes one
    every 20 ms gets them in order with most skipped, and the server sends only what it takes."""

    async def run() -> tuple[list[int], int, int]:
        live = server()
        await live.start()
        published = 0
        try:
            reading = asyncio.create_task(_read_frames(live.port, "/camera/front.mjpg", count=40, pause_s=0.02))
            while not reading.done() and published < 5000:
                live.cameras["front"].put(f"frame {published:04d} ".encode() * 1800)
                published += 1
                await asyncio.sleep(0.001)
            frames = await reading
            return [int(f[6:10]) for f in frames], live.counters.frames.get("/camera/front.mjpg", 0), published
        finally:
            live.close()

    numbers, sent, published = asyncio.run(run())
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
    assert numbers[-1] - numbers[0] > 3 * len(numbers)  # most frames skipped, the latest taken
    assert sent < published / 3


def test_a_connection_beyond_the_limit_gets_503() -> None:
    async def run() -> int:
        live = LiveViewServer(bind="127.0.0.1", port=0, token=None, cameras=(), max_clients=1)
        await live.start()
        try:
            first_r, first_w = await asyncio.open_connection("127.0.0.1", live.port)
            first_w.write(b"GET /events HTTP/1.1\r\n\r\n")
            await first_w.drain()
            await first_r.readuntil(b"\r\n\r\n")
            second_r, second_w = await asyncio.open_connection("127.0.0.1", live.port)
            second_w.write(b"GET / HTTP/1.1\r\n\r\n")
            await second_w.drain()
            answer = await asyncio.wait_for(second_r.read(), 5.0)
            first_w.close()
            second_w.close()
            return status_of(answer)
        finally:
            live.close()

    assert asyncio.run(run()) == 503


def test_the_status_says_mode_speed_armed_vetoes_and_each_cameras_boxes() -> None:
    from concurrent.futures import ThreadPoolExecutor

    from avapp.drivers.nodes import camera_topic
    from avapp.messages import ActuatorCommand, CollisionVerdict, CompressedImage, GateState, MotorTelemetry
    from avapp.pipeline.detector import ConeBoxes, ImageBox, ImageBoxes, cone_boxes_topic
    from avapp.runtime import Inputs
    from avapp.safety.modes import DriveMode, ModeOutput, Source
    from avapp.safety.modes_node import DRIVE_MODE
    from avapp.topics import ACTUATOR_COMMAND, COLLISION_VERDICT, MOTOR_TELEMETRY, Bus
    from avapp.view.nodes import LiveViewNode

    cameras = [camera_topic("front", 10.0), camera_topic("rear", 10.0)]
    boxes_topic = cone_boxes_topic(15.0)
    node = LiveViewNode(
        server(),
        cameras,
        rate_hz=10.0,
        erpm_per_mps=1000.0,
        drive_mode=DRIVE_MODE,
        cone_boxes=boxes_topic,
        executor=ThreadPoolExecutor(1),
    )
    bus = Bus((*node.feedback,))
    inputs = Inputs(bus, node)
    bus.publish(MOTOR_TELEMETRY, MotorTelemetry(1.0, 1500.0, 0.1, 2.0, 12.0, 0), 1.0)
    bus.publish(ACTUATOR_COMMAND, ActuatorCommand(1.0, 0.1, 0.0, 3.0, GateState.STOPPING, ("disarmed",)), 1.0)
    mode = ModeOutput(1.0, DriveMode.ASSIST, True, Source.DRIVER, Source.SYSTEM, 0.1, 0.0, 0.0)
    bus.publish(DRIVE_MODE, mode, 1.0)
    verdict = CollisionVerdict(1.0, 1.5, 0.0, 1, 0.4, float("inf"), 1.5, False, False)
    bus.publish(COLLISION_VERDICT, verdict, 1.0)
    for spec in cameras:
        bus.publish(spec, CompressedImage(0.9, spec.name, "jpeg", b"\xff\xd8", 7), 1.0)
    front = ImageBoxes("camera_front", 0.9, 7, 640, 360, (ImageBox(10.0, 20.0, 30.0, 60.0, 0.9, 0),))
    bus.publish(boxes_topic, ConeBoxes(0.95, (front,), "onnx", 0.02), 1.0)
    inputs.now_s = 1.0
    first = node.status(inputs, 1.0)
    rear = ImageBoxes("camera_rear", 1.0, 8, 640, 360, ())
    bus.publish(boxes_topic, ConeBoxes(1.05, (rear,), "onnx", 0.02), 1.1)  # a cycle with the rear camera only
    status = json.loads(status_json(node.status(inputs, 1.1)))
    assert first["mode"] == "assist" and first["armed"] is True
    assert status["speed_mps"] == pytest.approx(1.5) and status["gate"] == "stopping"
    assert status["vetoes"] == ["disarmed"]
    assert status["watchdog"]["contact_m"] is None and status["watchdog"]["stopping_m"] == pytest.approx(0.4)
    assert status["cameras"]["front"]["boxes"] == [[10.0, 20.0, 30.0, 60.0, 0.9]]  # kept from its last cycle
    assert status["cameras"]["rear"]["boxes"] == [] and status["cameras"]["rear"]["width"] == 640
    assert status["cameras"]["front"]["sequence"] == 7
