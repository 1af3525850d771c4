"""Training images in RAM and their augmentation (numpy and OpenCV only).

A ``Sample`` is one image, downscaled once so that it fits a little beyond
the model input (augmentation zooms in up to ``MAX_ZOOM``), with its boxes in
that image's pixels. ``augment`` makes one training image of the model's
input size: a mosaic of four samples or one sample letterboxed, a random
scale and shift, a horizontal flip, and a colour jitter in HSV; boxes cut
to less than ``MIN_KEPT`` of their area by the border are dropped.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from avapp.evaluate import find_split, list_images, read_labels
from avapp.pipeline.detector import PAD_VALUE, letterbox

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

MAX_ZOOM = 1.6
MIN_KEPT = 0.4
MIN_BOX_PX = 2.0


@dataclass(frozen=True)
class Sample:
    image: Image
    xyxy: FloatArray  # (N, 4) pixels of ``image``
    classes: npt.NDArray[np.int64]
    name: str


def load_folder(folder: Path, split: str, input_wh: tuple[int, int]) -> list[Sample]:
    """Every image of a YOLO folder (or a root's split), scaled to fit MAX_ZOOM x the input."""
    images_dir, labels_dir = find_split(folder, split)
    samples = []
    for path in list_images(images_dir):
        read = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if read is None:
            raise ValueError(f"{path}: not an image")
        image: Image = np.asarray(read, dtype=np.uint8)
        h, w = image.shape[:2]
        xyxy, classes = read_labels(labels_dir / (path.stem + ".txt"), w, h)
        samples.append(fit_sample(image, xyxy, classes, path.name, input_wh))
    return samples


def fit_sample(
    image: Image, xyxy: FloatArray, classes: npt.NDArray[np.int64], name: str, input_wh: tuple[int, int]
) -> Sample:
    h, w = image.shape[:2]
    scale = min(1.0, MAX_ZOOM * min(input_wh[0] / w, input_wh[1] / h))
    if scale < 1.0:
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        image = np.asarray(cv2.resize(image, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)
        xyxy = xyxy * scale
    return Sample(np.ascontiguousarray(image), xyxy.astype(np.float64), classes.astype(np.int64), name)


def letterboxed(sample: Sample, input_wh: tuple[int, int]) -> tuple[Image, FloatArray, npt.NDArray[np.int64]]:
    """The sample as the detector sees it (validation): letterboxed, boxes in input pixels."""
    canvas, fit = letterbox(sample.image, *input_wh)
    boxes = sample.xyxy * fit.scale
    boxes[:, [0, 2]] += fit.pad_x
    boxes[:, [1, 3]] += fit.pad_y
    return canvas, boxes, sample.classes


def _warp(
    image: Image, xyxy: FloatArray, matrix: FloatArray, out_wh: tuple[int, int], canvas: Image | None = None
) -> tuple[Image, FloatArray]:
    """Affine (scale + shift) warp of an image and its boxes onto ``out_wh``."""
    if canvas is None:
        canvas = np.full((out_wh[1], out_wh[0], 3), PAD_VALUE, dtype=np.uint8)
    cv2.warpAffine(
        image,
        matrix,
        out_wh,
        dst=canvas,
        flags=cv2.INTER_LINEAR if matrix[0, 0] > 1.0 else cv2.INTER_AREA,
        borderMode=cv2.BORDER_TRANSPARENT,
    )
    boxes = xyxy.copy()
    boxes[:, [0, 2]] = boxes[:, [0, 2]] * matrix[0, 0] + matrix[0, 2]
    boxes[:, [1, 3]] = boxes[:, [1, 3]] * matrix[1, 1] + matrix[1, 2]
    return canvas, boxes


def _clip_boxes(
    boxes: FloatArray, classes: npt.NDArray[np.int64], wh: tuple[int, int], region: tuple[float, float, float, float]
) -> tuple[FloatArray, npt.NDArray[np.int64]]:
    """Boxes cut to ``region`` (x1 y1 x2 y2) and the image; drop those mostly cut off or tiny."""
    if len(boxes) == 0:
        return boxes, classes
    area = np.prod(boxes[:, 2:] - boxes[:, :2], axis=1)
    lo = np.maximum([region[0], region[1]], 0.0)
    hi = np.minimum([region[2], region[3]], wh)
    cut = boxes.copy()
    cut[:, :2] = np.clip(cut[:, :2], lo, hi)
    cut[:, 2:] = np.clip(cut[:, 2:], lo, hi)
    size = cut[:, 2:] - cut[:, :2]
    kept = np.prod(np.clip(size, 0.0, None), axis=1)
    ok = (kept >= MIN_KEPT * np.maximum(area, 1e-9)) & (size[:, 0] >= MIN_BOX_PX) & (size[:, 1] >= MIN_BOX_PX)
    return cut[ok], classes[ok]


def _colour_jitter(image: Image, rng: np.random.Generator, h: float = 0.015, s: float = 0.6, v: float = 0.4) -> None:
    gains = rng.uniform(-1.0, 1.0, 3) * np.array([h, s, v]) + 1.0
    hue, sat, val = cv2.split(cv2.cvtColor(image, cv2.COLOR_BGR2HSV))
    x = np.arange(256, dtype=np.float64)
    lut_h = ((x * gains[0]) % 180).astype(np.uint8)
    lut_s = np.clip(x * gains[1], 0, 255).astype(np.uint8)
    lut_v = np.clip(x * gains[2], 0, 255).astype(np.uint8)
    merged = cv2.merge((cv2.LUT(hue, lut_h), cv2.LUT(sat, lut_s), cv2.LUT(val, lut_v)))
    cv2.cvtColor(merged, cv2.COLOR_HSV2BGR, dst=image)


def _place(
    sample: Sample,
    rng: np.random.Generator,
    cell: tuple[float, float, float, float],
    out: Image,
    zoom: tuple[float, float],
) -> tuple[FloatArray, npt.NDArray[np.int64]]:
    """Draw ``sample`` scaled into the ``cell`` (x1 y1 x2 y2) of ``out``, at a random zoom and offset."""
    x1, y1, x2, y2 = cell
    cw, ch = x2 - x1, y2 - y1
    h, w = sample.image.shape[:2]
    fit = min(cw / w, ch / h)
    scale = fit * float(np.exp(rng.uniform(np.log(zoom[0]), np.log(zoom[1]))))
    new_w, new_h = w * scale, h * scale
    # Offset: centred when smaller than the cell; a random window of it when larger.
    ox = x1 + (rng.uniform(0.0, cw - new_w) if new_w <= cw else -rng.uniform(0.0, new_w - cw))
    oy = y1 + (rng.uniform(0.0, ch - new_h) if new_h <= ch else -rng.uniform(0.0, new_h - ch))
    matrix = np.array([[scale, 0.0, ox], [0.0, scale, oy]])
    region = out[int(y1) : int(y2), int(x1) : int(x2)]
    local = matrix.copy()
    local[:, 2] -= (int(x1), int(y1))
    _, boxes = _warp(sample.image, sample.xyxy, local, (region.shape[1], region.shape[0]), canvas=region)
    boxes[:, [0, 2]] += int(x1)
    boxes[:, [1, 3]] += int(y1)
    return _clip_boxes(boxes, sample.classes, (out.shape[1], out.shape[0]), (int(x1), int(y1), int(x2), int(y2)))


def augment(
    samples: Sequence[Sample],
    index: int,
    rng: np.random.Generator,
    input_wh: tuple[int, int],
    *,
    mosaic: float = 0.5,
    flip: float = 0.5,
    zoom: tuple[float, float] = (0.6, 1.5),
) -> tuple[Image, FloatArray, npt.NDArray[np.int64]]:
    """One augmented training image (input size) from ``samples[index]`` (and three others in a mosaic)."""
    w, h = input_wh
    out = np.full((h, w, 3), PAD_VALUE, dtype=np.uint8)
    boxes: list[FloatArray] = []
    classes: list[npt.NDArray[np.int64]] = []
    if rng.random() < mosaic:
        cx, cy = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h
        cells = [(0.0, 0.0, cx, cy), (cx, 0.0, float(w), cy), (0.0, cy, cx, float(h)), (cx, cy, float(w), float(h))]
        picks = [index, *rng.integers(0, len(samples), 3).tolist()]
        for cell, pick in zip(cells, picks, strict=True):
            b, c = _place(samples[pick], rng, cell, out, (zoom[0] * 1.2, zoom[1] * 1.5))
            boxes.append(b)
            classes.append(c)
    else:
        b, c = _place(samples[index], rng, (0.0, 0.0, float(w), float(h)), out, zoom)
        boxes.append(b)
        classes.append(c)
    xyxy = np.concatenate(boxes) if boxes else np.zeros((0, 4))
    cls = np.concatenate(classes) if classes else np.zeros(0, dtype=np.int64)
    if rng.random() < flip:
        out = np.ascontiguousarray(out[:, ::-1])
        xyxy = xyxy[:, [2, 1, 0, 3]] * np.array([-1.0, 1.0, -1.0, 1.0]) + np.array([w, 0.0, w, 0.0])
    _colour_jitter(out, rng)
    return out, xyxy, cls
