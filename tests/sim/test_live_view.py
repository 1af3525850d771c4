"""The live view in a run: headless Chromium opens the page and sees the stream and the status; the
view joins through [view] and leaves the control loop as it was."""

from __future__ import annotations

import asyncio
import shutil
from pathlib import Path
from typing import Any

import pytest

from avapp.app import build_app
from avapp.config import load_config
from avapp.messages import ActuatorCommand
from avapp.platform import RunOptions
from avapp.runlog import read_messages
from avapp.sim.platform import TRUTH_PERCEPTION
from avapp.view.nodes import LiveViewNode, TopViewNode
from tests.sim.conftest import sim_app

# Run alone, after the parallel part of the suite (make test): a real-time run served to a browser.
pytestmark = pytest.mark.realtime

CHROMIUM = next((p for p in (shutil.which(n) for n in ("chromium", "chromium-browser")) if p), None)
# Small, slow cameras: the point is the browser, and the sim renders in real time on two cores.
LIVE_RUN = (
    TRUTH_PERCEPTION,
    "view.enabled=true",
    "view.port=0",
    "view.topview_rate_hz=5",
    "view.status_rate_hz=5",
    "sim.cameras.enabled=true",
    "sim.cameras.render_width_px=320",
    "sim.cameras.render_height_px=180",
    "drivers.camera_rate_hz=5",
)

# Reads the top-view stream inside the page with fetch() and counts the JPEG parts that arrive.
COUNT_FRAMES_JS = """
async ([url, wanted]) => {
  const response = await fetch(url);
  const reader = response.body.getReader();
  const marker = new TextEncoder().encode("Content-Type: image/jpeg");
  let frames = 0, tail = new Uint8Array(0), bytes = 0;
  const started = performance.now();
  while (frames < wanted && performance.now() - started < 30000) {
    const { value, done } = await reader.read();
    if (done) break;
    bytes += value.length;
    const data = new Uint8Array(tail.length + value.length);
    data.set(tail); data.set(value, tail.length);
    for (let i = 0; i + marker.length <= data.length; i++) {
      let hit = true;
      for (let k = 0; k < marker.length; k++) if (data[i + k] !== marker[k]) { hit = false; break; }
      if (hit) frames++;
    }
    tail = data.slice(Math.max(0, data.length - marker.length + 1));
  }
  reader.cancel();
  return { frames, bytes, type: response.headers.get("content-type") };
}
"""


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium installed (Debian: apt-get install chromium)")
def test_headless_chromium_sees_the_stream_and_the_status_update(tmp_path: Path) -> None:
    playwright = pytest.importorskip("playwright.async_api", reason="playwright is not installed")
    app = build_app(
        load_config(None, list(LIVE_RUN)),
        RunOptions(scenario="cone-track", out_dir=tmp_path, duration_s=90.0, fast=False),
    )
    live = app.node("live_view")
    assert isinstance(live, LiveViewNode)
    seen: dict[str, Any] = {}

    async def browse() -> None:
        for _ in range(600):  # the server starts with the run's first ticks
            if live.server.listening:
                break
            await asyncio.sleep(0.05)
        base = f"http://127.0.0.1:{live.server.port}"
        async with playwright.async_playwright() as p:
            browser = await p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
            try:
                page = await browser.new_page(viewport={"width": 390, "height": 844})  # a phone
                await page.goto(base + "/")
                await page.wait_for_function("Number(document.body.dataset.updates || 0) >= 1", timeout=60_000)
                first = await page.text_content("#t")
                await page.wait_for_function(
                    f"document.getElementById('t').textContent !== {first!r}"
                    " && Number(document.body.dataset.updates) >= 3",
                    timeout=30_000,
                )
                seen["status"] = {k: await page.text_content(k) for k in ("#t", "#mode", "#speed", "#gate", "#vetoes")}
                seen["first_t"] = first
                await page.wait_for_function("document.getElementById('top').naturalWidth > 0", timeout=60_000)
                seen["top_width"] = await page.evaluate("document.getElementById('top').naturalWidth")
                seen["cameras"] = await page.evaluate(
                    "[...document.querySelectorAll('main img')].map(i => i.naturalWidth)"
                )
                seen["stream"] = await page.evaluate(COUNT_FRAMES_JS, [base + "/topview.mjpg", 3])
            finally:
                await browser.close()

    async def run() -> int:
        task = asyncio.create_task(app.run())
        try:
            await browse()
        finally:
            app.request_stop("browser test done")
        return await task

    assert asyncio.run(run()) == 0
    assert seen["stream"]["frames"] >= 3 and seen["stream"]["type"].startswith("multipart/x-mixed-replace")
    assert seen["top_width"] == app.config.view.topview_size_px
    assert float(seen["status"]["#t"]) > float(seen["first_t"])
    assert seen["status"]["#mode"] in ("disarmed", "manual", "assist", "auto")
    assert seen["status"]["#gate"] in ("engaged", "stopping", "stopped")
    assert len(seen["cameras"]) == 1 + 4


def test_the_view_joins_a_run_only_when_enabled(tmp_path: Path) -> None:
    names = [n.name for n in sim_app(tmp_path / "off", duration_s=1.0).nodes]
    assert "top_view" not in names and "live_view" not in names
    on = sim_app(tmp_path / "on", duration_s=1.0, overrides=("view.enabled=true", "view.port=0"))
    assert isinstance(on.node("top_view"), TopViewNode) and isinstance(on.node("live_view"), LiveViewNode)


def commands(path: Path) -> list[ActuatorCommand]:
    return [m.message for m in read_messages(path / "log.mcap", ["actuator_command"])]


async def run_watched(app: Any) -> tuple[int, int]:
    """Run ``app`` with one viewer on the top-view stream; the exit code and the frames it got."""
    task = asyncio.create_task(app.run())
    live = app.node("live_view")
    while not live.server.listening and not task.done():
        await asyncio.sleep(0.001)
    reader, writer = await asyncio.open_connection("127.0.0.1", live.server.port)
    writer.write(b"GET /topview.mjpg HTTP/1.1\r\n\r\n")
    frames = 0
    while not task.done():
        try:
            await asyncio.wait_for(reader.readuntil(b"Content-Type: image/jpeg"), 0.5)
            frames += 1
        except (asyncio.TimeoutError, asyncio.IncompleteReadError):
            continue
    writer.close()
    return await task, frames


def test_a_lockstep_run_commands_the_same_with_the_view_on(tmp_path: Path) -> None:
    """The view publishes nothing the car reads and never holds a tick: the commands are the same,
    with someone watching the top view."""
    plain = sim_app(tmp_path / "plain", duration_s=3.0)
    assert asyncio.run(plain.run()) == 0
    viewed = sim_app(tmp_path / "viewed", duration_s=3.0, overrides=("view.enabled=true", "view.port=0"))
    code, frames = asyncio.run(run_watched(viewed))
    assert code == 0
    top = viewed.node("top_view")
    assert isinstance(top, TopViewNode) and top.frames >= 1 and frames >= 1
    assert commands(tmp_path / "plain") == commands(tmp_path / "viewed")


def test_no_one_looking_composes_nothing(tmp_path: Path) -> None:
    app = sim_app(tmp_path, duration_s=1.0, overrides=("view.enabled=true", "view.port=0"))
    assert asyncio.run(app.run()) == 0
    top = app.node("top_view")
    assert isinstance(top, TopViewNode) and top.frames == 0 and top.unwatched >= 9
