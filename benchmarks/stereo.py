"""Stereo obstacles: four pairs at 320 x 240 into obstacles in base_link, stage by stage, and the
100 Hz loop's lateness with the stereo cycles running beside it in an executor.

The four pairs of the r2g rig are rendered once in the boxes scenario at the sim cameras' size
(640 x 360 per eye) and JPEG-encoded at the cameras' quality, as the node reads them; then
``--cycles`` cycles decode, rectify, match, make points, fit the floor and cluster.

The second part is one real-time run of the app (``avapp --sim``, not ``--fast``) on the boxes
scenario for ``--seconds``, with the cameras rendered and the stereo node in it all along; the
node works in alternate windows of ``--window`` s and skips its cycles in the others (the
cameras, the renderers and everything else run the same in both; in the others it passes its
last obstacles on again, so that the watchdog keeps the car standing at the cube on the path,
where it stops in the first window, and the run lasts). Each control tick's lateness
(its wake-up after its slot on the controller's 100 Hz schedule) is put in the window it fell
in, so that stereo on and off are compared in the same run, the same scenario and the same
machine load (which drifts over seconds, not over alternate windows); the first
``SETTLE_S`` of each window, when the other side's last cycle may still run, is left out.
Slots a late tick ran past (skipped, not burst) are counted as missed, per window.

    python -m benchmarks.stereo [--cycles N] [--seconds S] [--window W]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from avapp.camera import load_rig
from avapp.messages import CompressedImage, ObstacleList
from avapp.pipeline.stereo import StageTimes, StereoConfig, StereoObstacles, decode_pair
from avapp.runtime import Inputs, Outputs
from avapp.sim.cameras import RigRenderer
from avapp.sim.render import SceneRenderer
from avapp.sim.scenario import Pose2D, load_scenario
from avapp.topics import CONTROL_COMMAND, OBSTACLES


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


# Ticks this soon after a window's start are left out: a stereo cycle begun just before may still run.
SETTLE_S = 0.3


def tick_lateness_s(ticks_s: list[float], period_s: float) -> list[tuple[float, float, int]]:
    """(tick time, lateness, slot) of each tick of a periodic task, from its wake-up times.

    The schedule is ``run_periodic``'s: slot n at ``t0 + n period``, the next slot after
    a tick the following one, or the one the tick ran into when it was late (missed slots
    are skipped, not burst). ``t0`` is the first tick's (so the first is 0 late).
    """
    if not ticks_s:
        return []
    t0 = ticks_s[0]
    out = [(t0, 0.0, 0)]
    slot = 0
    for t in ticks_s[1:]:
        slot = max(slot + 1, math.floor((out[-1][0] - t0) / period_s + 1e-9))
        out.append((t, t - (t0 + slot * period_s), slot))
    return out


def windowed_run(seconds: float, window_s: float, overrides: tuple[str, ...]) -> dict[str, Any]:
    """One real-time run with the stereo node gated in alternate windows: each window's control lateness."""
    from avapp import log
    from avapp.app import build_app
    from avapp.config import load_config
    from avapp.pipeline.stereo import StereoNode
    from avapp.platform import RunOptions
    from avapp.sim.platform import TRUTH_PERCEPTION

    log.configure("warning")
    config = load_config(None, [TRUTH_PERCEPTION, "sim.cameras.enabled=true", "stereo.enabled=true", *overrides])
    with tempfile.TemporaryDirectory() as out:
        app = build_app(config, RunOptions(scenario="boxes", duration_s=seconds, seed=0, out_dir=Path(out)))
        node = app.node("stereo")
        assert isinstance(node, StereoNode)
        work = node.step
        cycles = {True: 0, False: 0}

        def stereo_on(now_s: float) -> bool:
            return int(now_s // window_s) % 2 == 0

        last: list[ObstacleList] = []

        async def gated(inputs: Inputs, now_s: float) -> Outputs:
            if not stereo_on(now_s):
                # No work; the last obstacles again, restamped, so that the watchdog still holds the car
                # at the cube (it stands there from the first window on: in base_link they stay put).
                return {OBSTACLES: replace(last[-1], stamp_s=now_s - 0.1)} if last else {}
            cycles[True] += 1
            out = await work(inputs, now_s)
            if isinstance(listed := out.get(OBSTACLES), ObstacleList):
                last.append(listed)
            return out

        node.step = gated  # type: ignore[method-assign]
        # The controller's ticks on the app's clock (the windows' clock): when each step began.
        controller = app.node("controller")
        control_step = controller.step
        ticks_s: list[float] = []

        def timed_step(inputs: Inputs, now_s: float) -> Outputs:
            ticks_s.append(now_s)
            return control_step(inputs, now_s)  # type: ignore[return-value]

        controller.step = timed_step  # type: ignore[method-assign]
        load_before = os.getloadavg()
        code = asyncio.run(app.run())
        if code != 0:
            raise SystemExit(f"the run failed with exit code {code}")
        summary = json.loads((Path(out) / "summary.json").read_text())
    late: dict[bool, list[float]] = {True: [], False: []}
    missed = {True: 0, False: 0}  # slots skipped: the tick before ran past them
    period_s = CONTROL_COMMAND.period_s
    ticks = tick_lateness_s(ticks_s, period_s)
    for (t, lateness, slot), (_, _, before) in zip(ticks[1:], ticks, strict=False):
        if t % window_s >= SETTLE_S:
            late[stereo_on(t)].append(lateness)
        for skipped in range(before + 1, slot):
            due_s = ticks[0][0] + skipped * period_s
            if due_s % window_s >= SETTLE_S:
                missed[stereo_on(due_s)] += 1
    return {
        "late": late,
        "missed": missed,
        "cycles": cycles[True],
        "load": (load_before, os.getloadavg()),
        "overruns": summary["control_overruns"],
        "collisions": summary["collisions"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--cycles", type=int, default=30)
    parser.add_argument("--seconds", type=float, default=20.0, help="the real-time run's length")
    parser.add_argument("--window", type=float, default=2.0, help="stereo on and off in alternate windows this long")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="settings of the run")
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
    result = windowed_run(args.seconds, args.window, tuple(args.set))
    (b1, b5, _), (a1, a5, _) = result["load"]
    print(
        f"one real-time run, boxes scenario, {args.seconds:g} s, stereo in alternate {args.window:g} s windows"
        f" ({result['cycles']} cycles = {result['cycles'] / (args.seconds / 2):.1f} Hz while on); the run's control"
        f" overruns {result['overruns']}; load average (1, 5 min) {b1:.2f} {b5:.2f} before, {a1:.2f} {a5:.2f} after"
    )
    print(f"{'control tick lateness':30s} {'ticks':>6s} {'missed':>7s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s}")
    for label, on in (("stereo off", False), ("stereo on", True)):
        late = np.array(result["late"][on]) * 1e3
        print(
            f"  {label:28s} {len(late):6d} {result['missed'][on]:7d} {np.percentile(late, 50):8.2f}"
            f" {np.percentile(late, 99):8.2f} {late.max():8.2f}"
        )


if __name__ == "__main__":
    main()
