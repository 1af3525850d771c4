"""A classical cone detector: colour and shape, no model.

For running without a model and as the baseline the trained model is
measured against (``avapp evaluate classical FOLDER``). Per image:

1. HSV thresholds for cone orange and red (hue at both ends of the circle,
   saturated, not dark); thin white bands are bridged by a vertical
   closing, and blobs stacked one above the other with a gap no taller than
   the smaller one are joined, so a banded cone is one box;
2. each blob's bounding box is kept when it is tall enough, about as tall
   as wide or taller (0.7 to 4), fills its box like a cone seen from the
   side (0.3 to 0.9 of it) and is wider at the bottom than at the top;
3. its score rises with how well it fits those shapes and how saturated it
   is (0..1), so a PR curve can be drawn for it as for a model.

It finds upright orange cones on plain backgrounds well and misses what a
colour rule cannot see (cones in shade or at dusk, other colours); it also
takes orange clothing, signs and vehicles for cones.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import numpy.typing as npt

from avapp.pipeline.detector import Boxes, ImageDetector, nms

Image = npt.NDArray[np.uint8]

# OpenCV hue is 0..179. Orange and red: below 22 or from 165 up.
HUE_LOW_MAX = 22
HUE_HIGH_MIN = 165
MIN_SATURATION = 110
MIN_VALUE = 70
MIN_HEIGHT_PX = 6
# Work on a copy at most this long on its long side: the rules are in relative terms.
WORK_LONG_SIDE_PX = 640


class ClassicalDetector(ImageDetector):
    name = "classical"

    def __init__(self, *, confidence: float = 0.5, max_detections: int = 100) -> None:
        self.confidence = confidence
        self.max_detections = max_detections

    def detect(self, images: Sequence[Image]) -> list[Boxes]:
        return [self.detect_one(image) for image in images]

    def detect_one(self, image: Image) -> Boxes:
        h0, w0 = image.shape[:2]
        scale = min(1.0, WORK_LONG_SIDE_PX / max(h0, w0))
        small = (
            cv2.resize(image, (round(w0 * scale), round(h0 * scale)), interpolation=cv2.INTER_AREA)
            if scale < 1.0
            else image
        )
        hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
        hue, sat, val = cv2.split(hsv)
        mask = (((hue <= HUE_LOW_MAX) | (hue >= HUE_HIGH_MIN)) & (sat >= MIN_SATURATION) & (val >= MIN_VALUE)).astype(
            np.uint8
        )
        h = mask.shape[0]
        bridge = max(3, h // 40)
        mask = np.asarray(cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8)), dtype=np.uint8)
        mask = np.asarray(cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((bridge, 3), np.uint8)), dtype=np.uint8)
        count, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        blobs = [tuple(int(v) for v in stats[i][:4]) for i in range(1, count) if stats[i][4] >= 4]
        boxes, scores = [], []
        for x, y, bw, bh in _merge_banded(blobs):
            if bh < MIN_HEIGHT_PX * scale or bw < 3:
                continue
            blob = mask[y : y + bh, x : x + bw] > 0
            aspect = bh / bw
            fill = float(blob.mean())
            if not (0.7 <= aspect <= 4.0 and 0.3 <= fill <= 0.9):
                continue
            rows = blob.sum(axis=1).astype(np.float64)
            third = max(1, bh // 3)
            top, bottom = rows[:third].mean(), rows[-third:].mean()
            if bottom <= top:
                continue
            taper = 1.0 - top / bottom  # 0: a column, 1: a point at the top
            saturation = float(sat[y : y + bh, x : x + bw][blob].mean()) / 255.0
            aspect_fit = float(np.exp(-((np.log(aspect / 1.6)) ** 2) / 0.5))
            fill_fit = 1.0 - min(1.0, abs(fill - 0.55) / 0.35)
            score = float(np.clip(0.35 * taper + 0.25 * aspect_fit + 0.2 * fill_fit + 0.2 * saturation, 0.0, 1.0))
            boxes.append([x / scale, y / scale, (x + bw) / scale, (y + bh) / scale])
            scores.append(score)
        if not boxes:
            return Boxes.empty()
        found = Boxes(np.array(boxes, dtype=np.float64), np.array(scores), np.zeros(len(boxes), dtype=np.int64))
        keep = found.scores >= self.confidence
        found = Boxes(found.xyxy[keep], found.scores[keep], found.classes[keep])
        return nms(found, 0.5, self.max_detections)


def _merge_banded(blobs: list[tuple[int, ...]]) -> list[tuple[int, int, int, int]]:
    """Join blobs stacked one above the other with a small gap: the parts of a cone between its bands.

    Two boxes (x, y, w, h) merge when they overlap across by half the narrower
    one's width and the gap between them is at most the smaller one's height.
    """
    boxes = [(b[0], b[1], b[0] + b[2], b[1] + b[3]) for b in blobs]
    merged = True
    while merged:
        merged = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                a, b = boxes[i], boxes[j]
                overlap = min(a[2], b[2]) - max(a[0], b[0])
                narrower = min(a[2] - a[0], b[2] - b[0])
                gap = max(a[1], b[1]) - min(a[3], b[3])
                shorter = min(a[3] - a[1], b[3] - b[1])
                if overlap >= 0.5 * narrower and gap <= shorter:
                    boxes[i] = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                    del boxes[j]
                    merged = True
                    break
            if merged:
                break
    return [(x1, y1, x2 - x1, y2 - y1) for x1, y1, x2, y2 in boxes]
