"""Detector speed: four camera images to boxes, per model and input size, on this machine's CPU.

For each model: letterboxing and blob (pre), ONNX Runtime (inference) and
decoding + NMS + mapping back (post), median over ``--repeats`` cycles of
four 640 x 360 images as ONE batch, and the same four images as four
single-image runs. The shipped model is always measured; with torch
installed (the ``train`` extra), untrained networks of other widths and
input sizes are exported and measured too (speed does not depend on the
weights), both networks (``lite``, ``dense``), among them a dense network of
YOLOv7-tiny's size (about 6 M parameters) at 640 x 480, the study's configuration.

    python -m benchmarks.detector_speed [--repeats 30] [--threads 2] [--variants]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from avapp.pipeline.detector import Detector, shipped_model_path

Image = npt.NDArray[np.uint8]


def _images() -> list[Image]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (360, 640, 3), dtype=np.uint8) for _ in range(4)]


def measure(detector: Detector, images: Sequence[Image], repeats: int) -> dict[str, float]:
    """Median ms of pre, inference, post and total for one batch of all images, and for single runs."""
    times: dict[str, list[float]] = {"pre": [], "infer": [], "post": [], "batch": [], "singles": []}
    sizes = [(int(i.shape[0]), int(i.shape[1])) for i in images]
    for k in range(repeats + 2):
        t0 = time.perf_counter()
        blob, fits = detector.preprocess(images)
        t1 = time.perf_counter()
        outputs = detector.infer(blob)
        t2 = time.perf_counter()
        detector.postprocess(outputs, fits, sizes)
        t3 = time.perf_counter()
        for image in images:
            detector.detect([image])
        t4 = time.perf_counter()
        if k >= 2:  # the first runs warm up ONNX Runtime's allocations
            for key, value in zip(times, (t1 - t0, t2 - t1, t3 - t2, t3 - t0, t4 - t3), strict=True):
                times[key].append(value * 1000.0)
    return {key: statistics.median(values) for key, values in times.items()}


def _variants(folder: Path) -> list[tuple[str, Path]]:
    from avapp.training.model import ConeNet
    from avapp.training.train import export_onnx

    out = []
    variants = (
        ("lite", 1.0, (320, 256)),
        ("lite", 1.0, (352, 256)),
        ("lite", 1.0, (416, 320)),
        ("lite", 1.25, (384, 288)),
        ("dense", 1.0, (320, 256)),
        ("dense", 1.0, (416, 320)),
    )
    for arch, width, size in variants:
        path = folder / f"{arch}_w{width}_{size[0]}x{size[1]}.onnx"
        export_onnx(ConeNet(1, width, arch).eval(), path, size)
        out.append((f"{arch} width {width}", path))
    path = folder / "study_640x480.onnx"
    net = ConeNet(1, 2.25, "dense").eval()
    export_onnx(net, path, (640, 480))
    out.append((f"YOLOv7-tiny-sized ({sum(p.numel() for p in net.parameters()) / 1e6:.1f} M)", path))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2, help="ONNX Runtime intra-op threads")
    parser.add_argument("--variants", action="store_true", help="also other widths and sizes (needs torch)")
    args = parser.parse_args(argv)
    images = _images()
    models: list[tuple[str, Path]] = []
    if shipped_model_path().is_file():
        models.append(("shipped", shipped_model_path()))
    with tempfile.TemporaryDirectory() as tmp:
        if args.variants:
            models += _variants(Path(tmp))
        print(f"four 640x360 images, ONNX Runtime CPU, {args.threads} threads, median of {args.repeats} cycles")
        print(
            f"{'model':34s} {'input':>9s} {'MB':>5s} {'pre':>6s} {'infer':>7s} {'post':>6s}"
            f" {'batch':>7s} {'4 x 1':>7s} {'Hz':>6s}"
        )
        for name, path in models:
            detector = Detector(path, threads=args.threads)
            m = measure(detector, images, args.repeats)
            w, h = detector.input_size
            print(
                f"{name:34s} {w:4d}x{h:<4d} {path.stat().st_size / 1e6:5.1f} {m['pre']:6.1f} {m['infer']:7.1f}"
                f" {m['post']:6.1f} {m['batch']:7.1f} {m['singles']:7.1f} {1000.0 / m['batch']:6.1f}"
            )
    print("times in ms for all four images; batch = pre + infer + post; 4 x 1 = four single-image runs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
