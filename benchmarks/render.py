"""Frame rate of the rendered stereo images: all eight eyes of a rig along a scenario's route.

For each render size (the rig's calibrated 1280 x 720 and smaller ones, the
camera matrices scaled) it prints the rate of full rig frames (all eight
eyes) rendered in the process, one eye after another and with the eyes
spread over a thread pool, and in worker processes (``RenderWorkers``): the
eight eyes as one request, and as the app reads them, the four stereo
cameras (``make_sim_cameras(..., render_workers=N)``) each reading its pair
from the event loop through the executor. Then where the time goes (the
floor atlas once per pose; per eye the floor lookup, the solids, the
sensor). The CPU time per rig frame (the workers' included), spread over
the machine's cores, gives the rate the renderer would reach with the cores
to itself ("cpu bnd"): the wall-clock rates fall below it whenever other
processes share the machine. The goal is all eight eyes at >= 30 frames per
second. The car drives the route: each frame is rendered at the next route
pose. Last, the time to rebuild the solids when the world has moved a cone
(a new ``ConeLayout``, once per frame for all eyes while any cone moves).

    python -m benchmarks.render [--scenario cone-track] [--rig r2g] [--frames 40]
                                [--sizes 1280x720,640x360] [--threads 2] [--workers 2] [--opencv-threads N]
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import time
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from avapp.camera import load_rig
from avapp.sim.cameras import RenderWorkers, RigRenderer, make_sim_cameras, render_rig
from avapp.sim.render import ConeLayout, SceneRenderer
from avapp.sim.scenario import Pose2D, Scenario, load_scenario

GOAL_RIG_FPS = 30.0


def route_poses(scenario: Scenario, count: int) -> list[Pose2D]:
    """``count`` poses spread along the route, heading along it."""
    route = np.asarray(scenario.route_xy)
    idx = np.linspace(0, len(route) - 2, count).astype(int)
    poses = []
    for i in idx:
        dx, dy = route[i + 1] - route[i]
        poses.append(Pose2D(float(route[i, 0]), float(route[i, 1]), math.atan2(dy, dx)))
    return poses


def parse_sizes(text: str) -> list[tuple[int, int]]:
    sizes = []
    for item in text.split(","):
        w, h = item.lower().split("x")
        sizes.append((int(w), int(h)))
    return sizes


def process_cpu_s(pids: Iterable[int]) -> float:
    """User + system CPU seconds of running processes (Linux /proc; NaN elsewhere)."""
    total = 0.0
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return float("nan")
        total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    return total


def rate_with_workers(rig_renderer: RigRenderer, poses: list[Pose2D], count: int) -> tuple[float, float, float]:
    """Rig frames per second from ``count`` workers, the eight eyes as one request and as the four
    cameras read them; and the CPU seconds per rig frame of the first (this process and the workers)."""
    names = [eye.name for eye in rig_renderer.rig.eyes]
    workers = RenderWorkers(rig_renderer, count)
    try:
        workers.start()
        workers.render_eyes(names, poses[0])  # each worker prepares its eyes
        pids = [os.getpid(), *(p.pid for p in workers.processes if p.pid is not None)]
        c0 = process_cpu_s(pids)
        t0 = time.perf_counter()
        for k, pose in enumerate(poses):
            workers.render_eyes(names, pose, sequence=k)
        rig_s = (time.perf_counter() - t0) / len(poses)
        cpu_s = process_cpu_s(pids) - c0
    finally:
        workers.close()
    current = [poses[0]]
    cameras = make_sim_cameras(rig_renderer, lambda: (current[0], 0.0), render_workers=count)
    try:

        async def read_all() -> float:
            await asyncio.gather(*(camera.read() for camera in cameras.values()))  # start, prepare
            t0 = time.perf_counter()
            for pose in poses:
                current[0] = pose
                await asyncio.gather(*(camera.read() for camera in cameras.values()))
            return (time.perf_counter() - t0) / len(poses)

        cameras_s = asyncio.run(read_all())
    finally:
        for camera in cameras.values():
            camera.close()
    return 1.0 / rig_s, 1.0 / cameras_s, cpu_s / len(poses)


def breakdown_ms(rig_renderer: RigRenderer, poses: list[Pose2D]) -> tuple[float, float, float, float]:
    """Mean ms spent on the floor atlas (per pose, shared by the eyes), and per eye on the floor
    lookup with the background, on the solids, and on the sensor."""
    renderer = rig_renderer.renderer
    atlas = floor = solids = sensor = 0.0
    n = 0
    for k, pose in enumerate(poses):
        t0 = time.perf_counter()
        atlas_image = renderer.build_atlas(pose)
        atlas += time.perf_counter() - t0
        for view in rig_renderer.views.values():
            t0 = time.perf_counter()
            image = np.empty((view.model.height_px, view.model.width_px, 3), dtype=np.uint8)
            renderer.draw_floor(view, atlas_image, image)
            t1 = time.perf_counter()
            renderer._draw_solids(view, pose, image)
            t2 = time.perf_counter()
            renderer._sensor(view, image, k)
            t3 = time.perf_counter()
            floor += t1 - t0
            solids += t2 - t1
            sensor += t3 - t2
            n += 1
    return atlas / len(poses) * 1e3, floor / n * 1e3, solids / n * 1e3, sensor / n * 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="cone-track")
    parser.add_argument("--rig", default="r2g")
    parser.add_argument("--frames", type=int, default=40, help="rig frames per measurement")
    parser.add_argument("--sizes", default="1280x720,640x360", help="render sizes, WxH,...")
    parser.add_argument("--threads", type=int, default=2, help="thread pool size for the threaded run")
    parser.add_argument("--workers", type=int, default=2, help="render processes for the worker runs (0: none)")
    parser.add_argument("--opencv-threads", type=int, default=None, help="cv2.setNumThreads (default: OpenCV's)")
    args = parser.parse_args(argv)
    if args.opencv_threads is not None:
        cv2.setNumThreads(args.opencv_threads)

    scenario = load_scenario(args.scenario)
    rig = load_rig(args.rig)
    t0 = time.perf_counter()
    renderer = SceneRenderer(scenario, seed=0)
    build_s = time.perf_counter() - t0
    poses = route_poses(scenario, args.frames)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)

    def load() -> str:
        return " ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"

    print(f"{cores} cores, load average {load()} (1, 5, 15 min) before the run (other processes slow the rates)")
    print(
        f"{args.scenario}, rig {args.rig} ({len(rig.eyes)} eyes, calibrated "
        f"{rig.eyes[0].width_px}x{rig.eyes[0].height_px}), {args.frames} frames along the route; "
        f"OpenCV threads {cv2.getNumThreads()} (1 in each worker); scene built in {build_s:.2f} s"
    )
    workers = args.workers
    print(f"{'':>10} {'':>7} {'in the process':^35} {f'{workers} worker processes':^26}  goal {GOAL_RIG_FPS:g} rig fps")
    print(
        f"{'size':>10} {'prep s':>7} {'rig fps':>8} {'rig fps':>8} {'cpu ms':>7} {'rig fps':>8} "
        f"{'rig fps':>8} {'4 cams':>8} {'cpu ms':>7} {'rig fps':>8} "
        f"{'atlas':>6} {'floor':>6} {'solids':>6} {'sensor':>6}"
    )
    print(
        f"{'':>10} {'':>7} {'1 thread':>8} {f'{args.threads} thr':>8} {'per eye':>7} {'cpu bnd':>8} "
        f"{'8 eyes':>8} {'fps':>8} {'per eye':>7} {'cpu bnd':>8} "
        f"{'ms/pos':>6} {'ms/eye':>6} {'ms/eye':>6} {'ms/eye':>6}"
    )
    eyes = len(rig.eyes)

    for size in parse_sizes(args.sizes):
        t0 = time.perf_counter()
        rig_renderer = RigRenderer(renderer, rig, render_size=size)
        prep_s = time.perf_counter() - t0
        render_rig(rig_renderer, poses[0])  # warm up
        t0 = time.perf_counter()
        c0 = time.process_time()
        for k, pose in enumerate(poses):
            render_rig(rig_renderer, pose, sequence=k)
        sequential_s = (time.perf_counter() - t0) / len(poses)
        cpu_s = (time.process_time() - c0) / len(poses)
        with ThreadPoolExecutor(max_workers=args.threads) as pool:
            render_rig(rig_renderer, poses[0], executor=pool)
            t0 = time.perf_counter()
            for k, pose in enumerate(poses):
                render_rig(rig_renderer, pose, sequence=k, executor=pool)
            threaded_s = (time.perf_counter() - t0) / len(poses)
        rig_fps = cameras_fps = worker_cpu_s = math.nan
        if workers > 0:
            rig_fps, cameras_fps, worker_cpu_s = rate_with_workers(rig_renderer, poses, workers)
        atlas_ms, floor_ms, solids_ms, sensor_ms = breakdown_ms(rig_renderer, poses[: max(4, len(poses) // 4)])
        rates = [1.0 / sequential_s, 1.0 / threaded_s, rig_fps, cameras_fps]
        best_fps = max(r for r in rates if math.isfinite(r))
        # What the cores could do if the renderer had them to itself: CPU time spread over them.
        cpu_bound_fps = cores / cpu_s
        worker_bound_fps = cores / worker_cpu_s if workers > 0 else math.nan
        verdict = "meets" if best_fps >= GOAL_RIG_FPS else "below"
        if verdict == "below" and max(cpu_bound_fps, worker_bound_fps) >= GOAL_RIG_FPS:
            verdict = "below (CPU time would meet it)"
        print(
            f"{size[0]:>5}x{size[1]:<4} {prep_s:7.2f} {1.0 / sequential_s:8.1f} {1.0 / threaded_s:8.1f} "
            f"{cpu_s / eyes * 1e3:7.2f} {cpu_bound_fps:8.1f} {rig_fps:8.1f} {cameras_fps:8.1f} "
            f"{worker_cpu_s / eyes * 1e3:7.2f} {worker_bound_fps:8.1f} "
            f"{atlas_ms:6.2f} {floor_ms:6.2f} {solids_ms:6.2f} {sensor_ms:6.2f}  {verdict}"
        )
    cones = np.asarray(scenario.cones_xy, dtype=np.float64).reshape(-1, 2)
    knocked = np.arange(len(cones)) % 5 == 0
    t0 = time.perf_counter()
    for k in range(args.frames):
        renderer.drawable(ConeLayout.of(cones + 1e-4 * (k + 1), knocked, 0.01 * k * np.ones(len(cones))))
    layout_ms = (time.perf_counter() - t0) / args.frames * 1e3
    print(f"a moved cone layout ({len(cones)} cones, a fifth knocked over): {layout_ms:.2f} ms to rebuild the solids")
    print(f"load average {load()} after the run")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
