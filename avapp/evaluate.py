"""``avapp evaluate MODEL FOLDER``: a detector's precision, recall and mAP on a YOLO-format folder.

``FOLDER`` holds ``images/`` and ``labels/`` (one ``class cx cy w h`` line
per box, normalised; an empty file is an image without cones), or is a
data set root whose ``images/val`` and ``labels/val`` are used (``--split``).
``MODEL`` is an ONNX file, ``shipped`` (the package's model) or ``classical``
(the colour-and-shape baseline).

Metrics follow COCO: detections of each class sorted by score, each matched
greedily to the unmatched ground-truth box it overlaps most (IoU at least
the threshold), average precision as the mean of the interpolated precision
at 101 recall points (0, 0.01, ..., 1), mAP@.5 at IoU 0.5 and mAP@.5:.95
averaged over IoU 0.50, 0.55, ..., 0.95. Sizes: small < 32^2 px, medium <
96^2 px, large by box area in the image's own pixels; in a size's row,
ground truth of the other sizes is ignored (a detection matched to it does
not count) and so are unmatched detections of the other sizes. Precision
and recall are at the detector's confidence threshold and IoU 0.5.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from avapp.errors import ConfigError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

IOU_THRESHOLDS = np.round(np.arange(0.5, 0.951, 0.05), 2)
RECALL_POINTS = np.linspace(0.0, 1.0, 101)
SIZE_RANGES: dict[str, tuple[float, float]] = {
    "all": (0.0, math.inf),
    "small": (0.0, 32.0**2),
    "medium": (32.0**2, 96.0**2),
    "large": (96.0**2, math.inf),
}
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp")
# Scores kept for the PR curve and the metrics: below any threshold a user picks.
EVAL_CONFIDENCE = 0.001


@dataclass(frozen=True)
class ImageResult:
    """One image: ground truth and detections, both ``xyxy`` in the image's pixels."""

    gt_xyxy: FloatArray
    gt_classes: IntArray
    det_xyxy: FloatArray
    det_scores: FloatArray
    det_classes: IntArray
    image_wh: tuple[int, int] = (0, 0)


def box_iou(a: FloatArray, b: FloatArray) -> FloatArray:
    """IoU matrix (len(a), len(b)) of xyxy boxes."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0.0, None), axis=2)
    area_a = np.prod(a[:, 2:] - a[:, :2], axis=1)
    area_b = np.prod(b[:, 2:] - b[:, :2], axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    out: FloatArray = np.where(union > 0.0, inter / np.where(union > 0.0, union, 1.0), 0.0)
    return out


def _area(xyxy: FloatArray) -> FloatArray:
    out: FloatArray = np.prod(np.clip(xyxy[:, 2:] - xyxy[:, :2], 0.0, None), axis=1)
    return out


@dataclass
class _Matches:
    """Detections of one class over all images: score, and per IoU threshold tp / ignored."""

    scores: list[FloatArray] = field(default_factory=list)
    tp: list[npt.NDArray[np.bool_]] = field(default_factory=list)  # (n, T)
    ignored: list[npt.NDArray[np.bool_]] = field(default_factory=list)  # (n, T)
    n_gt: int = 0


def _match_image(
    gt: FloatArray, det: FloatArray, scores: FloatArray, size: tuple[float, float], min_height_px: float = 0.0
) -> tuple[FloatArray, npt.NDArray[np.bool_], npt.NDArray[np.bool_], int]:
    """COCO matching of one image and class: (scores sorted, tp (n, T), ignored (n, T), counted gt)."""
    order = np.argsort(-scores, kind="stable")
    det, scores = det[order], scores[order]
    gt_area = _area(gt)
    gt_ignore = (gt_area < size[0]) | (gt_area >= size[1]) | (gt[:, 3] - gt[:, 1] < min_height_px)
    # Non-ignored ground truth is preferred: sort it first, as COCO does.
    gt_order = np.argsort(gt_ignore, kind="stable")
    gt, gt_ignore = gt[gt_order], gt_ignore[gt_order]
    iou = box_iou(det, gt)
    n_t = len(IOU_THRESHOLDS)
    tp = np.zeros((len(det), n_t), dtype=bool)
    ignored = np.zeros((len(det), n_t), dtype=bool)
    det_area = _area(det)
    det_out = (det_area < size[0]) | (det_area >= size[1]) | (det[:, 3] - det[:, 1] < min_height_px)
    for t, threshold in enumerate(IOU_THRESHOLDS):
        taken = np.zeros(len(gt), dtype=bool)
        for d in range(len(det)):
            best, best_iou = -1, min(float(threshold), 1.0 - 1e-10)
            for g in range(len(gt)):
                if taken[g]:
                    continue
                # Once a real match is found, an ignored box cannot take it over.
                if best > -1 and not gt_ignore[best] and gt_ignore[g]:
                    break
                if iou[d, g] < best_iou:
                    continue
                best, best_iou = g, iou[d, g]
            if best >= 0:
                taken[best] = True
                ignored[d, t] = gt_ignore[best]
                tp[d, t] = not gt_ignore[best]
            else:
                ignored[d, t] = det_out[d]
    return scores, tp, ignored, int(np.count_nonzero(~gt_ignore))


def average_precision(recall: FloatArray, precision: FloatArray) -> float:
    """COCO's 101-point interpolated AP from a PR curve in score order."""
    if len(recall) == 0:
        return 0.0
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    idx = np.searchsorted(recall, RECALL_POINTS, side="left")
    values = np.where(idx < len(envelope), envelope[np.minimum(idx, len(envelope) - 1)], 0.0)
    return float(np.mean(values))


@dataclass(frozen=True)
class ClassCurve:
    """PR curve of one class at IoU 0.5: scores descending, precision and recall after each."""

    scores: FloatArray
    precision: FloatArray
    recall: FloatArray
    n_gt: int


@dataclass(frozen=True)
class Metrics:
    precision: float
    recall: float
    map50: float
    map50_95: float
    by_size: dict[str, tuple[float, float, int]]  # size -> (mAP@.5, mAP@.5:.95, ground-truth boxes)
    curves: dict[int, ClassCurve]
    n_images: int
    n_gt: int
    confidence: float


def compute_metrics(
    results: Sequence[ImageResult],
    *,
    confidence: float,
    sizes: Sequence[str] = tuple(SIZE_RANGES),
    min_height_px: float = 0.0,
) -> Metrics:
    """Every figure of the module docstring for ``results``; P and R at ``confidence``.

    ``min_height_px`` is a detection range: ground truth lower than that is
    ignored, and so are unmatched detections lower than that (as a size row).

    ``sizes`` limits the size rows computed ("all" is always computed).
    """
    classes = sorted({int(c) for r in results for c in r.gt_classes} | {int(c) for r in results for c in r.det_classes})
    by_size: dict[str, tuple[float, float, int]] = {}
    curves: dict[int, ClassCurve] = {}
    for size_name, size in SIZE_RANGES.items():
        if size_name != "all" and size_name not in sizes:
            by_size[size_name] = (math.nan, math.nan, 0)
            continue
        ap = np.zeros((len(classes), len(IOU_THRESHOLDS)))
        valid = np.zeros(len(classes), dtype=bool)
        total_gt = 0
        for ci, cls in enumerate(classes):
            m = _Matches()
            for r in results:
                gsel, dsel = r.gt_classes == cls, r.det_classes == cls
                s, tp, ign, n = _match_image(r.gt_xyxy[gsel], r.det_xyxy[dsel], r.det_scores[dsel], size, min_height_px)
                m.scores.append(s)
                m.tp.append(tp)
                m.ignored.append(ign)
                m.n_gt += n
            total_gt += m.n_gt
            if m.n_gt == 0:
                continue
            valid[ci] = True
            scores = np.concatenate(m.scores) if m.scores else np.zeros(0)
            tp = np.concatenate(m.tp) if m.tp else np.zeros((0, len(IOU_THRESHOLDS)), dtype=bool)
            ign = np.concatenate(m.ignored) if m.ignored else np.zeros_like(tp)
            order = np.argsort(-scores, kind="mergesort")
            scores, tp, ign = scores[order], tp[order], ign[order]
            for t in range(len(IOU_THRESHOLDS)):
                keep = ~ign[:, t]
                tps = np.cumsum(tp[keep, t])
                fps = np.cumsum(~tp[keep, t])
                recall = tps / m.n_gt
                precision = tps / np.maximum(tps + fps, 1)
                ap[ci, t] = average_precision(recall, precision)
                if size_name == "all" and t == 0:
                    curves[cls] = ClassCurve(scores[keep], precision, recall, m.n_gt)
        if valid.any():
            by_size[size_name] = (float(ap[valid, 0].mean()), float(ap[valid].mean()), total_gt)
        else:
            by_size[size_name] = (math.nan, math.nan, 0)
    tp_total = fp_total = 0
    n_gt = sum(curve.n_gt for curve in curves.values())  # without the ignored ones
    for curve in curves.values():
        above = curve.scores >= confidence
        k = int(np.count_nonzero(above))
        if k:
            n_tp = round(float(curve.recall[k - 1]) * curve.n_gt)
            tp_total += n_tp
            fp_total += k - n_tp
    # Detections of classes without ground truth are all false positives.
    for r in results:
        for cls in {int(c) for c in r.det_classes} - set(curves):
            fp_total += int(np.count_nonzero((r.det_classes == cls) & (r.det_scores >= confidence)))
    p_at = tp_total / (tp_total + fp_total) if tp_total + fp_total else 0.0
    r_at = tp_total / n_gt if n_gt else 0.0
    all_map50, all_map, _ = by_size["all"]
    return Metrics(p_at, r_at, all_map50, all_map, by_size, curves, len(results), n_gt, confidence)


def best_f1_threshold(curve: ClassCurve) -> tuple[float, float]:
    """The confidence threshold of the highest F1 on a PR curve, and that F1."""
    if len(curve.scores) == 0:
        return 0.5, 0.0
    f1 = 2.0 * curve.precision * curve.recall / np.maximum(curve.precision + curve.recall, 1e-12)
    # The last detection of a run of equal scores is where a threshold can cut.
    i = int(np.argmax(f1))
    return float(curve.scores[i]), float(f1[i])


# --- data ------------------------------------------------------------------------------------


def find_split(folder: Path, split: str) -> tuple[Path, Path]:
    """(images dir, labels dir) of ``folder``: itself if it has ``images/``, else ``images/<split>``."""
    images, labels = folder / "images", folder / "labels"
    if images.is_dir() and any(p.suffix.lower() in IMAGE_SUFFIXES for p in images.iterdir()):
        return images, labels
    if (images / split).is_dir():
        return images / split, labels / split
    raise ConfigError(f"{folder}: no images/ or images/{split}/ with images (YOLO layout: images/, labels/)")


def list_images(images: Path) -> list[Path]:
    return sorted(p for p in images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def read_labels(path: Path, width_px: int, height_px: int) -> tuple[FloatArray, IntArray]:
    """YOLO label file -> (xyxy in pixels, classes); a missing file is an image without boxes."""
    if not path.exists():
        return np.zeros((0, 4)), np.zeros(0, dtype=np.int64)
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 5:
            raise ConfigError(f"{path}:{number}: expected 'class cx cy w h', got {line.strip()!r}")
        try:
            rows.append([float(v) for v in parts[:5]])
        except ValueError:
            raise ConfigError(f"{path}:{number}: not numbers: {line.strip()!r}") from None
    if not rows:
        return np.zeros((0, 4)), np.zeros(0, dtype=np.int64)
    a = np.array(rows)
    cx, cy, w, h = a[:, 1] * width_px, a[:, 2] * height_px, a[:, 3] * width_px, a[:, 4] * height_px
    xyxy = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    return xyxy, a[:, 0].astype(np.int64)


def write_predictions(path: Path, xyxy: FloatArray, scores: FloatArray, classes: IntArray, w: int, h: int) -> None:
    """YOLO txt with the confidence last: ``cls cx cy w h conf``, normalised."""
    lines = []
    for (x1, y1, x2, y2), s, c in zip(xyxy, scores, classes, strict=True):
        lines.append(
            f"{int(c)} {(x1 + x2) / 2 / w:.6f} {(y1 + y2) / 2 / h:.6f} {(x2 - x1) / w:.6f} {(y2 - y1) / h:.6f} {s:.5f}"
        )
    path.write_text("".join(line + "\n" for line in lines))


# --- report ----------------------------------------------------------------------------------


def format_table(metrics: Metrics, name: str) -> str:
    lines = [
        f"{name}: {metrics.n_images} images, {metrics.n_gt} boxes",
        f"{'':8s} {'P':>6s} {'R':>6s} {'mAP@.5':>8s} {'mAP@.5:.95':>11s}",
        f"{'all':8s} {metrics.precision:6.3f} {metrics.recall:6.3f} {metrics.map50:8.3f} {metrics.map50_95:11.3f}"
        f"   (P, R at confidence {metrics.confidence:g}, IoU 0.5)",
    ]
    for size in ("small", "medium", "large"):
        m50, m, n = metrics.by_size[size]
        shown = (f"{m50:8.3f} {m:11.3f}") if n else f"{'-':>8s} {'-':>11s}"
        lines.append(f"{size:8s} {'':6s} {'':6s} {shown}   ({n} boxes)")
    return "\n".join(lines)


def draw_pr_curve(metrics: Metrics, path: Path, title: str) -> None:
    """PR curves at IoU 0.5 (one per class), the operating point marked; a PNG drawn with OpenCV."""
    size, margin = 560, 60
    img = np.full((size + 2 * margin, size + 2 * margin, 3), 255, dtype=np.uint8)

    def at(r: float, p: float) -> tuple[int, int]:
        return round(margin + r * size), round(margin + (1.0 - p) * size)

    for k in range(11):
        v = k / 10
        cv2.line(img, at(v, 0.0), at(v, 1.0), (225, 225, 225), 1)
        cv2.line(img, at(0.0, v), at(1.0, v), (225, 225, 225), 1)
        cv2.putText(img, f"{v:.1f}", (at(v, 0.0)[0] - 12, size + margin + 20), 0, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, f"{v:.1f}", (margin - 35, at(0.0, v)[1] + 4), 0, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, at(0.0, 1.0), at(1.0, 0.0), (0, 0, 0), 1)
    colours = [(40, 110, 230), (180, 90, 20), (40, 160, 40), (150, 40, 150)]
    for i, (cls, curve) in enumerate(sorted(metrics.curves.items())):
        colour = colours[i % len(colours)]
        if len(curve.recall):
            envelope = np.maximum.accumulate(curve.precision[::-1])[::-1]
            pts = np.array([at(float(r), float(p)) for r, p in zip(curve.recall, envelope, strict=True)], np.int32)
            cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, 2, cv2.LINE_AA)
            above = int(np.count_nonzero(curve.scores >= metrics.confidence))
            if above:
                cv2.circle(img, at(float(curve.recall[above - 1]), float(curve.precision[above - 1])), 6, colour, 2)
        cv2.putText(img, f"class {cls}", (margin + 10, margin + 20 + 18 * i), 0, 0.5, colour, 1, cv2.LINE_AA)
    cv2.putText(img, "recall", (margin + size // 2 - 20, size + 2 * margin - 12), 0, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "precision", (4, margin - 20), 0, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    text = f"{title}  mAP@.5 {metrics.map50:.3f}  mAP@.5:.95 {metrics.map50_95:.3f}  o = conf {metrics.confidence:g}"
    cv2.putText(img, text, (margin, 30), 0, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    if not cv2.imwrite(str(path), img):
        raise ConfigError(f"{path}: cannot write the PR curve")


# --- command ---------------------------------------------------------------------------------


def run_detector(detector: object, images: Sequence[Path], labels: Path, batch: int = 4) -> list[ImageResult]:
    """Detections and ground truth of every image (``detector`` an ``ImageDetector``)."""
    from avapp.pipeline.detector import ImageDetector

    assert isinstance(detector, ImageDetector)
    results: list[ImageResult] = []
    for start in range(0, len(images), batch):
        chunk = images[start : start + batch]
        loaded = []
        for p in chunk:
            image = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if image is None:
                raise ConfigError(f"{p}: not an image")
            loaded.append(np.asarray(image, dtype=np.uint8))
        for p, image, boxes in zip(chunk, loaded, detector.detect(loaded), strict=True):
            h, w = image.shape[:2]
            gt, gt_cls = read_labels(labels / (p.stem + ".txt"), w, h)
            results.append(ImageResult(gt, gt_cls, boxes.xyxy, boxes.scores, boxes.classes, (w, h)))
    return results


def parse_args(argv: Iterable[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="avapp evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("model", help='ONNX model, "shipped" or "classical"')
    parser.add_argument("folder", type=Path, help="YOLO folder (images/, labels/) or a data set root")
    parser.add_argument("--split", default="val", help="split of a data set root (default val)")
    parser.add_argument("--confidence", type=float, default=None, help="threshold of P and R (default: the model's)")
    parser.add_argument("--pr-curve", type=Path, default=None, help="PR-curve PNG (default: pr_curve.png in --save)")
    parser.add_argument("--save", type=Path, default=None, help="write each image's predictions (YOLO txt) here")
    parser.add_argument("--providers", default="cpu", help="execution providers (default cpu)")
    parser.add_argument("--batch", type=int, default=4, help="images per inference batch")
    parser.add_argument(
        "--min-height",
        type=float,
        default=0.0,
        help="detection range: boxes (labels and unmatched detections) lower than this many px are ignored",
    )
    return parser.parse_args(list(argv))


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    from avapp.pipeline.detector import DetectorConfig, make_detector

    try:
        confidence = args.confidence if args.confidence is not None else DetectorConfig().confidence
        kind = "classical" if args.model == "classical" else "onnx"
        config = DetectorConfig(kind=kind, model=args.model if kind == "onnx" else "shipped", providers=args.providers)
        detector = make_detector(config)
        # Every score down to EVAL_CONFIDENCE enters the metrics; P and R use ``confidence``.
        detector_low = _with_confidence(detector, EVAL_CONFIDENCE)
        images_dir, labels_dir = find_split(args.folder, args.split)
        images = list_images(images_dir)
        if not images:
            raise ConfigError(f"{images_dir}: no images")
        if args.save is not None:
            args.save.mkdir(parents=True, exist_ok=True)
        results = run_detector(detector_low, images, labels_dir, args.batch)
        if args.save is not None:
            # Saved predictions are those kept at the operating threshold.
            for p, r in zip(images, results, strict=True):
                keep = r.det_scores >= confidence
                w, h = r.image_wh
                write_predictions(
                    args.save / (p.stem + ".txt"), r.det_xyxy[keep], r.det_scores[keep], r.det_classes[keep], w, h
                )
        metrics = compute_metrics(results, confidence=confidence, min_height_px=args.min_height)
        print(format_table(metrics, f"{args.model} on {images_dir}"))
        curve = metrics.curves.get(0)
        if curve is not None:
            threshold, f1 = best_f1_threshold(curve)
            print(f"best F1 {f1:.3f} at confidence {threshold:.3f}")
        pr_path = args.pr_curve or (args.save / "pr_curve.png" if args.save is not None else None)
        if pr_path is not None:
            draw_pr_curve(metrics, pr_path, args.model)
            print(f"PR curve: {pr_path}")
    except ConfigError as error:
        print(f"avapp evaluate: {error}", file=sys.stderr)
        return 2
    return 0


def _with_confidence(detector: object, confidence: float) -> object:
    if hasattr(detector, "confidence"):
        detector.confidence = confidence
    return detector


if __name__ == "__main__":
    sys.exit(main())
