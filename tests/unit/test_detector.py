"""The ONNX detector: every output layout on tiny real models, bad models, the node off the event loop."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import cast

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from avapp.errors import ConfigError
from avapp.messages import CompressedImage
from avapp.pipeline.classical import ClassicalDetector
from avapp.pipeline.detector import (
    Boxes,
    ConeBoxes,
    Detector,
    DetectorConfig,
    DetectorNode,
    ImageDetector,
    Layout,
    letterbox,
    make_detector,
    nms,
    recognise_layout,
    shipped_model_path,
)
from avapp.runtime import Inputs, Outputs
from avapp.topics import EVENTS, TopicSpec
from tests.onnx_models import (
    constant_boxes_model,
    efficient_nms_model,
    flat_nms_model,
    wrong_rank_model,
)

# The test models take 96 x 64 input; these images letterbox into it at scale 0.5 without bars.
W, H = 192, 128


def write(tmp_path: Path, data: bytes, name: str = "m.onnx") -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def images(*levels: int) -> list[npt.NDArray[np.uint8]]:
    return [np.full((H, W, 3), level, dtype=np.uint8) for level in levels]


def test_yolov5_layout_scores_objectness_times_class_and_maps_back_per_image(tmp_path: Path) -> None:
    rows = [
        [30, 20, 10, 16, 0.9, 0.2, 0.8],  # class 1, score 0.72
        [60, 40, 8, 8, 0.5, 0.9, 0.1],  # class 0, score 0.45
        [70, 30, 8, 8, 0.2, 0.9, 0.1],  # score 0.18: below the threshold
    ]
    model = write(tmp_path, constant_boxes_model("yolov5", rows, shift_px=20.0))
    detector = Detector(model, confidence=0.3)
    assert detector.layout is Layout.YOLOV5 and detector.input_size == (96, 64)
    dark, bright = detector.detect(images(0, 255))
    assert dark.classes.tolist() == [1, 0]
    assert dark.scores == pytest.approx([0.72, 0.45])
    assert dark.xyxy[0] == pytest.approx([50, 24, 70, 56])  # (30 +- 5, 20 +- 8) x 2
    # The bright image's boxes are shifted by 20 input px = 40 image px: its own result.
    assert bright.xyxy[0] == pytest.approx([90, 24, 110, 56])


def test_yolov8_layout_is_recognised_from_the_transposed_output(tmp_path: Path) -> None:
    rows = [[30, 20, 10, 16, 0.1, 0.8], [31, 21, 10, 16, 0.7, 0.1], [80, 50, 6, 6, 0.05, 0.1]]
    rows += [[40, 40, 4, 4, 0.0, 0.0]] * 8  # N > 4 + C, as in every real export
    detector = Detector(write(tmp_path, constant_boxes_model("yolov8", rows)), confidence=0.3)
    assert detector.layout is Layout.YOLOV8
    (found,) = detector.detect(images(0))
    # Two overlapping boxes of different classes both stay (NMS is per class).
    assert sorted(found.classes.tolist()) == [0, 1]
    assert found.scores == pytest.approx([0.8, 0.7])


def test_boxes_after_nms_inside_the_model(tmp_path: Path) -> None:
    rows = [[10, 10, 30, 40, 0.9, 0], [40, 10, 60, 30, 0.2, 0]]
    detector = Detector(write(tmp_path, constant_boxes_model("nms", rows)), confidence=0.3)
    assert detector.layout is Layout.NMS_BATCHED
    (found,) = detector.detect(images(0))
    assert found.xyxy.tolist() == [[20.0, 20.0, 60.0, 80.0]]


def test_flat_end_to_end_output_is_split_by_batch_index(tmp_path: Path) -> None:
    rows = [[0, 10, 10, 30, 40, 0, 0.9], [1, 40, 10, 60, 30, 2, 0.8], [1, 0, 0, 5, 5, 1, 0.1]]
    detector = Detector(write(tmp_path, flat_nms_model(rows)), confidence=0.3)
    assert detector.layout is Layout.NMS_FLAT
    first, second = detector.detect(images(0, 0))
    assert first.xyxy.tolist() == [[20.0, 20.0, 60.0, 80.0]] and first.classes.tolist() == [0]
    assert second.xyxy.tolist() == [[80.0, 20.0, 120.0, 60.0]] and second.classes.tolist() == [2]


def test_efficient_nms_outputs_use_only_the_counted_rows(tmp_path: Path) -> None:
    model = efficient_nms_model([[10, 10, 30, 40], [40, 10, 60, 30]], [0.9, 0.95], [0, 1], count=1)
    detector = Detector(write(tmp_path, model), confidence=0.3)
    assert detector.layout is Layout.EFFICIENT_NMS
    (found,) = detector.detect(images(0))
    assert found.scores == pytest.approx([0.9]) and found.xyxy.tolist() == [[20.0, 20.0, 60.0, 80.0]]


def test_four_images_are_one_batch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    detector = Detector(write(tmp_path, constant_boxes_model("yolov5", [[30, 20, 10, 16, 0.9, 1.0, 0.0]])))
    batches: list[int] = []
    run = detector.session.run

    def counting(names: object, feed: dict[str, npt.NDArray[np.uint8]]) -> object:
        batches.append(len(next(iter(feed.values()))))
        return run(names, feed)

    monkeypatch.setattr(detector.session, "run", counting)
    assert len(detector.detect(images(0, 50, 100, 150))) == 4
    assert batches == [4]


@pytest.mark.parametrize(
    ("layout", "names", "shape"),
    [
        (Layout.YOLOV5, ["output0"], [1, 5040, 6]),
        (Layout.YOLOV5, ["output0"], [4, 25200, 85]),
        (Layout.YOLOV8, ["output0"], [1, 84, 8400]),
        (Layout.YOLOV8, ["output0"], [1, 5, 2100]),
        (Layout.NMS_BATCHED, ["output0"], [1, 300, 6]),
        (Layout.NMS_FLAT, ["output"], [12, 7]),
    ],
)
def test_layouts_of_common_exports(layout: Layout, names: list[str], shape: list[int]) -> None:
    assert recognise_layout(names, [shape]) is layout


def test_an_output_that_is_no_detection_layout_is_refused() -> None:
    with pytest.raises(ValueError, match="not a YOLO detection output"):
        recognise_layout(["probabilities"], [[1, 1000]])


def test_letterbox_keeps_the_aspect_with_centred_bars() -> None:
    image = np.full((96, 96, 3), 200, dtype=np.uint8)
    canvas, fit = letterbox(image, 96, 64)
    assert canvas.shape == (64, 96, 3)
    assert fit.scale == pytest.approx(2 / 3)
    assert (fit.pad_x, fit.pad_y) == (16.0, 0.0)
    assert canvas[32, 5].tolist() == [114, 114, 114] and canvas[32, 48].tolist() == [200, 200, 200]
    back = fit.to_image(np.array([[16.0, 0.0, 80.0, 64.0]]), 96, 96)
    assert back == pytest.approx(np.array([[0.0, 0.0, 96.0, 96.0]]))


def test_nms_merges_overlaps_of_one_class_only() -> None:
    boxes = Boxes(
        np.array([[0, 0, 10, 10], [1, 0, 11, 10], [0, 0, 10, 10], [50, 50, 60, 60]], dtype=np.float64),
        np.array([0.9, 0.8, 0.7, 0.6]),
        np.array([0, 0, 1, 0], dtype=np.int64),
    )
    kept = nms(boxes, 0.5, 100)
    assert kept.scores.tolist() == [0.9, 0.7, 0.6]


# --- bad models: one line each, raised at load time (main turns it into exit 2) -------------


def test_missing_model_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file") as info:
        Detector(tmp_path / "none.onnx")
    assert "\n" not in str(info.value)


def test_garbage_bytes(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not a usable ONNX model") as info:
        Detector(write(tmp_path, bytes(range(256)) * 20))
    assert "\n" not in str(info.value)


def test_wrong_input_rank(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="rank 3") as info:
        Detector(write(tmp_path, wrong_rank_model()))
    assert "\n" not in str(info.value)


def test_unknown_provider_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match=r"detector\.providers"):
        DetectorConfig(providers="cpu,tpu").provider_names()


def test_the_config_picks_the_classical_detector() -> None:
    assert isinstance(make_detector(DetectorConfig(kind="classical")), ClassicalDetector)


@pytest.mark.skipif(not shipped_model_path().is_file(), reason="the shipped model is not in this checkout")
def test_the_shipped_model_loads_with_a_dynamic_batch() -> None:
    detector = make_detector(DetectorConfig(providers="cpu"))
    assert isinstance(detector, Detector) and detector.fixed_batch is None
    assert len(detector.detect(images(0, 90, 180))) == 3


# --- the node ----------------------------------------------------------------------------------


CAMERAS = [TopicSpec(f"camera_{n}", CompressedImage, 10.0, f"camera_{n}", "") for n in ("front", "rear")]


def frame(name: str, sequence: int) -> CompressedImage:
    ok, data = cv2.imencode(".jpg", np.zeros((H, 2 * W, 3), dtype=np.uint8))
    assert ok
    return CompressedImage(0.1 * sequence, f"camera_{name}", "jpeg", bytes(data), sequence)


def fake(frames: dict[str, CompressedImage]) -> Inputs:
    return cast("Inputs", FakeInputs(frames))


class FakeInputs:
    def __init__(self, frames: dict[str, CompressedImage]) -> None:
        self.frames = frames

    def latest(self, spec: TopicSpec[CompressedImage]) -> CompressedImage | None:
        return self.frames.get(spec.name)


class Gated(ImageDetector):
    """Blocks inside detect until released; fails while ``fail`` is set."""

    name = "gated"

    def __init__(self) -> None:
        self.release = threading.Event()
        self.entered = threading.Event()
        self.fail = False
        self.calls: list[int] = []

    def detect(self, batch: Sequence[npt.NDArray[np.uint8]]) -> list[Boxes]:
        self.entered.set()
        assert self.release.wait(10.0)
        self.calls.append(len(batch))
        if self.fail:
            raise RuntimeError("CUDA failure 700")
        return [Boxes(np.array([[1.0, 2.0, 3.0, 4.0]]), np.array([0.9]), np.array([0])) for _ in batch]


def test_node_runs_inference_in_an_executor_while_the_loop_keeps_ticking() -> None:
    detector = Gated()
    node = DetectorNode(detector, CAMERAS, rate_hz=15.0)
    inputs = fake({"camera_front": frame("front", 1), "camera_rear": frame("rear", 1)})

    async def scenario() -> tuple[int, Outputs]:
        ticks = 0
        step = asyncio.ensure_future(node.step(inputs, 1.0))
        while not detector.entered.is_set():
            await asyncio.sleep(0.001)
        # Inference is blocked: the loop still runs other work (the 100 Hz loops).
        for _ in range(20):
            await asyncio.sleep(0)
            ticks += 1
        assert not step.done()
        detector.release.set()
        return ticks, await step

    ticks, out = asyncio.run(scenario())
    assert ticks == 20 and detector.calls == [2]
    boxes = out[node.topic]
    assert isinstance(boxes, ConeBoxes)
    assert [b.frame_id for b in boxes.images] == ["camera_front", "camera_rear"]
    assert boxes.images[0].width_px == W and boxes.images[0].xyxy == ((1.0, 2.0, 3.0, 4.0),)


def test_node_reports_an_inference_exception_as_a_fault_and_recovers() -> None:
    detector = Gated()
    detector.release.set()
    node = DetectorNode(detector, CAMERAS, rate_hz=15.0)

    async def steps() -> list[Outputs]:
        detector.fail = True
        first = await node.step(fake({"camera_front": frame("front", 1)}), 1.0)
        same = await node.step(fake({"camera_front": frame("front", 1)}), 1.1)
        detector.fail = False
        again = await node.step(fake({"camera_front": frame("front", 2)}), 1.2)
        return [first, same, again]

    first, same, again = asyncio.run(steps())
    assert set(first) == {EVENTS}
    assert first[EVENTS].kind == "device_fault" and "CUDA failure 700" in first[EVENTS].detail
    assert same == {}  # the same frame is not detected twice
    assert again[EVENTS].kind == "device_recovered" and node.topic in again


def test_node_turns_an_undecodable_frame_into_a_fault() -> None:
    node = DetectorNode(ClassicalDetector(), CAMERAS[:1], rate_hz=15.0)
    bad = CompressedImage(0.0, "camera_front", "jpeg", b"not a jpeg", 1)
    out = asyncio.run(node.step(fake({"camera_front": bad}), 0.5))
    assert out is not None and out[EVENTS].kind == "device_fault"
