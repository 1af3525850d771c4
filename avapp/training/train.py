"""Training the cone network: label assignment, loss, the epoch loop, validation and ONNX export.

Assignment is YOLOX's SimOTA, re-implemented: a point of any level is a
candidate for a box when it lies in the box or within 2.5 strides of its
centre; each box takes its ``k`` cheapest candidates (``k`` = the sum of its
ten best IoUs, at least one) by cost ``3 (-log IoU) + BCE(score)``, plus a
large cost outside both regions; a point claimed twice goes to its cheapest
box. Loss: ``5 x GIoU`` on the assigned points, BCE of objectness on all
points, and an IoU-aware BCE of the class scores (target: the IoU of the
predicted box) on the assigned ones, each over the number of assigned
points. Optimiser AdamW with a warm-up and a cosine decay, and an
exponential moving average of the weights, which is what is validated and
exported.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from avapp.evaluate import ImageResult, Metrics, compute_metrics
from avapp.pipeline.detector import Boxes, nms, to_blob
from avapp.training.data import Sample, augment, letterboxed
from avapp.training.model import ConeNet, ExportWrapper, flatten, ltrb_to_xyxy


@dataclass
class TrainOptions:
    input_wh: tuple[int, int] = (384, 288)
    width: float = 1.0
    epochs: int = 130
    batch: int = 16
    lr: float = 2e-3
    weight_decay: float = 5e-4
    warmup_epochs: int = 3
    seed: int = 0
    mosaic: float = 0.5
    no_mosaic_last: int = 10  # the last epochs without mosaic, closer to what the detector sees
    ema_decay: float = 0.999
    ema_ramp_updates: int = 2000  # the average's decay grows to ema_decay over about this many steps
    num_classes: int = 1
    log: Callable[[str], None] = field(default=lambda line: print(line, file=sys.stderr, flush=True))


def giou(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(IoU, GIoU) of matching rows of xyxy boxes."""
    lt = torch.max(a[:, :2], b[:, :2])
    rb = torch.min(a[:, 2:], b[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(1)
    area_a = (a[:, 2:] - a[:, :2]).clamp(min=0).prod(1)
    area_b = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(1)
    union = area_a + area_b - inter + 1e-9
    iou = inter / union
    enclose = (torch.max(a[:, 2:], b[:, 2:]) - torch.min(a[:, :2], b[:, :2])).clamp(min=0).prod(1) + 1e-9
    return iou, iou - (enclose - union) / enclose


def pairwise_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    lt = torch.max(a[:, None, :2], b[None, :, :2])
    rb = torch.min(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(2)
    area_a = (a[:, 2:] - a[:, :2]).clamp(min=0).prod(1)
    area_b = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(1)
    return inter / (area_a[:, None] + area_b[None, :] - inter + 1e-9)


@torch.no_grad()
def simota(
    gt: torch.Tensor,
    gt_cls: torch.Tensor,
    pred_xyxy: torch.Tensor,
    pred_score: torch.Tensor,
    points: torch.Tensor,
    strides: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(assigned point indices, their box index) for one image; ``pred_score`` (N, C) after sigmoid."""
    m = len(gt)
    x, y = points[:, 0], points[:, 1]
    in_box = (
        (x[None] > gt[:, None, 0])
        & (x[None] < gt[:, None, 2])
        & (y[None] > gt[:, None, 1])
        & (y[None] < gt[:, None, 3])
    )
    centre = (gt[:, :2] + gt[:, 2:]) / 2
    radius = 2.5 * strides[None]
    in_centre = ((x[None] - centre[:, None, 0]).abs() < radius) & ((y[None] - centre[:, None, 1]).abs() < radius)
    candidate = (in_box | in_centre).any(0)
    cand = torch.nonzero(candidate).squeeze(1)
    if len(cand) == 0:
        return cand, cand
    iou = pairwise_iou(gt, pred_xyxy[cand])
    score = pred_score[cand][:, gt_cls].T.clamp(1e-6, 1 - 1e-6)  # (M, Nc)
    cost = 3.0 * -torch.log(iou + 1e-8) + F.binary_cross_entropy(score, torch.ones_like(score), reduction="none")
    cost = cost + 1e5 * (~(in_box[:, cand] & in_centre[:, cand])).float()
    k = torch.clamp(torch.topk(iou, min(10, len(cand)), dim=1).values.sum(1).int(), min=1)
    matching = torch.zeros_like(cost, dtype=torch.bool)
    for g in range(m):
        idx = torch.topk(cost[g], int(k[g]), largest=False).indices
        matching[g, idx] = True
    multiple = matching.sum(0) > 1
    if multiple.any():
        best = cost[:, multiple].argmin(0)
        matching[:, multiple] = False
        matching[best, torch.nonzero(multiple).squeeze(1)] = True
    point, box = torch.nonzero(matching.T, as_tuple=True)
    return cand[point], box


def detection_loss(
    maps: list[torch.Tensor], targets: Sequence[tuple[torch.Tensor, torch.Tensor]], num_classes: int
) -> tuple[torch.Tensor, dict[str, float]]:
    raw, points, strides = flatten(maps)
    pred_xyxy = ltrb_to_xyxy(raw[..., :4], points, strides)
    obj_logit = raw[..., 4]
    cls_logit = raw[..., 5:]
    obj_target = torch.zeros_like(obj_logit)
    box_losses, cls_losses = [], []
    n_pos = 0
    for b, (gt, gt_cls) in enumerate(targets):
        if len(gt) == 0:
            continue
        score = (torch.sigmoid(obj_logit[b])[:, None] * torch.sigmoid(cls_logit[b])).sqrt()
        idx, box = simota(gt, gt_cls, pred_xyxy[b].detach(), score.detach(), points, strides)
        if len(idx) == 0:
            continue
        n_pos += len(idx)
        iou, g = giou(pred_xyxy[b, idx], gt[box])
        box_losses.append((1.0 - g).sum())
        obj_target[b, idx] = 1.0
        cls_t = torch.zeros(len(idx), num_classes)
        cls_t[torch.arange(len(idx)), gt_cls[box]] = iou.detach().clamp(min=0.0)
        cls_losses.append(F.binary_cross_entropy_with_logits(cls_logit[b, idx], cls_t, reduction="sum"))
    norm = max(n_pos, 1)
    loss_obj = F.binary_cross_entropy_with_logits(obj_logit, obj_target, reduction="sum") / norm
    loss_box = torch.stack(box_losses).sum() / norm if box_losses else obj_logit.sum() * 0.0
    loss_cls = torch.stack(cls_losses).sum() / norm if cls_losses else obj_logit.sum() * 0.0
    total = 5.0 * loss_box + loss_obj + loss_cls
    parts = {"box": loss_box.item(), "obj": loss_obj.item(), "cls": loss_cls.item(), "pos": float(n_pos)}
    return total, parts


class Ema:
    def __init__(self, model: ConeNet, decay: float, ramp_updates: int = 2000) -> None:
        import copy

        self.model: ConeNet = copy.deepcopy(model).eval()
        self.decay = decay
        self.ramp_updates = ramp_updates
        self.updates = 0
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / self.ramp_updates))
        source = model.state_dict()
        for k, v in self.model.state_dict().items():
            if v.dtype.is_floating_point:
                v.mul_(d).add_(source[k].detach(), alpha=1 - d)
            else:
                v.copy_(source[k])


@torch.no_grad()
def predict(
    net: ConeNet, images: Sequence[np.ndarray[Any, Any]], confidence: float = 0.001, batch: int = 16
) -> list[Boxes]:
    """Boxes (input pixels) of letterboxed images, after NMS, from the torch network."""
    wrapper = ExportWrapper(net).eval()
    out: list[Boxes] = []
    for start in range(0, len(images), batch):
        blob = torch.from_numpy(to_blob(images[start : start + batch]))
        p = wrapper(blob).numpy().astype(np.float64)
        for row in p:
            scores = row[:, 4] * row[:, 5:].max(axis=1)
            classes = row[:, 5:].argmax(axis=1).astype(np.int64)
            keep = np.flatnonzero(scores >= confidence)
            keep = keep[np.argsort(-scores[keep])[:3000]]
            xy = row[keep, :2]
            half = row[keep, 2:4] / 2
            boxes = Boxes(np.concatenate([xy - half, xy + half], axis=1), scores[keep], classes[keep])
            out.append(nms(boxes, 0.5, 100))
    return out


def validate(net: ConeNet, samples: Sequence[Sample], input_wh: tuple[int, int], confidence: float = 0.35) -> Metrics:
    boxed = [letterboxed(s, input_wh) for s in samples]
    # Scores from 0.01 and the "all" row only: cheap enough for every epoch, within a
    # thousandth of the full figure (what is left below 0.01 hardly moves the AP).
    found = predict(net, [b[0] for b in boxed], confidence=0.01)
    results = [ImageResult(b[1], b[2], f.xyxy, f.scores, f.classes) for b, f in zip(boxed, found, strict=True)]
    return compute_metrics(results, confidence=confidence, sizes=("all",))


def _batches(n: int, batch: int, rng: np.random.Generator) -> list[np.ndarray[Any, Any]]:
    order = rng.permutation(n)
    return [order[i : i + batch] for i in range(0, n - batch + 1, batch)] or [order]


def _bar(done: int, total: int, width: int = 24) -> str:
    filled = round(width * done / max(total, 1))
    return "#" * filled + "." * (width - filled)


def train(
    net: ConeNet,
    train_samples: Sequence[Sample],
    val_samples: Sequence[Sample],
    opts: TrainOptions,
    history: list[dict[str, float]] | None = None,
    checkpoint: Callable[[ConeNet, int], None] | None = None,
) -> ConeNet:
    """Train ``net`` in place; returns the EMA network (eval mode)."""
    rng = np.random.default_rng(opts.seed)
    torch.manual_seed(opts.seed)
    decay: list[nn.Parameter] = []
    no_decay: list[nn.Parameter] = []
    for name, p in net.named_parameters():
        (no_decay if p.ndim <= 1 or name.endswith(".bias") else decay).append(p)
    optimiser = torch.optim.AdamW(
        [{"params": decay, "weight_decay": opts.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=opts.lr,
        betas=(0.9, 0.999),
    )
    # Channels-last: torch's CPU kernels (depthwise ones above all) run about a fifth faster on it.
    net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    ema = Ema(net, opts.ema_decay, opts.ema_ramp_updates)
    steps_per_epoch = len(_batches(len(train_samples), opts.batch, rng))
    total_steps = steps_per_epoch * opts.epochs
    warmup = max(1, steps_per_epoch * opts.warmup_epochs)
    step = 0
    tty = sys.stderr.isatty()
    start_all = time.perf_counter()
    for epoch in range(opts.epochs):
        net.train()
        started = time.perf_counter()
        mosaic = opts.mosaic if epoch < opts.epochs - opts.no_mosaic_last else 0.0
        losses: list[float] = []
        batches = _batches(len(train_samples), opts.batch, rng)
        for bi, idx in enumerate(batches):
            images, targets = [], []
            for i in idx:
                img, boxes, cls = augment(train_samples, int(i), rng, opts.input_wh, mosaic=mosaic)
                images.append(img)
                targets.append((torch.from_numpy(boxes).float(), torch.from_numpy(cls).long()))
            blob = torch.from_numpy(to_blob(images)).contiguous(memory_format=torch.channels_last)
            lr = opts.lr * (
                step / warmup if step < warmup else 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * step / total_steps))
            )
            for group in optimiser.param_groups:
                group["lr"] = lr
            loss, _parts = detection_loss(net(blob), targets, opts.num_classes)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            optimiser.step()
            ema.update(net)
            step += 1
            losses.append(loss.item())
            if tty:
                sys.stderr.write(
                    f"\repoch {epoch + 1:3d}/{opts.epochs} |{_bar(bi + 1, len(batches))}| loss {np.mean(losses):.3f}"
                )
                sys.stderr.flush()
        line = f"epoch {epoch + 1:3d}/{opts.epochs} |{_bar(1, 1)}| loss {np.mean(losses):.3f}"
        record = {"epoch": float(epoch + 1), "loss": float(np.mean(losses)), "lr": lr}
        if val_samples:
            metrics = validate(ema.model, val_samples, opts.input_wh)
            record.update(map50=metrics.map50, map=metrics.map50_95)
            line += f"  val mAP@.5 {metrics.map50:.3f} mAP@.5:.95 {metrics.map50_95:.3f}"
        elapsed = time.perf_counter() - started
        record["epoch_s"] = elapsed
        line += f"  {elapsed:.1f} s"
        if history is not None:
            history.append(record)
        if tty:
            sys.stderr.write("\r")
        opts.log(line)
        if checkpoint is not None:
            checkpoint(ema.model, epoch + 1)
    opts.log(f"trained {opts.epochs} epochs in {time.perf_counter() - start_all:.0f} s")
    net.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]
    return ema.model.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]


def export_onnx(net: ConeNet, path: Path, input_wh: tuple[int, int]) -> None:
    """The network with its decoding as ONNX (opset 17), batch axis dynamic."""
    import warnings

    wrapper = ExportWrapper(net).eval()
    dummy = torch.zeros(1, 3, input_wh[1], input_wh[0])
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        # The TorchScript exporter is the one that needs no extra packages; its deprecation is known.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper,
            (dummy,),
            str(path),
            input_names=["images"],
            output_names=["output0"],
            dynamic_axes={"images": {0: "batch"}, "output0": {0: "batch"}},
            opset_version=17,
            do_constant_folding=True,
            dynamo=False,
        )


def save_checkpoint(net: ConeNet, path: Path, meta: dict[str, Any]) -> None:
    """Weights in float16 (half the size; training resumes them in float32) and how they were made."""
    state = {k: (v.half() if v.dtype == torch.float32 else v) for k, v in net.state_dict().items()}
    torch.save(
        {"state_dict": state, "num_classes": net.num_classes, "width": net.width, "arch": net.arch, "meta": meta}, path
    )


def load_checkpoint(path: Path) -> tuple[ConeNet, dict[str, Any]]:
    data = torch.load(path, map_location="cpu", weights_only=True)
    net = ConeNet(int(data["num_classes"]), float(data["width"]), str(data.get("arch", "dense")))
    net.load_state_dict({k: (v.float() if v.dtype == torch.float16 else v) for k, v in data["state_dict"].items()})
    return net, dict(data.get("meta", {}))


def set_threads(threads: int) -> None:
    torch.set_num_threads(threads)
    cv2.setNumThreads(1)
