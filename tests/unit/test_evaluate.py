"""Detection metrics against hand-made cases whose answers are worked out by hand."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from avapp.evaluate import (
    ImageResult,
    average_precision,
    best_f1_threshold,
    box_iou,
    compute_metrics,
    main,
    read_labels,
)
from tests.onnx_models import constant_boxes_model


def result(gt: list[list[float]], det: list[list[float]], scores: list[float]) -> ImageResult:
    return ImageResult(
        np.array(gt, dtype=np.float64).reshape(-1, 4),
        np.zeros(len(gt), dtype=np.int64),
        np.array(det, dtype=np.float64).reshape(-1, 4),
        np.array(scores, dtype=np.float64),
        np.zeros(len(det), dtype=np.int64),
    )


def test_iou_of_known_boxes() -> None:
    a = np.array([[0.0, 0.0, 10.0, 10.0]])
    b = np.array([[0.0, 0.0, 10.0, 7.2], [5.0, 0.0, 15.0, 10.0], [20.0, 20.0, 30.0, 30.0]])
    assert box_iou(a, b) == pytest.approx(np.array([[0.72, 50.0 / 150.0, 0.0]]))


def test_perfect_detections_score_one_everywhere() -> None:
    r = result([[0, 0, 10, 10], [50, 50, 90, 80]], [[0, 0, 10, 10], [50, 50, 90, 80]], [0.9, 0.8])
    m = compute_metrics([r], confidence=0.5)
    assert (m.precision, m.recall, m.map50, m.map50_95) == (1.0, 1.0, 1.0, 1.0)


def test_a_false_positive_ranked_below_the_match_costs_nothing_in_ap_but_halves_precision() -> None:
    r = result([[0, 0, 10, 10]], [[0, 0, 10, 10], [40, 40, 50, 50]], [0.9, 0.8])
    m = compute_metrics([r], confidence=0.5)
    assert m.map50 == 1.0
    assert m.precision == 0.5 and m.recall == 1.0


def test_a_false_positive_ranked_above_the_match_halves_ap() -> None:
    # PR points (recall 0, precision 0) then (1, 0.5): the envelope is 0.5 at all 101 recalls.
    r = result([[0, 0, 10, 10]], [[40, 40, 50, 50], [0, 0, 10, 10]], [0.9, 0.8])
    assert compute_metrics([r], confidence=0.5).map50 == pytest.approx(0.5)


def test_iou_072_counts_at_five_of_the_ten_thresholds() -> None:
    r = result([[0, 0, 10, 10]], [[0, 0, 10, 7.2]], [0.9])
    m = compute_metrics([r], confidence=0.5)
    assert m.map50 == 1.0
    assert m.map50_95 == pytest.approx(0.5)  # matched at 0.50 .. 0.70


def test_half_the_boxes_found_gives_51_of_101_recall_points() -> None:
    r = result([[0, 0, 10, 10], [50, 50, 60, 60]], [[0, 0, 10, 10]], [0.9])
    m = compute_metrics([r], confidence=0.5)
    assert m.map50 == pytest.approx(51 / 101)
    assert m.recall == 0.5


def test_a_duplicate_detection_is_a_false_positive() -> None:
    r = result([[0, 0, 10, 10]], [[0, 0, 10, 10], [0, 0, 10, 9.5]], [0.9, 0.8])
    m = compute_metrics([r], confidence=0.5)
    assert m.precision == 0.5 and m.map50 == 1.0


def test_detections_on_an_image_without_cones_are_false_positives() -> None:
    found = result([[0, 0, 10, 10]], [[0, 0, 10, 10]], [0.6])
    empty = result([], [[0, 0, 10, 10]], [0.9])
    m = compute_metrics([found, empty], confidence=0.5)
    assert m.precision == 0.5
    assert m.map50 == pytest.approx(0.5)  # the empty image's box ranks first


def test_size_rows_count_only_their_own_boxes() -> None:
    # A 5 x 5 (small) and a 100 x 100 (large) cone; only the large one is found, plus a small false box.
    r = result([[0, 0, 5, 5], [100, 100, 200, 200]], [[100, 100, 200, 200], [300, 300, 305, 305]], [0.9, 0.8])
    m = compute_metrics([r], confidence=0.5)
    assert m.by_size["large"][:2] == (1.0, 1.0) and m.by_size["large"][2] == 1
    assert m.by_size["small"][:2] == (0.0, 0.0) and m.by_size["small"][2] == 1
    assert m.by_size["medium"][2] == 0
    assert m.map50 == pytest.approx(51 / 101)


def test_a_detection_range_ignores_lower_boxes_and_detections() -> None:
    # A 4 px tall cone is missed and a 3 px false box found; a range of 6 px ignores both.
    r = result([[0, 0, 10, 10], [50, 50, 53, 54]], [[0, 0, 10, 10], [80, 80, 83, 83]], [0.9, 0.95])
    assert compute_metrics([r], confidence=0.5).map50 < 0.5
    ranged = compute_metrics([r], confidence=0.5, min_height_px=6.0)
    assert (ranged.map50, ranged.precision, ranged.recall) == (1.0, 1.0, 1.0)


def test_average_precision_is_101_point_interpolated() -> None:
    recall = np.array([0.25, 0.5, 0.5, 0.75])
    precision = np.array([1.0, 1.0, 0.66, 0.75])
    # recall 0..0.5: 1.0 (51 points); 0.51..0.75: 0.75 (25 points); beyond: 0.
    assert average_precision(recall, precision) == pytest.approx((51 * 1.0 + 25 * 0.75) / 101)


def test_best_f1_threshold_is_the_score_at_the_best_operating_point() -> None:
    r = result([[0, 0, 10, 10], [20, 0, 30, 10]], [[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10]], [0.9, 0.7, 0.4])
    curve = compute_metrics([r], confidence=0.5).curves[0]
    threshold, f1 = best_f1_threshold(curve)
    assert threshold == pytest.approx(0.7) and f1 == pytest.approx(1.0)


def test_labels_read_in_pixels_and_an_empty_file_is_no_cone(tmp_path: Path) -> None:
    (tmp_path / "a.txt").write_text("0 0.5 0.5 0.2 0.4\n")
    (tmp_path / "b.txt").write_text("")
    xyxy, cls = read_labels(tmp_path / "a.txt", 200, 100)
    assert xyxy.tolist() == [[80.0, 30.0, 120.0, 70.0]] and cls.tolist() == [0]
    assert read_labels(tmp_path / "b.txt", 200, 100)[0].shape == (0, 4)


def make_folder(root: Path) -> None:
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    for i in range(3):
        cv2.imwrite(str(root / "images" / f"im{i}.png"), np.full((128, 192, 3), 40 * i, dtype=np.uint8))
        # The model below puts its box at (30, 20, 10, 16) in its 96 x 64 input: (50, 24)-(70, 56) here.
        (root / "labels" / f"im{i}.txt").write_text(f"0 {60 / 192} {40 / 128} {20 / 192} {32 / 128}\n")


def test_evaluate_command_on_an_onnx_model_prints_the_table_and_saves_yolo_txt(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    make_folder(tmp_path / "data")
    model = tmp_path / "m.onnx"
    model.write_bytes(constant_boxes_model("yolov5", [[30, 20, 10, 16, 0.9, 1.0, 0.1]]))
    assert main([str(model), str(tmp_path / "data"), "--save", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert "mAP@.5" in out
    row = next(line for line in out.splitlines() if line.startswith("all"))
    assert row.split()[1:5] == ["1.000", "1.000", "1.000", "1.000"]
    saved = (tmp_path / "out" / "im0.txt").read_text().split()
    assert saved[0] == "0" and float(saved[5]) == pytest.approx(0.9, abs=1e-4)
    assert [float(v) for v in saved[1:5]] == pytest.approx([60 / 192, 40 / 128, 20 / 192, 32 / 128], abs=1e-5)
    png = cv2.imread(str(tmp_path / "out" / "pr_curve.png"))
    assert png is not None and png.shape[0] > 300


@pytest.mark.parametrize("bad", ["missing", "garbage"])
def test_evaluate_with_a_bad_model_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], bad: str
) -> None:
    make_folder(tmp_path / "data")
    model = tmp_path / "m.onnx"
    if bad == "garbage":
        model.write_bytes(b"\x00\x01 not a model" * 50)
    assert main([str(model), str(tmp_path / "data")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "m.onnx" in err


def test_evaluate_classical_runs_on_a_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "data"
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    image = np.full((240, 320, 3), (90, 100, 95), dtype=np.uint8)
    cone = np.array([[150, 60], [170, 60], [190, 180], [130, 180]], dtype=np.int32)
    cv2.fillPoly(image, [cone], (0, 110, 255))
    cv2.imwrite(str(root / "images" / "cone.png"), image)
    (root / "labels" / "cone.txt").write_text(f"0 {160 / 320} {120 / 240} {60 / 320} {120 / 240}\n")
    assert main(["classical", str(root)]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("all"))
    assert float(row.split()[3]) == 1.0
