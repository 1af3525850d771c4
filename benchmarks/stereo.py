"""Stereo obstacles: four pairs at 320 x 240 into obstacles in base_link, stage by stage, and the
100 Hz loop's lateness with the stereo cycles running beside it in an executor.

The four pairs of the r2g rig are rendered once in the boxes scenario at the sim cameras' size
(640 x 360 per eye) and JPEG-encoded at the cameras' quality, as the node reads them; then
``--cycles`` cycles decode, rectify, match, make points, fit the floor and cluster. The second
part runs a 100 Hz task (as the controller) for ``--seconds`` alone, then with a stereo cycle
every 100 ms in the loop's default executor, and prints how late its ticks were.

    python -m benchmarks.stereo [--cycles N] [--seconds S]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import time

import cv2
import numpy as np
import uvloop

from avapp.camera import load_rig
from avapp.messages import CompressedImage
from avapp.pipeline.stereo import StageTimes, StereoConfig, StereoObstacles, decode_pair
from avapp.sim.cameras import RigRenderer
from avapp.sim.render import SceneRenderer
from avapp.sim.scenario import Pose2D, load_scenario

PERIOD_S = 0.01


def frames() -> dict[str, CompressedImage]:
    scenario = load_scenario("boxes")
    renderer = RigRenderer(SceneRenderer(scenario, seed=0), load_rig("r2g"), render_size=(640, 360))
    pose = Pose2D(scenario.start.x_m + 0.3, scenario.start.y_m, scenario.start.yaw_rad)
    out = {}
    for pair in renderer.rig.pairs:
        image = renderer.render_pair(pair.name, pose)
        _, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])
        out[pair.name] = CompressedImage(0.0, f"camera_{pair.name}", "jpeg", bytes(data), 0)
    return out


def cycle(work: StereoObstacles, jpegs: dict[str, CompressedImage], times: StageTimes, stamp_s: float) -> int:
    images = {name: decode_pair(jpeg) for name, jpeg in jpegs.items()}
    return len(work.process(images, stamp_s, times=times))


async def loop_lateness(seconds: float, work: StereoObstacles | None, jpegs: dict[str, CompressedImage]) -> list[float]:
    """Lateness (s) of each tick of a 100 Hz task; with ``work``, a stereo cycle every 10th tick in the executor."""
    loop = asyncio.get_running_loop()
    late: list[float] = []
    pending: asyncio.Future[int] | None = None
    start = time.monotonic()
    for tick in range(int(seconds / PERIOD_S)):
        due = start + tick * PERIOD_S
        delay = due - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        late.append(time.monotonic() - due)
        if work is not None and tick % 10 == 0 and (pending is None or pending.done()):
            pending = loop.run_in_executor(None, cycle, work, jpegs, StageTimes(), tick * PERIOD_S)
    if pending is not None:
        await pending
    return late


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--cycles", type=int, default=30)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument(
        "--opencv-threads", type=int, default=None, help="cv2.setNumThreads (default: the node's, the cores less one)"
    )
    args = parser.parse_args()
    cv2.setNumThreads(max(1, (os.cpu_count() or 2) - 1) if args.opencv_threads is None else args.opencv_threads)
    print(f"{os.cpu_count()} cores, load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}; "
          f"OpenCV threads {cv2.getNumThreads()}")  # fmt: skip
    jpegs = frames()
    config = StereoConfig()
    rig = load_rig("r2g")
    t0 = time.perf_counter()
    work = StereoObstacles.for_rig(rig, "r2g", (640, 360), config)
    print(f"rectification maps for {len(work.processors)} pairs: {1e3 * (time.perf_counter() - t0):.0f} ms (once)")
    cycle(work, jpegs, StageTimes(), 0.0)  # warm-up
    times = StageTimes()
    decode_s = 0.0
    found = 0
    start = time.perf_counter()
    for k in range(args.cycles):
        t = time.perf_counter()
        images = {name: decode_pair(jpeg) for name, jpeg in jpegs.items()}
        decode_s += time.perf_counter() - t
        found = len(work.process(images, 0.1 * (k + 1), times=times))
    total_s = (time.perf_counter() - start) / args.cycles
    n = args.cycles
    print(f"four pairs at {config.width_px}x{config.height_px}, {n} cycles, {found} obstacles; per cycle:")
    for name, seconds in (
        ("decode (JPEG, grey)", decode_s),
        ("rectify (remap)", times.rectify_s),
        ("match (SGBM)", times.match_s),
        ("points (base_link)", times.points_s),
        ("floor (RANSAC)", times.floor_s),
        ("cluster + track", times.cluster_s),
    ):
        print(f"  {name:22s} {1e3 * seconds / n:7.1f} ms")
    print(f"  {'total':22s} {1e3 * total_s:7.1f} ms = {1.0 / total_s:.1f} Hz (goal 10 Hz)")
    print(f"{'100 Hz loop lateness':30s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s}")
    for label, with_work in (("alone", None), ("with stereo at 10 Hz beside", work)):
        late = np.array(uvloop.run(loop_lateness(args.seconds, with_work, jpegs))) * 1e3
        print(f"  {label:28s} {np.percentile(late, 50):8.2f} {np.percentile(late, 99):8.2f} {late.max():8.2f}")


if __name__ == "__main__":
    main()
