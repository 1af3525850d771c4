"""Cone detector: the cameras' images in one ONNX Runtime batch, boxes out.

Each cycle takes one image per camera (the left eye of each stereo frame),
letterboxes them to the model's input (aspect kept, grey bars) and runs them
as ONE batch. The model's outputs say which export it is:

- ``[B, N, 5 + C]``: YOLOv5 / YOLOv7 (and this project's model): ``cx cy w h``
  in input pixels, objectness, C class scores; score = objectness x class.
- ``[B, 4 + C, N]``: YOLOv8 / YOLO11: ``cx cy w h`` then C class scores (no
  objectness); told from the first by the small middle axis.
- NMS inside the model: one output ``[B, K, 6]`` of ``x1 y1 x2 y2 score
  class`` (Ultralytics ``nms=True``), ``[K, 7]`` of ``batch x1 y1 x2 y2 class
  score`` (YOLOv7 ``--end2end``), or the four outputs of the TensorRT
  ``EfficientNMS`` plugin (``num_dets``, ``det_boxes``, ``det_scores``,
  ``det_classes``).

After decoding: the confidence threshold, then class-aware NMS with
``cv2.dnn.NMSBoxesBatched``, then the boxes mapped back to the image's
pixels. ``Detector`` is synchronous (for tools and benchmarks);
``DetectorNode`` runs it in an executor so the 100 Hz loops keep their
period. A model that cannot be used raises ``ConfigError`` (one line, exit 2)
when it is loaded; an exception while running is a ``device_fault`` event
and the node's topic goes stale, never a crash.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum
from importlib import resources
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from avapp.configload import Settings, setting
from avapp.errors import ConfigError
from avapp.messages import CompressedImage
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.topics import EVENTS, TopicSpec

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

# Grey of the letterbox bars (the usual YOLO value: the models were trained with it).
PAD_VALUE = 114
# Most boxes kept per image before NMS (the highest scores), bounding its cost.
MAX_CANDIDATES = 3000
# Most rows of a [B, K, 6] output read as boxes after NMS (Ultralytics exports 300).
MAX_NMS_ROWS = 1000
PROVIDERS = {
    "tensorrt": "TensorrtExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "cpu": "CPUExecutionProvider",
}


def shipped_model_path() -> Path:
    """The cone model shipped in the package (``avapp/models/cones.onnx``)."""
    return Path(str(resources.files("avapp") / "models" / "cones.onnx"))


@dataclass(frozen=True, kw_only=True)
class DetectorConfig(Settings):
    kind: str = setting(
        "onnx",
        choices=("onnx", "classical"),
        help='"onnx" = the model below run by ONNX Runtime; "classical" = colour-and-shape (no model)',
    )
    model: str = setting("shipped", help='ONNX model file; "shipped" = avapp/models/cones.onnx (see its MODEL_CARD.md)')
    providers: str = setting(
        "tensorrt,cuda,cpu",
        help="ONNX Runtime execution providers in order of preference, comma-separated"
        " (tensorrt, cuda, cpu); those this build lacks are skipped",
    )
    confidence: float = setting(
        0.6,
        unit="1",
        above=0.0,
        below=1.0,
        help="lowest score kept (from the val PR curve and the camera laps' phantom brakes: MODEL_CARD.md)",
    )
    box_offset_x: float = setting(
        0.0,
        unit="1",
        min=-0.05,
        max=0.05,
        help="added to a model's box x, in image widths, before a box is placed on the floor: for a model whose"
        " boxes sit beside the cones' image (measure it with benchmarks/cone_error.py's bearing bias)",
    )
    nms_iou: float = setting(0.5, unit="1", above=0.0, max=1.0, help="boxes of one class overlapping more are merged")
    max_detections: int = setting(100, unit="1", min=1, max=10000, help="most boxes kept per image")
    rate_hz: float = setting(15.0, unit="Hz", above=0.0, max=100.0, help="detection cycles per second")
    threads: int = setting(
        2, unit="1", min=0, max=64, help="ONNX Runtime intra-op threads on the CPU (0 = its default)"
    )

    def model_path(self) -> Path:
        return shipped_model_path() if self.model == "shipped" else Path(self.model)

    def provider_names(self) -> list[str]:
        names = [p.strip().lower() for p in self.providers.split(",") if p.strip()]
        unknown = [p for p in names if p not in PROVIDERS]
        if unknown or not names:
            raise ConfigError(
                f"detector.providers: {', '.join(unknown) or 'nothing'} is not one of {', '.join(PROVIDERS)}"
            )
        return [PROVIDERS[p] for p in names]


# --- boxes ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Boxes:
    """Boxes of one image: ``xyxy`` (N, 4) in image pixels, ``scores`` (N,), ``classes`` (N,)."""

    xyxy: FloatArray
    scores: FloatArray
    classes: npt.NDArray[np.int64]

    @staticmethod
    def empty() -> Boxes:
        return Boxes(np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.scores)


@dataclass(frozen=True)
class Letterbox:
    """How an image was fitted into the model input: input px = image px * scale + pad."""

    scale: float
    pad_x: float
    pad_y: float

    def to_image(self, xyxy: FloatArray, width_px: int, height_px: int) -> FloatArray:
        out: FloatArray = xyxy.copy()
        out[:, [0, 2]] = (out[:, [0, 2]] - self.pad_x) / self.scale
        out[:, [1, 3]] = (out[:, [1, 3]] - self.pad_y) / self.scale
        out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0.0, width_px)
        out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0.0, height_px)
        return out


def letterbox(image: Image, width_px: int, height_px: int, out: Image | None = None) -> tuple[Image, Letterbox]:
    """``image`` scaled to fit ``width_px`` x ``height_px`` (aspect kept), centred on grey bars."""
    h, w = image.shape[:2]
    scale = min(width_px / w, height_px / h)
    new_w, new_h = max(1, round(w * scale)), max(1, round(h * scale))
    pad_x, pad_y = (width_px - new_w) // 2, (height_px - new_h) // 2
    canvas = np.full((height_px, width_px, 3), PAD_VALUE, dtype=np.uint8) if out is None else out
    if out is not None:
        canvas[:] = PAD_VALUE
    canvas[pad_y : pad_y + new_h, pad_x : pad_x + new_w] = _shrink(image, new_w, new_h)
    return canvas, Letterbox(scale, float(pad_x), float(pad_y))


def _shrink(image: Image, new_w: int, new_h: int) -> Image:
    """``image`` resized to ``new_w`` x ``new_h``: area averaging where bilinear would alias, fast either way.

    OpenCV's area resize is quick for whole factors only (3.6 ms for a 1280 x 720 image to 0.3,
    0.6 ms to 0.5): shrink by the largest whole factor that divides the image first, then
    bilinearly by the rest (at least 0.5, where bilinear differs from area by 1-2.5 grey
    levels on average and is four times faster).
    """
    h, w = image.shape[:2]
    if 2 * new_w >= w:
        return np.asarray(cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR), dtype=np.uint8)
    k = w // new_w
    while k > 1 and (w % k or h % k):
        k -= 1
    if k > 1:
        image = np.asarray(cv2.resize(image, (w // k, h // k), interpolation=cv2.INTER_AREA), dtype=np.uint8)
        h, w = image.shape[:2]
    if (w, h) == (new_w, new_h):
        return image
    interp = cv2.INTER_LINEAR if 2 * new_w >= w else cv2.INTER_AREA
    return np.asarray(cv2.resize(image, (new_w, new_h), interpolation=interp), dtype=np.uint8)


def to_blob(images: Sequence[Image]) -> npt.NDArray[np.float32]:
    """Letterboxed BGR images -> the NCHW RGB float input in 0..1."""
    batch = np.stack(images)[:, :, :, ::-1].transpose(0, 3, 1, 2)
    out: npt.NDArray[np.float32] = np.ascontiguousarray(batch, dtype=np.float32) * np.float32(1.0 / 255.0)
    return out


def nms(boxes: Boxes, iou: float, max_detections: int) -> Boxes:
    """Class-aware non-maximum suppression (``cv2.dnn.NMSBoxesBatched``), highest scores first."""
    if len(boxes) == 0:
        return boxes
    xywh = boxes.xyxy.copy()
    xywh[:, 2:] -= xywh[:, :2]
    keep = cv2.dnn.NMSBoxesBatched(
        xywh.tolist(), boxes.scores.tolist(), boxes.classes.astype(np.int32).tolist(), 0.0, float(iou)
    )
    idx = np.asarray(keep, dtype=np.int64).reshape(-1)
    idx = idx[np.argsort(-boxes.scores[idx], kind="stable")][:max_detections]
    return Boxes(boxes.xyxy[idx], boxes.scores[idx], boxes.classes[idx])


def _cxcywh_to_xyxy(b: FloatArray) -> FloatArray:
    half = b[:, 2:4] / 2.0
    return np.concatenate([b[:, :2] - half, b[:, :2] + half], axis=1)


def _candidates(xyxy: FloatArray, scores: FloatArray, classes: npt.NDArray[np.int64], confidence: float) -> Boxes:
    keep = np.flatnonzero(scores >= confidence)
    if len(keep) > MAX_CANDIDATES:
        keep = keep[np.argsort(-scores[keep], kind="stable")[:MAX_CANDIDATES]]
    return Boxes(xyxy[keep], scores[keep], classes[keep])


# --- output layouts ---------------------------------------------------------------------


class Layout(Enum):
    YOLOV5 = "yolov5"  # [B, N, 5 + C]: cx cy w h obj cls...
    YOLOV8 = "yolov8"  # [B, 4 + C, N]: cx cy w h cls...
    NMS_BATCHED = "nms"  # [B, K, 6]: x1 y1 x2 y2 score class
    NMS_FLAT = "nms-flat"  # [K, 7]: batch x1 y1 x2 y2 class score
    EFFICIENT_NMS = "efficient-nms"  # num_dets, det_boxes, det_scores, det_classes


def _dim(value: Any) -> int | None:
    return value if isinstance(value, int) and value > 0 else None


def recognise_layout(output_names: Sequence[str], output_shapes: Sequence[Sequence[Any]]) -> Layout:
    """Which export a model is, from its outputs' names and (run-time) shapes; ``ValueError`` if none fits.

    ``[B, K, 6]`` with K <= ``MAX_NMS_ROWS`` is taken for boxes after NMS; a
    raw single-class YOLOv5 output has thousands of rows at any usual input size.
    """
    names = [n.lower() for n in output_names]
    if len(names) >= 4 and {"num_dets", "det_boxes", "det_scores", "det_classes"} <= set(names):
        return Layout.EFFICIENT_NMS
    if not output_shapes:
        raise ValueError("the model has no outputs")
    shape = [_dim(d) for d in output_shapes[0]]
    if len(shape) == 2 and shape[1] == 7:
        return Layout.NMS_FLAT
    if len(shape) != 3 or shape[1] is None or shape[2] is None:
        raise ValueError(f"output {output_names[0]!r} has shape {list(output_shapes[0])}: not a YOLO detection output")
    mid, last = shape[1], shape[2]
    if last == 6 and mid <= MAX_NMS_ROWS:
        return Layout.NMS_BATCHED
    if 5 <= mid < last:
        return Layout.YOLOV8
    if last >= 6:
        return Layout.YOLOV5
    raise ValueError(
        f"output {output_names[0]!r} has shape {list(output_shapes[0])}: neither [B, N, 5+C] nor [B, 4+C, N]"
    )


def decode(layout: Layout, outputs: Sequence[npt.NDArray[Any]], batch: int, confidence: float) -> list[Boxes]:
    """Per image of the batch: candidate boxes (input pixels) above ``confidence``, before NMS."""
    result: list[Boxes] = []
    if layout is Layout.YOLOV5:
        raw = np.asarray(outputs[0], dtype=np.float64)
        for b in range(batch):
            p = raw[b]
            cls_scores = p[:, 5:] if p.shape[1] > 5 else np.ones((len(p), 1))
            classes = np.argmax(cls_scores, axis=1)
            scores = p[:, 4] * cls_scores[np.arange(len(p)), classes]
            result.append(_candidates(_cxcywh_to_xyxy(p[:, :4]), scores, classes.astype(np.int64), confidence))
    elif layout is Layout.YOLOV8:
        raw = np.asarray(outputs[0], dtype=np.float64)
        for b in range(batch):
            p = raw[b].T
            classes = np.argmax(p[:, 4:], axis=1)
            scores = p[np.arange(len(p)), 4 + classes]
            result.append(_candidates(_cxcywh_to_xyxy(p[:, :4]), scores, classes.astype(np.int64), confidence))
    elif layout is Layout.NMS_BATCHED:
        raw = np.asarray(outputs[0], dtype=np.float64)
        for b in range(batch):
            p = raw[b]
            result.append(_candidates(p[:, :4], p[:, 4], p[:, 5].astype(np.int64), confidence))
    elif layout is Layout.NMS_FLAT:
        raw = np.asarray(outputs[0], dtype=np.float64).reshape(-1, 7)
        for b in range(batch):
            p = raw[raw[:, 0].astype(np.int64) == b]
            result.append(_candidates(p[:, 1:5], p[:, 6], p[:, 5].astype(np.int64), confidence))
    else:
        num, det_boxes, det_scores, det_classes = (np.asarray(o) for o in outputs[:4])
        for b in range(batch):
            n = int(num.reshape(batch, -1)[b, 0])
            result.append(
                _candidates(
                    det_boxes[b, :n].astype(np.float64),
                    det_scores[b, :n].astype(np.float64),
                    det_classes[b, :n].astype(np.int64),
                    confidence,
                )
            )
    return result


# --- the detector -------------------------------------------------------------------------


class ImageDetector:
    """What a detector does: boxes for each image of a batch (``Detector``, the classical one)."""

    name: str = ""

    def detect(self, images: Sequence[Image]) -> list[Boxes]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class Detector(ImageDetector):
    """An ONNX model run by ONNX Runtime; ``ConfigError`` (one line) if it cannot be used."""

    def __init__(
        self,
        path: str | Path,
        *,
        providers: Sequence[str] = ("CPUExecutionProvider",),
        confidence: float = 0.5,
        nms_iou: float = 0.5,
        max_detections: int = 100,
        threads: int = 0,
    ) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        self.name = self.path.name
        self.confidence = confidence
        self.nms_iou = nms_iou
        self.max_detections = max_detections
        where = f"detector model {str(self.path)!r}"
        if not self.path.is_file():
            raise ConfigError(f"{where}: no such file")
        available = set(ort.get_available_providers())
        chosen = [p for p in providers if p in available] or ["CPUExecutionProvider"]
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(
                str(self.path), sess_options=options, providers=[_with_options(p) for p in chosen]
            )
        except Exception as error:  # onnxruntime raises its own unexported classes
            raise ConfigError(f"{where}: not a usable ONNX model ({_first_line(error)})") from None
        self.providers = self.session.get_providers()
        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            raise ConfigError(f"{where}: has {len(inputs)} inputs; a detector takes one image batch")
        shape = list(inputs[0].shape)
        if len(shape) != 4:
            raise ConfigError(f"{where}: input {inputs[0].name!r} has rank {len(shape)} {shape}; needs [B, 3, H, W]")
        if _dim(shape[1]) not in (3, None):
            raise ConfigError(f"{where}: input {inputs[0].name!r} has {shape[1]} channels; needs 3 (RGB)")
        if "float" not in inputs[0].type:
            raise ConfigError(f"{where}: input {inputs[0].name!r} is {inputs[0].type}; needs float")
        height, width = _dim(shape[2]), _dim(shape[3])
        if height is None or width is None:
            height, width = 640, 640  # dynamic size: the usual YOLO export size
        self.input_name = inputs[0].name
        self.input_hw = (height, width)
        self.fixed_batch = _dim(shape[0])
        self.float16 = "float16" in inputs[0].type
        outputs = self.session.get_outputs()
        self.output_names = [o.name for o in outputs]
        # Exports often leave output sizes symbolic: one run on a blank batch shows the real
        # shapes, and that the model runs at all, before the car relies on it.
        probe = np.zeros((self.fixed_batch or 1, 3, height, width), dtype=np.float32)
        try:
            shapes = [list(o.shape) for o in self.infer(probe)]
        except Exception as error:  # onnxruntime's own error classes
            raise ConfigError(f"{where}: does not run on a {width}x{height} image ({_first_line(error)})") from None
        try:
            self.layout = recognise_layout(self.output_names, shapes)
        except ValueError as error:
            raise ConfigError(f"{where}: {error}") from None

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) of the model input."""
        return self.input_hw[1], self.input_hw[0]

    def preprocess(self, images: Sequence[Image]) -> tuple[npt.NDArray[np.float32], list[Letterbox]]:
        h, w = self.input_hw
        boxed = [letterbox(image, w, h) for image in images]
        return to_blob([b[0] for b in boxed]), [b[1] for b in boxed]

    def infer(self, blob: npt.NDArray[np.float32]) -> list[npt.NDArray[Any]]:
        feed = blob.astype(np.float16) if self.float16 else blob
        if self.fixed_batch is not None and self.fixed_batch != len(blob):
            # A fixed-batch export: run it as often as it takes.
            parts = []
            for i in range(len(blob)):
                parts.append(self.session.run(self.output_names, {self.input_name: feed[i : i + 1]}))
            return [np.concatenate([p[k] for p in parts], axis=0) for k in range(len(self.output_names))]
        return list(self.session.run(self.output_names, {self.input_name: feed}))

    def postprocess(
        self, outputs: Sequence[npt.NDArray[Any]], boxes: Sequence[Letterbox], sizes: Sequence[tuple[int, int]]
    ) -> list[Boxes]:
        decoded = decode(self.layout, outputs, len(boxes), self.confidence)
        result = []
        for cands, fit, (h, w) in zip(decoded, boxes, sizes, strict=True):
            kept = nms(cands, self.nms_iou, self.max_detections)
            result.append(Boxes(fit.to_image(kept.xyxy, w, h), kept.scores, kept.classes))
        return result

    def detect(self, images: Sequence[Image]) -> list[Boxes]:
        """Boxes (image pixels) of each image, all images in one batch."""
        if not images:
            return []
        blob, fits = self.preprocess(images)
        outputs = self.infer(blob)
        return self.postprocess(outputs, fits, [(int(image.shape[0]), int(image.shape[1])) for image in images])


def _with_options(provider: str) -> str | tuple[str, dict[str, Any]]:
    """TensorRT builds an engine per input shape, which takes minutes on a Jetson: keep them on disk."""
    if provider != "TensorrtExecutionProvider":
        return provider
    cache = Path.home() / ".cache" / "avapp" / "tensorrt"
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError:
        return provider, {"trt_fp16_enable": True}
    return provider, {"trt_engine_cache_enable": True, "trt_engine_cache_path": str(cache), "trt_fp16_enable": True}


def _first_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return text[:200] if text else type(error).__name__


def make_detector(config: DetectorConfig) -> ImageDetector:
    """The detector the config names; ``ConfigError`` if its model cannot be used."""
    if config.kind == "classical":
        from avapp.pipeline.classical import ClassicalDetector

        return ClassicalDetector(confidence=config.confidence, max_detections=config.max_detections)
    return Detector(
        config.model_path(),
        providers=config.provider_names(),
        confidence=config.confidence,
        nms_iou=config.nms_iou,
        max_detections=config.max_detections,
        threads=config.threads,
    )


# --- the node -------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ImageBox:
    """One box in an image: corners in pixels (x0, y0, x1, y1), score, class."""

    x0_px: float
    y0_px: float
    x1_px: float
    y1_px: float
    score: float
    class_id: int


@dataclass(frozen=True, slots=True)
class ImageBoxes:
    """One camera image's boxes: pixels of that image, with its capture stamp."""

    frame_id: str
    stamp_s: float
    sequence: int
    width_px: int
    height_px: int
    boxes: tuple[ImageBox, ...]

    @property
    def xyxy(self) -> tuple[tuple[float, float, float, float], ...]:
        return tuple((b.x0_px, b.y0_px, b.x1_px, b.y1_px) for b in self.boxes)

    @property
    def scores(self) -> tuple[float, ...]:
        return tuple(b.score for b in self.boxes)

    @property
    def classes(self) -> tuple[int, ...]:
        return tuple(b.class_id for b in self.boxes)


@dataclass(frozen=True, slots=True)
class ConeBoxes:
    """The boxes of one detection cycle: one entry per camera image that was fresh."""

    stamp_s: float
    images: tuple[ImageBoxes, ...]
    detector: str
    inference_s: float
    frame_id: str = ""


def image_boxes(frame_id: str, stamp_s: float, sequence: int, image: Image, boxes: Boxes) -> ImageBoxes:
    """One image's detections as the ``cone_boxes`` message carries them."""
    return ImageBoxes(
        frame_id=frame_id,
        stamp_s=stamp_s,
        sequence=sequence,
        width_px=int(image.shape[1]),
        height_px=int(image.shape[0]),
        boxes=tuple(
            ImageBox(float(x0), float(y0), float(x1), float(y1), float(score), int(cls))
            for (x0, y0, x1, y1), score, cls in zip(boxes.xyxy, boxes.scores, boxes.classes, strict=True)
        ),
    )


def cone_boxes_topic(rate_hz: float) -> TopicSpec[ConeBoxes]:
    return TopicSpec("cone_boxes", ConeBoxes, rate_hz, "detector", "cone boxes in each camera's image (left eye)")


def decode_left_eye(image: CompressedImage) -> Image:
    """The left eye of a side-by-side stereo frame, decoded."""
    data = np.frombuffer(image.data, dtype=np.uint8)
    frame = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if frame is None:
        raise ValueError(f"frame {image.sequence} of {image.frame_id} does not decode")
    return np.ascontiguousarray(frame[:, : frame.shape[1] // 2])


class DetectorNode(Node):
    """Reads the cameras' latest frames at a rate, detects in one batch off the event loop.

    Publishes ``cone_boxes`` with every frame newer than the last cycle's;
    an exception in decoding or inference is a ``device_fault`` event
    (``device_recovered`` when it works again) and the topic goes stale.
    """

    name = "detector"

    def __init__(
        self,
        detector: ImageDetector,
        camera_topics: Sequence[TopicSpec[CompressedImage]],
        *,
        rate_hz: float,
        left_eye: Callable[[CompressedImage], Image] = decode_left_eye,
    ) -> None:
        from avapp.drivers.nodes import DeviceHealth

        self.detector = detector
        self.camera_topics = tuple(camera_topics)
        self.inputs = ()
        self.feedback = self.camera_topics
        self.topic = cone_boxes_topic(rate_hz)
        self.outputs = (self.topic, EVENTS)
        self.trigger = Rate(rate_hz)
        self.left_eye = left_eye
        self.health = DeviceHealth(self.name)
        self._seen: dict[str, int] = {}

    def _work(self, frames: list[CompressedImage]) -> tuple[list[ImageBoxes], float]:
        import time

        images = [self.left_eye(f) for f in frames]
        start = time.perf_counter()
        found = self.detector.detect(images)
        elapsed = time.perf_counter() - start
        out = [
            image_boxes(frame.frame_id, frame.stamp_s, frame.sequence, image, boxes)
            for frame, image, boxes in zip(frames, images, found, strict=True)
        ]
        return out, elapsed

    async def step(self, inputs: Inputs, now_s: float) -> Outputs:
        frames = []
        for spec in self.camera_topics:
            frame = inputs.latest(spec)
            if frame is not None and self._seen.get(spec.name) != frame.sequence:
                frames.append(frame)
                self._seen[spec.name] = frame.sequence
        if not frames:
            return {}
        try:
            found, elapsed = await asyncio.get_running_loop().run_in_executor(None, self._work, frames)
        except Exception as error:  # any failure of the model or a frame: a fault, the car stops on staleness
            event = self.health.update("inference", error, now_s)
            return {EVENTS: event} if event else {}
        out: dict[TopicSpec[Any], Any] = {
            self.topic: ConeBoxes(now_s, tuple(found), self.detector.name, elapsed if math.isfinite(elapsed) else 0.0)
        }
        if (event := self.health.update("inference", None, now_s)) is not None:
            out[EVENTS] = event
        return out

    def close(self) -> None:
        self.detector.close()
