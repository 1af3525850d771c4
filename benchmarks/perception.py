"""Perception: four camera images to cones in odom, stage by stage, beside the study's configuration.

The four left eyes of the r2g rig rendered on cone-track (the simulator's
camera size, 640 x 360; ``--size`` for others) go through the configured
detector as ONE batch: letterbox and blob (pre), ONNX Runtime (inference),
decoding + NMS + mapping back (post), then the floor (``FloorConesNode``:
each box's reference point undistorted and cut with the floor, duplicates
merged) and the pose into odom (projection). Medians over ``--repeats``
cycles. In the same run, the study's configuration: a YOLOv7-tiny-sized
network (about 6 M parameters, untrained: speed does not depend on the
weights; needs torch, the ``train`` extra) at 640 x 480, the four images one
at a time, for the ratio.

Then a 100 Hz task on the event loop, as the control loop runs, for
``--seconds`` without perception and for as long with perception running at
full rate as the app runs it (the detection in an executor, the floor on the
loop; each cycle starts when the last one ends, as the detector node would if
it were never rate-limited): the p99 of how late its ticks came, both in the
same run. Goals (the perception issue): >= 40 Hz,
>= 8x the study's configuration, p99 with perception <= 1.5x without.

    python -m benchmarks.perception [--repeats 40] [--seconds 10] [--threads 2] [--model PATH]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from avapp.camera import load_rig
from avapp.pipeline.detector import ConeBoxes, Detector, cone_boxes_topic, image_boxes, shipped_model_path
from avapp.pipeline.ground import FloorConesNode
from avapp.runtime import Inputs
from avapp.topics import CONES, Bus

Image = npt.NDArray[np.uint8]

GOAL_HZ = 40.0
GOAL_RATIO = 8.0
GOAL_LATENESS_RATIO = 1.5
CONE_HEIGHT_M = 0.07


def render_images(size_wh: tuple[int, int]) -> tuple[list[Image], list[str]]:
    """The four left eyes at cone-track's start pose (a few cones in each)."""
    from avapp.sim.cameras import RigRenderer
    from avapp.sim.render import SceneRenderer
    from avapp.sim.scenario import load_scenario

    scenario = load_scenario("cone-track")
    rig = load_rig("r2g")
    renderer = RigRenderer(SceneRenderer(scenario, seed=0), rig, render_size=size_wh)
    pose = scenario.start
    names = [pair.left.name for pair in rig.pairs]
    return [renderer.render_eye(name, pose, sequence=1) for name in names], [f"camera_{p.name}" for p in rig.pairs]


class Pipeline:
    """Detector + floor + odom, each stage timed."""

    def __init__(self, detector: Detector, frame_ids: Sequence[str]) -> None:
        self.detector = detector
        self.frame_ids = list(frame_ids)
        self.topic = cone_boxes_topic(15.0)
        self.floor = FloorConesNode(load_rig("r2g"), self.topic, cone_height_m=CONE_HEIGHT_M)
        self.bus = Bus((self.topic, CONES))
        self.inputs = Inputs(self.bus, self.floor)
        self.pose = (0.3, -0.2, 0.4)  # odom <- base_link, any pose: the transform's cost is what counts

    def detect(self, images: Sequence[Image]) -> tuple[list[Any], dict[str, float]]:
        """The detector node's work, which it runs in an executor: pre, inference, post."""
        t0 = time.perf_counter()
        blob, fits = self.detector.preprocess(images)
        t1 = time.perf_counter()
        outputs = self.detector.infer(blob)
        t2 = time.perf_counter()
        found = self.detector.postprocess(outputs, fits, [(int(i.shape[0]), int(i.shape[1])) for i in images])
        t3 = time.perf_counter()
        return found, {"pre": (t1 - t0) * 1e3, "infer": (t2 - t1) * 1e3, "post": (t3 - t2) * 1e3}

    def place(self, images: Sequence[Image], found: Sequence[Any]) -> int:
        """The floor node's step, on the event loop: boxes -> cones in base_link -> odom."""
        cycle = [image_boxes(f, 0.0, 1, i, b) for f, i, b in zip(self.frame_ids, images, found, strict=True)]
        self.bus.publish(self.topic, ConeBoxes(0.0, tuple(cycle), "bench", 0.0), 0.0)
        cones = self.floor.step(self.inputs, 0.0)[CONES].cones
        x, y, yaw = self.pose
        c, s = math.cos(yaw), math.sin(yaw)
        xy = np.array([(cone.x_m, cone.y_m) for cone in cones]).reshape(-1, 2)
        _odom = np.column_stack([x + c * xy[:, 0] - s * xy[:, 1], y + s * xy[:, 0] + c * xy[:, 1]])
        return len(cones)

    def run(self, images: Sequence[Image]) -> tuple[dict[str, float], int]:
        t0 = time.perf_counter()
        found, ms = self.detect(images)
        t1 = time.perf_counter()
        n = self.place(images, found)
        t2 = time.perf_counter()
        return {**ms, "floor": (t2 - t1) * 1e3, "total": (t2 - t0) * 1e3}, n


def medians(run: Callable[[], dict[str, float]], repeats: int) -> dict[str, float]:
    for _ in range(3):  # ONNX Runtime's first runs allocate
        run()
    rows = [run() for _ in range(repeats)]
    return {k: statistics.median(r[k] for r in rows) for k in rows[0]}


def study_model(folder: Path) -> Path | None:
    try:
        from avapp.training.model import ConeNet
        from avapp.training.train import export_onnx
    except ImportError:
        return None
    path = folder / "study_640x480.onnx"
    export_onnx(ConeNet(1, 2.25, "dense").eval(), path, (640, 480))
    return path


async def lateness(seconds: float, pipeline: Pipeline | None, images: Sequence[Image]) -> tuple[float, int]:
    """p99 lateness (ms) of a 100 Hz task on this loop, with perception cycling meanwhile (``pipeline``).

    As in the app: the detection in an executor, the floor on the loop; each cycle starts when the
    last one ended.
    """
    from avapp.clock import RealClock, run_periodic

    rate_hz = 100.0
    clock = RealClock()
    late_s: list[float] = []
    start_s = clock.now()
    stop = False
    cycles = 0

    def step(now_s: float) -> None:
        tick = round((now_s - start_s) * rate_hz)
        late_s.append(max(now_s - (start_s + tick / rate_hz), 0.0))

    async def perceive() -> None:
        nonlocal cycles
        loop = asyncio.get_running_loop()
        while pipeline is not None and not stop:
            found, _ = await loop.run_in_executor(None, pipeline.detect, images)
            pipeline.place(images, found)
            cycles += 1
            await asyncio.sleep(0)

    task = asyncio.ensure_future(run_periodic(clock, "bench_loop", rate_hz, step))
    worker = asyncio.ensure_future(perceive())
    await asyncio.sleep(seconds)
    stop = True
    await worker
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    ordered = sorted(late_s)
    return 1e3 * ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))], cycles


def _run_loop(coro: Any) -> Any:
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvloop is a dependency
        return asyncio.run(coro)
    return uvloop.run(coro)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--seconds", type=float, default=10.0, help="each of the two lateness runs")
    parser.add_argument("--threads", type=int, default=2, help="ONNX Runtime intra-op threads")
    parser.add_argument("--size", default="640x360", help="camera image WIDTHxHEIGHT (default: the sim's)")
    parser.add_argument("--model", type=Path, default=None, help="default: the shipped model")
    args = parser.parse_args(argv)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    images, frame_ids = render_images((size[0], size[1]))
    model = args.model or shipped_model_path()
    pipeline = Pipeline(Detector(model, threads=args.threads), frame_ids)
    _, n_cones = pipeline.run(images)
    ours = medians(lambda: pipeline.run(images)[0], args.repeats)
    w, h = pipeline.detector.input_size
    print(f"four {size[0]}x{size[1]} camera images (cone-track, r2g), ONNX Runtime CPU, {args.threads} threads,")
    print(f"median of {args.repeats} cycles; ms for all four images")
    print(f"{'':34s} {'input':>9s} {'pre':>6s} {'infer':>7s} {'post':>6s} {'floor':>6s} {'total':>7s} {'Hz':>6s}")
    print(
        f"{model.name + ' (one batch)':34s} {w:4d}x{h:<4d} {ours['pre']:6.1f} {ours['infer']:7.1f}"
        f" {ours['post']:6.1f} {ours['floor']:6.1f} {ours['total']:7.1f} {1e3 / ours['total']:6.1f}"
        f"   ({n_cones} cones)"
    )
    ratio = math.nan
    with tempfile.TemporaryDirectory() as tmp:
        study = study_model(Path(tmp))
        if study is None:
            print("the study's configuration: needs torch (the train extra) to build; not measured")
        else:
            big = Detector(study, threads=args.threads)

            def singles() -> dict[str, float]:
                t0 = time.perf_counter()
                for image in images:
                    big.detect([image])
                return {"total": (time.perf_counter() - t0) * 1e3}

            theirs = medians(singles, max(5, args.repeats // 4))
            ratio = theirs["total"] / ours["total"]
            print(
                f"{'study: YOLOv7-tiny-sized, 4 x 1':34s} {640:4d}x{480:<4d} {'':6s} {'':7s} {'':6s} {'':6s}"
                f" {theirs['total']:7.1f} {1e3 / theirs['total']:6.1f}   ({ratio:.1f}x slower)"
            )
    alone_ms, _ = _run_loop(lateness(args.seconds, None, images))
    beside_ms, cycles = _run_loop(lateness(args.seconds, pipeline, images))
    print(
        f"100 Hz loop lateness p99: {alone_ms:.2f} ms alone, {beside_ms:.2f} ms with perception at full rate"
        f" ({cycles / args.seconds:.1f} cycles/s beside it; ratio {beside_ms / max(alone_ms, 1e-9):.2f})"
    )
    ok = 1e3 / ours["total"] >= GOAL_HZ and ratio >= GOAL_RATIO and beside_ms <= GOAL_LATENESS_RATIO * alone_ms
    print(
        f"goals: >= {GOAL_HZ:.0f} Hz, >= {GOAL_RATIO:.0f}x the study's configuration, lateness p99 <="
        f" {GOAL_LATENESS_RATIO}x: {'met' if ok else 'not met'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
