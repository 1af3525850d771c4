"""Top-view rate: compose (one remap per camera and the blend), overlays, and the whole frame.

Renders the four stereo cameras of cone-track once (as the sim cameras
would), JPEG-encodes them side by side as the camera topics carry them, and
times what the top-view node does for each frame in its executor thread:
decode the four left eyes, compose, draw the overlays, encode the JPEG.
Prints per-stage medians and the frame rate, for the sim's 640 x 360 eyes
and the calibrated 1280 x 720 (decoded at half size).

    python -m benchmarks.topview [--frames N] [--size PX]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import cv2
import numpy as np

from avapp.camera import load_rig
from avapp.messages import CollisionVerdict, CompressedImage, Cone, ConeDetections
from avapp.profiles import PROFILES
from avapp.sim.render import SceneRenderer
from avapp.sim.scenario import load_scenario
from avapp.view.nodes import TopViewRenderer, decode_for_top_view
from avapp.view.topview import Overlays, TopView, TopViewFrame, draw_overlays


def timed(fn: Callable[[], object], frames: int) -> list[float]:
    fn()  # warm: tables and caches
    out = []
    for _ in range(frames):
        start = time.perf_counter()
        fn()
        out.append(time.perf_counter() - start)
    return out


def measure(width: int, height: int, frame: TopViewFrame, overlays: Overlays, frames: int) -> str:
    """One row of the table: eyes of ``width`` x ``height``."""
    scenario = load_scenario("cone-track")
    vehicle = PROFILES["r2g"]
    rig = load_rig("r2g").scaled(width, height)
    renderer = SceneRenderer(scenario, seed=0)
    messages: dict[str, CompressedImage | None] = {}
    for pair in rig.pairs:
        eyes = [renderer.render(renderer.eye(eye), scenario.start) for eye in pair.eyes]
        _, data = cv2.imencode(".jpg", np.hstack(eyes), [cv2.IMWRITE_JPEG_QUALITY, 80])
        messages[pair.name] = CompressedImage(0.0, f"camera_{pair.name}", "jpeg", data.tobytes(), 1)
    reduced = width > 640
    decoded = {n: decode_for_top_view(m, reduced=reduced) for n, m in messages.items() if m is not None}
    eye_size = next(iter(decoded.values())).shape[1::-1]
    start = time.perf_counter()
    view = TopView(load_rig("r2g"), frame, image_size_px=(int(eye_size[0]), int(eye_size[1])))
    tables_s = time.perf_counter() - start
    decode = timed(lambda: [decode_for_top_view(m, reduced=reduced) for m in messages.values() if m], frames)
    composed = view.compose(dict(decoded))
    compose = timed(lambda: view.compose(dict(decoded)), frames)
    overlay = timed(lambda: draw_overlays(composed.copy(), frame, vehicle, overlays, path_length_m=1.5), frames)
    whole_renderer = TopViewRenderer(load_rig("r2g"), frame, vehicle, path_length_m=1.5, jpeg_quality=80)
    whole = timed(lambda: whole_renderer.render(messages, overlays), frames)
    median = statistics.median(whole)
    p95 = sorted(whole)[int(0.95 * (len(whole) - 1))]
    return (
        f"{width}x{height:<7d} {tables_s:9.2f} {1e3 * statistics.median(decode):10.2f} "
        f"{1e3 * statistics.median(compose):11.2f} {1e3 * statistics.median(overlay):11.2f} "
        f"{1e3 * median:9.2f} {1e3 * p95:7.2f} {1.0 / median:6.1f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--size", type=int, default=480, help="top view side, px ([view] topview_size_px)")
    args = parser.parse_args()
    frame = TopViewFrame.covering(2.4, args.size)
    overlays = Overlays(
        cones=ConeDetections(0.0, tuple(Cone(0.5 + 0.3 * k, 0.3 * (-1) ** k) for k in range(8)), "camera"),
        steer_angle_rad=0.2,
        verdict=CollisionVerdict(0.0, 1.0, 0.7, 1, 0.6, 1.1, 1.0, False, True),
    )
    print(
        f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}; top view {args.size} px, {args.frames} frames"
    )
    print(
        f"{'eyes':12s} {'tables s':>9s} {'decode ms':>10s} {'compose ms':>11s} {'overlay ms':>11s} "
        f"{'whole ms':>9s} {'p95 ms':>7s} {'Hz':>6s}"
    )
    for width, height in ((640, 360), (1280, 720)):
        print(measure(width, height, frame, overlays, args.frames))
    print("whole = decode 4 left eyes + compose + overlays + JPEG encode (the top-view node's executor work)")


if __name__ == "__main__":
    main()
