"""``avapp train``: train the cone detector (or fine-tune it) and export it to ONNX.

    avapp train --data DATASET [--epochs 130] [--synthetic 240] [--out DIR]
    avapp train --finetune avapp/models/cones.pt --data MY_FOLDER [--epochs 30]

``DATASET`` is a YOLO folder: ``images/train`` + ``labels/train`` (and
``images/val`` + ``labels/val`` for the per-epoch validation), or one folder
with ``images/`` and ``labels/`` (then a seeded fifth of it validates).
``--synthetic N`` adds N rendered frames of the simulator (``synth.py``) to
the training images; ``--synthetic-val N`` renders another N with another
seed, kept apart, and reports the exported model's metrics on them. The
output folder gets ``cones.onnx`` (batch axis dynamic), ``cones.pt`` (the
weights, for fine-tuning), ``history.csv`` (loss and val mAP per epoch) and
``metrics.json``. Runs on the CPU (``--threads``), the same for a seed.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from avapp.evaluate import Metrics
    from avapp.pipeline.detector import ImageDetector
    from avapp.training.data import Sample
    from avapp.training.model import ConeNet

Image = npt.NDArray[np.uint8]
FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if w % 32 or h % 32 or w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"{text}: width and height must be positive multiples of 32")
    return w, h


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="avapp train", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="YOLO data set (images/train, labels/train, ...)")
    p.add_argument("--finetune", type=Path, default=None, help="start from this checkpoint (cones.pt; or its .onnx)")
    p.add_argument("--out", type=Path, default=Path("runs/train"), help="output folder (default runs/train)")
    p.add_argument("--input", type=_size, default=None, help="model input WIDTHxHEIGHT (default 384x288)")
    p.add_argument(
        "--export-input",
        type=_size,
        default=None,
        help="input WIDTHxHEIGHT of the exported model (default: the training input, or the checkpoint's export"
        " size with --finetune; the network is fully convolutional)",
    )
    p.add_argument("--width", type=float, default=1.0, help="channel multiplier of the network (default 1.0)")
    p.add_argument(
        "--arch",
        choices=("dense", "lite"),
        default="lite",
        help="network: lite (depthwise separable strided and head convolutions, hard-swish; the shipped one) or"
        " dense (full convolutions, SiLU: about twice the inference time)",
    )
    p.add_argument("--epochs", type=int, default=None, help="default 130; 30 with --finetune")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=None, help="peak learning rate (default 2e-3; 5e-4 with --finetune)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--synthetic", type=int, default=None, help="rendered sim frames added (default 240; 0 with --finetune)"
    )
    p.add_argument("--synthetic-val", type=int, default=0, help="held-out rendered frames evaluated at the end")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="CPU threads for torch (default 1: on a shared machine more threads spin)",
    )
    p.add_argument("--export-every", type=int, default=0, help="also export ONNX every N epochs (to OUT/epochs/)")
    p.add_argument(
        "--ema-ramp", type=int, default=2000, help="steps over which the weight average's decay grows (default 2000)"
    )
    p.add_argument("--limit", type=int, default=0, help="use only the first N training images (quick checks)")
    return p.parse_args(list(argv))


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        import torch  # noqa: F401 - only to give a clear line when it is missing
    except ImportError:
        print("avapp train: needs torch: pip install 'avapp[train]' (torch==2.13.0)", file=sys.stderr)
        return 2
    from avapp.errors import ConfigError

    try:
        return _run(args)
    except (ConfigError, ValueError, FileNotFoundError) as error:
        print(f"avapp train: {error}", file=sys.stderr)
        return 2


def _split_folder(args: argparse.Namespace, input_wh: tuple[int, int]) -> tuple[list[Sample], list[Sample]]:
    from avapp.training.data import load_folder

    data: Path = args.data
    if (data / "images" / "train").is_dir():
        train = load_folder(data, "train", input_wh)
        val = load_folder(data, "val", input_wh) if (data / "images" / "val").is_dir() else []
        return train, val
    everything = load_folder(data, "", input_wh)
    order = np.random.default_rng(args.seed).permutation(len(everything))
    n_val = len(everything) // 5 if len(everything) >= 5 else 0
    val = [everything[i] for i in order[:n_val]]
    train = [everything[i] for i in order[n_val:]]
    return train, val


def _run(args: argparse.Namespace) -> int:
    from avapp.evaluate import format_table
    from avapp.training import synth
    from avapp.training.data import fit_sample
    from avapp.training.model import ConeNet
    from avapp.training.train import TrainOptions, export_onnx, load_checkpoint, save_checkpoint, set_threads, train

    set_threads(args.threads)
    finetune: Path | None = args.finetune
    meta: dict[str, object] = {}
    if finetune is not None:
        ckpt = finetune.with_suffix(".pt") if finetune.suffix == ".onnx" else finetune
        if not ckpt.is_file():
            print(
                f"avapp train: --finetune {finetune}: no checkpoint {ckpt} (the weights beside the model)",
                file=sys.stderr,
            )
            return 2
        net, meta = load_checkpoint(ckpt)
        stored = meta.get("input_wh", [384, 288])
        assert isinstance(stored, list)
        input_wh: tuple[int, int] = args.input or (int(stored[0]), int(stored[1]))
        exported = meta.get("export_wh")
        if args.export_input is None and isinstance(exported, list):
            args.export_input = (int(exported[0]), int(exported[1]))
    else:
        input_wh = args.input or (384, 288)
        net = ConeNet(1, args.width, args.arch)
    epochs = args.epochs if args.epochs is not None else (30 if finetune else 130)
    lr = args.lr if args.lr is not None else (5e-4 if finetune else 2e-3)
    n_synth = args.synthetic if args.synthetic is not None else (0 if finetune else 240)

    log = _logger(args.out)
    started = time.perf_counter()
    train_samples, val_samples = _split_folder(args, input_wh)
    if args.limit:
        train_samples = train_samples[: args.limit]
        val_samples = val_samples[: max(1, args.limit // 2)]
    if not train_samples:
        raise ValueError(f"{args.data}: no training images")
    num_classes = 1 + max([int(c) for s in train_samples for c in s.classes] + [0])
    if num_classes != net.num_classes:
        net = _with_classes(net, num_classes)
    log(f"{len(train_samples)} training images, {len(val_samples)} val images from {args.data}; input {input_wh}")
    if n_synth:
        t0 = time.perf_counter()
        for frame in synth.render_frames(
            seed=args.seed, scenes=max(1, n_synth // 12), frames_per_scene=12, min_height_px=5.0
        ):
            classes = np.zeros(len(frame.xyxy), dtype=np.int64)
            train_samples.append(fit_sample(frame.image, frame.xyxy, classes, frame.name, input_wh))
        log(f"{n_synth} synthetic frames rendered in {time.perf_counter() - t0:.0f} s")
    params = sum(p.numel() for p in net.parameters())
    log(f"network: {net.arch}, {params / 1e6:.2f} M parameters, width {net.width}, seed {args.seed}, {epochs} epochs")
    opts = TrainOptions(
        input_wh=input_wh,
        width=net.width,
        epochs=epochs,
        batch=args.batch,
        lr=lr,
        seed=args.seed,
        num_classes=num_classes,
        warmup_epochs=1 if finetune else 3,
        no_mosaic_last=min(15, epochs // 5),
        ema_ramp_updates=max(1, args.ema_ramp),
        log=log,
    )
    history: list[dict[str, float]] = []

    def checkpoint(model: ConeNet, epoch: int) -> None:
        if args.export_every and epoch % args.export_every == 0 and epoch < epochs:
            export_onnx(model, args.out / "epochs" / f"cones_{epoch:03d}.onnx", input_wh)

    best = train(net, train_samples, val_samples, opts, history, checkpoint)
    # The weights are kept in float16 (cones.pt): export and measure those, so that the
    # ONNX file is the one a re-export of the checkpoint gives.
    best.load_state_dict({k: v.half().float() if v.is_floating_point() else v for k, v in best.state_dict().items()})
    train_s = time.perf_counter() - started
    args.out.mkdir(parents=True, exist_ok=True)
    onnx_path = args.out / "cones.onnx"
    export_wh: tuple[int, int] = args.export_input or input_wh
    export_onnx(best, onnx_path, export_wh)
    meta = {
        "input_wh": list(input_wh),
        "export_wh": list(export_wh),
        "epochs": epochs,
        "seed": args.seed,
        "synthetic": n_synth,
        "data": str(args.data),
        "finetuned_from": str(finetune) if finetune else "",
        "train_s": round(train_s, 1),
        "params": params,
    }
    save_checkpoint(best, args.out / "cones.pt", meta)
    with (args.out / "history.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=sorted({k for r in history for k in r}))
        writer.writeheader()
        writer.writerows(history)
    results: dict[str, object] = {"meta": meta}
    from avapp.pipeline.detector import Detector

    detector = Detector(onnx_path, confidence=0.001)
    if val_samples:
        metrics = _evaluate(detector, [(s.image, s.xyxy, s.classes) for s in val_samples])
        log(format_table(metrics, "val (ONNX)"))
        results["val"] = {"map50": metrics.map50, "map50_95": metrics.map50_95, "by_size": metrics.by_size}
    if args.synthetic_val:
        frames = [
            (f.image, f.xyxy, np.zeros(len(f.xyxy), dtype=np.int64))
            for f in synth.render_frames(
                seed=args.seed + 1000, scenes=max(1, args.synthetic_val // 12), frames_per_scene=12, min_height_px=10.0
            )
        ]
        metrics = _evaluate(detector, frames)
        log(format_table(metrics, "held-out sim renders (ONNX)"))
        results["sim"] = {"map50": metrics.map50, "map50_95": metrics.map50_95, "by_size": metrics.by_size}
    (args.out / "metrics.json").write_text(json.dumps(results, indent=1, default=float))
    log(f"wrote {onnx_path} ({onnx_path.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - started:.0f} s")
    return 0


def _evaluate(detector: ImageDetector, items: Sequence[tuple[Image, FloatArray, IntArray]]) -> Metrics:
    from avapp.evaluate import ImageResult, compute_metrics

    results = []
    for start in range(0, len(items), 8):
        chunk = items[start : start + 8]
        found = detector.detect([c[0] for c in chunk])
        for (_, gt, cls), boxes in zip(chunk, found, strict=True):
            results.append(ImageResult(gt, cls, boxes.xyxy, boxes.scores, boxes.classes))
    return compute_metrics(results, confidence=0.35)


def _with_classes(net: ConeNet, num_classes: int) -> ConeNet:
    """The same network with a class layer for ``num_classes`` (fresh weights there)."""
    from torch import nn

    from avapp.training.model import Head

    for head in net.heads:
        assert isinstance(head, Head)
        conv = nn.Conv2d(head.cls.in_channels, num_classes, 1)
        assert conv.bias is not None
        nn.init.constant_(conv.bias, -2.0)
        head.cls = conv
    net.num_classes = num_classes
    return net


def _logger(out: Path) -> Callable[[str], None]:
    out.mkdir(parents=True, exist_ok=True)
    handle = (out / "train.log").open("a")

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)
        handle.write(line + "\n")
        handle.flush()

    return log


if __name__ == "__main__":
    sys.exit(main())
