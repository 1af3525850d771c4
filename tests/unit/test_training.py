"""Training: rendered cone boxes, augmentation, and one real epoch end to end (with torch)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

from avapp.camera import load_rig
from avapp.evaluate import read_labels
from avapp.sim.scenario import Pose2D
from avapp.training.data import Sample, augment
from avapp.training.synth import cone_boxes, cone_corners, render_frames, write_yolo_folder

HAS_TORCH = importlib.util.find_spec("torch") is not None and importlib.util.find_spec("onnx") is not None
needs_torch = pytest.mark.skipif(
    not HAS_TORCH, reason="training needs the optional 'train' extra (torch==2.13.0 and onnx), not installed here"
)


def test_a_cone_straight_ahead_has_its_box_where_the_camera_model_puts_it() -> None:
    eye = load_rig("r2g").scaled(640, 360).pair("front").left
    corners = cone_corners(np.array([[1.0, 0.0]]), 0.05, 0.012, 0.07)
    (label,) = cone_boxes(eye, corners + np.array([0.3, 0.0, 0.0]), Pose2D(0.3, 0.0, 0.0), min_height_px=1.0)
    box = label - 0.5  # the label's pixel-edge convention to the camera model's (pixel centres at i)
    base_centre = eye.project(np.array([[1.0, 0.0, 0.0]])).pixels[0]
    top = eye.project(np.array([[1.0, 0.0, 0.07]])).pixels[0]
    assert box[0] < base_centre[0] < box[2] and box[0] < top[0] < box[2]
    assert box[1] <= top[1] + 1e-6 and box[3] >= base_centre[1]
    assert box[3] - box[1] < 1.3 * (base_centre[1] - top[1])
    # In YOLO's pixel-edge convention: the corners' extent (pixel centres at i) plus half a pixel,
    # so that a mirrored frame's label (x -> width - x) lies on its mirrored cone.
    corner_px = eye.project((corners + np.array([0.3, 0.0, 0.0]))[0] - np.array([0.3, 0.0, 0.0])).pixels
    assert label == pytest.approx(np.concatenate([corner_px.min(axis=0), corner_px.max(axis=0)]) + 0.5, abs=1e-9)
    # Behind the camera or too small: no box.
    assert len(cone_boxes(eye, corners, Pose2D(2.0, 0.0, 0.0), min_height_px=1.0)) == 0
    assert len(cone_boxes(eye, corners, Pose2D(-40.0, 0.0, 0.0), min_height_px=4.0)) == 0


def test_a_cone_hidden_behind_a_nearer_one_is_not_labelled() -> None:
    eye = load_rig("r2g").scaled(640, 360).pair("front").left
    centre = eye.position_m
    near, far = np.array([[centre[0] + 0.4, centre[1]]]), np.array([[centre[0] + 0.55, centre[1]]])
    both = cone_corners(np.vstack([near, far]), 0.05, 0.012, 0.07)
    assert len(cone_boxes(eye, both, Pose2D(0.0, 0.0, 0.0), min_height_px=1.0)) == 1
    assert len(cone_boxes(eye, both[1:], Pose2D(0.0, 0.0, 0.0), min_height_px=1.0)) == 1


def test_rendered_frames_are_the_same_for_a_seed(tmp_path: Path) -> None:
    a = list(render_frames(seed=5, scenes=1, frames_per_scene=2, size_wh=(160, 90), min_height_px=3.0))
    b = list(render_frames(seed=5, scenes=1, frames_per_scene=2, size_wh=(160, 90), min_height_px=3.0))
    assert all(np.array_equal(x.image, y.image) and np.array_equal(x.xyxy, y.xyxy) for x, y in zip(a, b, strict=True))
    assert write_yolo_folder(iter(a), tmp_path) == 2
    xyxy, _ = read_labels(tmp_path / "labels" / f"{a[0].name}.txt", 160, 90)
    assert xyxy == pytest.approx(a[0].xyxy, abs=1e-3)


def test_augmentation_keeps_boxes_on_their_cones() -> None:
    image = np.full((200, 300, 3), 60, dtype=np.uint8)
    image[50:150, 100:160] = (0, 120, 255)
    sample = Sample(image, np.array([[100.0, 50.0, 160.0, 150.0]]), np.array([0]), "one")
    rng = np.random.default_rng(0)
    for _ in range(20):
        out, boxes, classes = augment([sample], 0, rng, (128, 96), mosaic=0.5)
        assert out.shape == (96, 128, 3) and len(boxes) == len(classes)
        for x1, y1, x2, y2 in boxes:
            inner = out[int(y1) + 2 : int(y2) - 2, int(x1) + 2 : int(x2) - 2]
            if inner.size:
                hsv = cv2.cvtColor(inner, cv2.COLOR_BGR2HSV)
                assert np.median(hsv[:, :, 1]) > 60  # saturated orange inside every box (the ground is grey)


@needs_torch
def test_one_epoch_trains_exports_and_fine_tunes(tmp_path: Path) -> None:
    from avapp.pipeline.detector import Detector
    from avapp.training.cli import main

    data = tmp_path / "data"
    write_yolo_folder(render_frames(seed=1, scenes=1, frames_per_scene=6, size_wh=(192, 108), min_height_px=4.0), data)
    out = tmp_path / "out"
    args = ["--data", str(data), "--out", str(out), "--epochs", "1", "--batch", "2", "--input", "96x64"]
    assert main([*args, "--synthetic", "0", "--threads", "1"]) == 0
    history = (out / "history.csv").read_text().splitlines()
    assert len(history) == 2 and "map50" in history[0]
    detector = Detector(out / "cones.onnx", confidence=0.001)
    assert detector.input_size == (96, 64) and detector.fixed_batch is None
    assert len(detector.detect([np.zeros((108, 192, 3), dtype=np.uint8)] * 3)) == 3
    tuned = tmp_path / "tuned"
    assert main(["--finetune", str(out / "cones.onnx"), "--data", str(data), "--out", str(tuned), "--epochs", "1"]) == 0
    assert Detector(tuned / "cones.onnx").input_size == (96, 64)
    from avapp.training.train import load_checkpoint

    assert load_checkpoint(tuned / "cones.pt")[0].arch == "lite"  # the default network, kept by fine-tuning


@needs_torch
def test_both_networks_give_the_same_maps_and_a_bad_arch_is_refused() -> None:
    import torch

    from avapp.training.model import ConeNet

    x = torch.zeros(1, 3, 64, 96)
    dense, lite = ConeNet(1, 0.5, "dense").eval(), ConeNet(1, 0.5, "lite").eval()
    with torch.no_grad():
        shapes = [[tuple(m.shape) for m in net(x)] for net in (dense, lite)]
    assert shapes[0] == shapes[1] == [(1, 6, 8, 12), (1, 6, 4, 6), (1, 6, 2, 3)]
    assert sum(p.numel() for p in lite.parameters()) < 0.6 * sum(p.numel() for p in dense.parameters())
    with pytest.raises(ValueError, match="arch"):
        ConeNet(1, 1.0, "huge")


@needs_torch
def test_finetune_without_weights_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from avapp.training.cli import main

    (tmp_path / "images").mkdir()
    assert main(["--finetune", str(tmp_path / "x.onnx"), "--data", str(tmp_path)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
