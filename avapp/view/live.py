"""The live view: an HTTP server inside the app's process, on its event loop; view only.

``asyncio.start_server`` and a small HTTP/1.1 reader (standard library
only: GET and HEAD of a handful of paths need no framework). Endpoints:

- ``/``: the page (fits a phone): the top view, each camera with its
  detections, the mode, speed, armed state and active vetoes;
- ``/topview.mjpg``, ``/camera/NAME.mjpg``: MJPEG streams
  (``multipart/x-mixed-replace``); ``/topview.jpg``, ``/camera/NAME.jpg``: the
  latest frame (the page fetches the cameras' frames one by one as the status
  announces them: a browser opens at most six connections to one host);
- ``/events``: the status as server-sent events; ``/status.json``: the same, once.

Nothing here can command the car: every other method is refused (405) and no
path reaches a device or a topic that is read by the car. Access: bound to
loopback, anyone on the car itself may look; with a token configured every
request must carry it (``?token=...`` or ``Authorization: Bearer ...``), and a
request from any address other than loopback without the right token is
refused (403). Binding elsewhere without a token is refused at start-up.

Frames are bytes made elsewhere (JPEG from the cameras, the top view encoded
in an executor); a client gets the latest frame when it can take one, so a
slow client skips frames and never holds anything up: each connection buffers
at most ``WRITE_BUFFER_BYTES`` plus one frame, and one that takes nothing for
``CLIENT_TIMEOUT_S`` is closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import math
import socket
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

from avapp.view.config import is_loopback

BOUNDARY = "avappframe"
WRITE_BUFFER_BYTES = 64 * 1024
CLIENT_TIMEOUT_S = 5.0
REQUEST_TIMEOUT_S = 10.0
MAX_REQUEST_BYTES = 8 * 1024
# Server-sent events: a comment this often keeps proxies and phones from closing an idle stream.
KEEPALIVE_S = 15.0
# A stream made on demand (the top view) is wanted this long after a still was asked for.
WANTED_S = 2.0


def access_allowed(peer_host: str, given_token: str | None, token: str | None) -> bool:
    """Whether a request from ``peer_host`` carrying ``given_token`` may see the view.

    With a token configured, only the right token (compared in constant
    time); without one, only loopback peers.
    """
    if token:
        return given_token is not None and hmac.compare_digest(given_token.encode(), token.encode())
    return is_loopback(peer_host)


class FrameSlot:
    """The latest frame (or status) of one stream and its sequence number; readers await a newer one.

    Used from the event loop's thread only.
    """

    def __init__(self) -> None:
        self.data = b""
        self.sequence = 0
        self.put_s = -math.inf  # monotonic time of the latest frame
        self.watchers = 0  # streams open on it
        self.asked_s = -math.inf  # monotonic time of the latest request for a still
        self._changed = asyncio.Event()

    def wanted(self) -> bool:
        """Whether anyone looks: a stream is open, or a still was asked for in the last WANTED_S."""
        return self.watchers > 0 or time.monotonic() - self.asked_s < WANTED_S

    def put(self, data: bytes) -> None:
        self.data = data
        self.sequence += 1
        self.put_s = time.monotonic()
        changed, self._changed = self._changed, asyncio.Event()
        changed.set()

    async def newer_than(self, sequence: int, timeout_s: float) -> bool:
        """Wait until a frame newer than ``sequence`` is in; False after ``timeout_s`` without one."""
        while self.sequence <= sequence:
            try:
                await asyncio.wait_for(self._changed.wait(), timeout_s)
            except asyncio.TimeoutError:
                return False
        return True


@dataclass
class StreamCounters:
    """What the server sent: frames per stream path, refused requests by status."""

    frames: dict[str, int] = field(default_factory=dict)
    refused: dict[int, int] = field(default_factory=dict)
    connections: int = 0


class _Refused(Exception):
    def __init__(self, status: int, reason: str, headers: Mapping[str, str] | None = None) -> None:
        super().__init__(reason)
        self.status = status
        self.reason = reason
        self.headers = dict(headers or {})


_STATUS_TEXT = {
    200: "OK",
    400: "Bad Request",
    403: "Forbidden",
    404: "Not Found",
    405: "Method Not Allowed",
    503: "Service Unavailable",
}


class LiveViewServer:
    """The HTTP server: ``start()`` on the running loop, ``close()`` when the run ends."""

    def __init__(
        self,
        *,
        bind: str,
        port: int,
        token: str | None,
        cameras: tuple[str, ...],
        max_clients: int = 16,
        page: Callable[[], bytes] | None = None,
    ) -> None:
        if not is_loopback(bind) and not token:
            raise ValueError(f"the live view binds {bind!r}, not a loopback address: it needs a token")
        self.bind = bind
        self.port = port
        self.token = token
        self.camera_names = cameras
        self.max_clients = max_clients
        self.topview = FrameSlot()
        self.cameras = {name: FrameSlot() for name in cameras}
        self.status = FrameSlot()
        self.counters = StreamCounters()
        self._page = page or (lambda: render_page(cameras))
        self._server: asyncio.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self._tasks: set[asyncio.Task[Any]] = set()
        self._active = 0

    async def start(self) -> None:
        self._server = await asyncio.start_server(self.handle, self.bind, self.port, limit=MAX_REQUEST_BYTES)
        sockets = self._server.sockets
        if sockets:
            self.port = int(sockets[0].getsockname()[1])

    @property
    def listening(self) -> bool:
        return self._server is not None

    def close(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None
        for writer in list(self._writers):
            writer.close()
        self._writers.clear()
        for task in list(self._tasks):
            task.cancel()  # the streams wait for frames that will not come

    # ---- one connection ----

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Serve one request on a connection (then close it; streams run until the client goes)."""
        self._writers.add(writer)
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)
        self.counters.connections += 1
        transport = getattr(writer, "transport", None)
        if transport is not None:
            transport.set_write_buffer_limits(high=WRITE_BUFFER_BYTES)
        sock = writer.get_extra_info("socket")
        if sock is not None:
            # The kernel's send buffer too: frames queued there are latency a slow client never catches up.
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, WRITE_BUFFER_BYTES)
        counted = False
        try:
            try:
                method, path, query, headers = await self._read_request(reader)
                peer = writer.get_extra_info("peername")
                host = str(peer[0]) if isinstance(peer, tuple) and peer else ""
                if not access_allowed(host, _given_token(query, headers), self.token):
                    raise _Refused(403, "forbidden: this view needs its token")
                if method not in ("GET", "HEAD"):
                    raise _Refused(405, "view only: GET and HEAD", {"Allow": "GET, HEAD"})
                if self._active >= self.max_clients:
                    raise _Refused(503, "too many viewers")
                self._active += 1
                counted = True
                await self._route(writer, path, head_only=method == "HEAD")
            except _Refused as refusal:
                self.counters.refused[refusal.status] = self.counters.refused.get(refusal.status, 0) + 1
                body = (refusal.reason + "\n").encode()
                await self._respond(writer, refusal.status, "text/plain; charset=utf-8", body, refusal.headers)
        except (ConnectionError, asyncio.TimeoutError, asyncio.IncompleteReadError):
            pass  # the client went away or stalled: nothing to keep
        except asyncio.CancelledError:
            pass  # close(): the run ends; the connection task ends here (asyncio's callback reads its result)
        finally:
            if counted:
                self._active -= 1
            self._writers.discard(writer)
            if task is not None:
                self._tasks.discard(task)
            writer.close()
            with contextlib.suppress(ConnectionError, asyncio.TimeoutError):
                await asyncio.wait_for(writer.wait_closed(), 1.0)

    async def _read_request(
        self, reader: asyncio.StreamReader
    ) -> tuple[str, str, dict[str, list[str]], dict[str, str]]:
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), REQUEST_TIMEOUT_S)
        except asyncio.LimitOverrunError:
            raise _Refused(400, "request head too long") from None
        lines = head.decode("latin-1").split("\r\n")
        parts = lines[0].split(" ")
        if len(parts) != 3 or not parts[2].startswith("HTTP/1."):
            raise _Refused(400, "not an HTTP/1.x request")
        method, target, _ = parts
        headers: dict[str, str] = {}
        for line in lines[1:]:
            name, sep, value = line.partition(":")
            if sep:
                headers[name.strip().lower()] = value.strip()
        url = urlsplit(target)
        return method.upper(), unquote(url.path), parse_qs(url.query), headers

    async def _route(self, writer: asyncio.StreamWriter, path: str, *, head_only: bool) -> None:
        if path in ("/", "/index.html"):
            await self._respond(writer, 200, "text/html; charset=utf-8", self._page(), head_only=head_only)
        elif path == "/status.json":
            await self._respond(writer, 200, "application/json", self.status.data or b"{}", head_only=head_only)
        elif path == "/events":
            await self._events(writer, head_only=head_only)
        elif path == "/topview.mjpg":
            await self._stream(writer, path, self.topview, head_only=head_only)
        elif path == "/topview.jpg":
            await self._still(writer, self.topview, head_only=head_only)
        elif path.startswith("/camera/") and path.endswith((".mjpg", ".jpg")):
            name = path[len("/camera/") :].rsplit(".", 1)[0]
            slot = self.cameras.get(name)
            if slot is None:
                raise _Refused(404, f"no camera {name!r}")
            if path.endswith(".mjpg"):
                await self._stream(writer, path, slot, head_only=head_only)
            else:
                await self._still(writer, slot, head_only=head_only)
        else:
            raise _Refused(404, "not found")

    async def _respond(
        self,
        writer: asyncio.StreamWriter,
        status: int,
        content_type: str,
        body: bytes,
        headers: Mapping[str, str] | None = None,
        *,
        head_only: bool = False,
    ) -> None:
        head = _head(status, {"Content-Type": content_type, "Content-Length": str(len(body)), **(headers or {})})
        writer.write(head if head_only else head + body)
        await asyncio.wait_for(writer.drain(), CLIENT_TIMEOUT_S)

    async def _still(self, writer: asyncio.StreamWriter, slot: FrameSlot, *, head_only: bool) -> None:
        slot.asked_s = time.monotonic()
        # A frame made while no one looked is old: wait for the next (the top view starts on demand).
        stale = time.monotonic() - slot.put_s > WANTED_S
        if (stale or not slot.data) and not await slot.newer_than(slot.sequence, CLIENT_TIMEOUT_S):
            raise _Refused(503, "no frame yet")
        await self._respond(writer, 200, "image/jpeg", slot.data, {"Cache-Control": "no-store"}, head_only=head_only)

    async def _stream(self, writer: asyncio.StreamWriter, path: str, slot: FrameSlot, *, head_only: bool) -> None:
        writer.write(
            _head(
                200,
                {
                    "Content-Type": f"multipart/x-mixed-replace; boundary={BOUNDARY}",
                    "Cache-Control": "no-store",
                    "Connection": "close",
                },
            )
        )
        await asyncio.wait_for(writer.drain(), CLIENT_TIMEOUT_S)
        if head_only:
            return
        # An old frame (made before anyone looked) is not sent: the stream starts with a new one.
        sent = slot.sequence if time.monotonic() - slot.put_s > WANTED_S else slot.sequence - 1
        slot.watchers += 1
        try:
            while True:
                if not await slot.newer_than(sent, KEEPALIVE_S):
                    continue
                sent = slot.sequence
                data = slot.data
                part = f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(data)}\r\n\r\n"
                writer.write(part.encode() + data + b"\r\n")
                # The frames published while this one drains are skipped: the next is the latest.
                await asyncio.wait_for(writer.drain(), CLIENT_TIMEOUT_S)
                self.counters.frames[path] = self.counters.frames.get(path, 0) + 1
        finally:
            slot.watchers -= 1

    async def _events(self, writer: asyncio.StreamWriter, *, head_only: bool) -> None:
        writer.write(
            _head(200, {"Content-Type": "text/event-stream", "Cache-Control": "no-store", "Connection": "close"})
        )
        await asyncio.wait_for(writer.drain(), CLIENT_TIMEOUT_S)
        if head_only:
            return
        sent = 0
        while True:
            if await self.status.newer_than(sent, KEEPALIVE_S):
                sent = self.status.sequence
                writer.write(b"data: " + self.status.data + b"\n\n")
                self.counters.frames["/events"] = self.counters.frames.get("/events", 0) + 1
            else:
                writer.write(b": keep-alive\n\n")
            await asyncio.wait_for(writer.drain(), CLIENT_TIMEOUT_S)


def _given_token(query: Mapping[str, list[str]], headers: Mapping[str, str]) -> str | None:
    values = query.get("token")
    if values:
        return values[0]
    auth = headers.get("authorization", "")
    scheme, _, credential = auth.partition(" ")
    return credential.strip() if scheme.lower() == "bearer" and credential.strip() else None


def _head(status: int, headers: Mapping[str, str]) -> bytes:
    lines = [f"HTTP/1.1 {status} {_STATUS_TEXT.get(status, 'Error')}"]
    lines += [f"{name}: {value}" for name, value in headers.items()]
    lines += ["X-Content-Type-Options: nosniff", "Referrer-Policy: no-referrer"]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1")


def status_json(status: Mapping[str, Any]) -> bytes:
    """The status as JSON bytes (infinite or NaN numbers as null)."""
    return json.dumps(_finite(status), separators=(",", ":")).encode()


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if value == value and value not in (float("inf"), float("-inf")) else None
    if isinstance(value, Mapping):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def render_page(cameras: tuple[str, ...]) -> bytes:
    """The page: the top view, the cameras with their boxes, the status; it reads its token from its URL."""
    names = json.dumps(list(cameras))
    return (_PAGE.replace("__CAMERAS__", names)).encode()


_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>avapp live view</title>
<style>
body{margin:0;font:15px system-ui,sans-serif;background:#111;color:#eee}
header{display:flex;flex-wrap:wrap;gap:.4em 1em;padding:.5em;background:#222;position:sticky;top:0;z-index:1}
header b{font-weight:600}.veto{color:#f66}.ok{color:#6d6}.warn{color:#fc3}
main{display:grid;grid-template-columns:repeat(auto-fit,minmax(300px,1fr));gap:.5em;padding:.5em}
figure{margin:0}figcaption{font-size:13px;color:#aaa;padding:.2em 0}
.frame{position:relative;width:100%;background:#000}
.frame img{display:block;width:100%;height:auto}
.frame svg{position:absolute;left:0;top:0;width:100%;height:100%}
</style></head><body>
<header>
<span>mode <b id="mode">-</b></span><span id="armed">-</span>
<span>speed <b id="speed">-</b> m/s</span><span>gate <b id="gate">-</b></span>
<span>vetoes <b id="vetoes" class="ok">none</b></span><span id="watchdog"></span>
<span>t <b id="t">-</b> s</span>
</header>
<main>
<figure><div class="frame"><img id="top" alt="top view"></div><figcaption>top view</figcaption></figure>
</main>
<script>
"use strict";
const cameras = __CAMERAS__;
const token = new URLSearchParams(location.search).get("token");
const q = token ? "?token=" + encodeURIComponent(token) : "";
const main = document.querySelector("main");
document.getElementById("top").src = "/topview.mjpg" + q;
const svgNS = "http://www.w3.org/2000/svg";
const boxLayers = {};
for (const name of cameras) {
  const fig = document.createElement("figure");
  const frame = document.createElement("div"); frame.className = "frame";
  const img = document.createElement("img"); img.alt = name; img.id = "cam-" + name;
  const svg = document.createElementNS(svgNS, "svg"); svg.setAttribute("preserveAspectRatio", "none");
  frame.append(img, svg); fig.append(frame);
  const cap = document.createElement("figcaption"); cap.id = "cap-" + name; cap.textContent = name;
  fig.append(cap); main.append(fig); boxLayers[name] = svg;
}
// Camera frames are fetched one at a time as the status announces them (not one stream each: a
// browser opens at most six connections to a host, and a slow phone skips frames this way).
const pending = {}, shown = {};
function refresh(name, sequence) {
  if (sequence === null || pending[name] || shown[name] === sequence) return;
  pending[name] = true;
  const img = document.getElementById("cam-" + name);
  img.onload = img.onerror = () => { pending[name] = false; shown[name] = sequence; };
  img.src = "/camera/" + name + ".jpg" + (q ? q + "&" : "?") + "s=" + sequence;
}
let updates = 0;
function text(id, value) { document.getElementById(id).textContent = value; }
function update(s) {
  updates += 1; document.body.dataset.updates = updates;
  text("t", s.t_s.toFixed(1)); text("mode", s.mode || "-");
  const armed = document.getElementById("armed");
  armed.textContent = s.armed === null ? "no pad modes" : (s.armed ? "ARMED" : "disarmed");
  armed.className = s.armed ? "warn" : "";
  text("speed", s.speed_mps === null ? "-" : s.speed_mps.toFixed(2));
  text("gate", s.gate || "-");
  const v = document.getElementById("vetoes");
  v.textContent = s.vetoes.length ? s.vetoes.join(", ") : "none"; v.className = s.vetoes.length ? "veto" : "ok";
  const w = s.watchdog; const wd = document.getElementById("watchdog");
  wd.textContent = w ? ("stop " + (w.stopping_m ?? 0).toFixed(2) + " m" +
    (w.contact_m === null ? "" : ", contact " + w.contact_m.toFixed(2) + " m") + (w.brake ? " BRAKE" : "")) : "";
  wd.className = w && w.brake ? "veto" : (w && w.warn ? "warn" : "");
  for (const name of cameras) {
    const c = s.cameras[name]; const svg = boxLayers[name];
    if (!c) continue;
    refresh(name, c.sequence);
    svg.setAttribute("viewBox", "0 0 " + (2 * c.width) + " " + c.height);
    svg.replaceChildren(...c.boxes.map(b => {
      const r = document.createElementNS(svgNS, "rect");
      r.setAttribute("x", b[0]); r.setAttribute("y", b[1]);
      r.setAttribute("width", b[2] - b[0]); r.setAttribute("height", b[3] - b[1]);
      r.setAttribute("fill", "none"); r.setAttribute("stroke", "#0f0"); r.setAttribute("stroke-width", 3);
      return r;
    }));
    const age = c.age_s === null ? "" : ", " + c.age_s.toFixed(2) + " s old";
    text("cap-" + name, name + ": " + c.boxes.length + " cones" + age);
  }
}
const events = new EventSource("/events" + q);
events.onmessage = e => update(JSON.parse(e.data));
</script></body></html>
"""
