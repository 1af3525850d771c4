"""Calibration on OpenCV's chessboard photographs (tests/data/calib) and a floor board's pose."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from avapp.calibration import (
    Board,
    Detection,
    base_from_floor_board,
    board_field_deg,
    calibrate,
    calibrate_stereo,
    camera_pose_from_board,
    detect,
    lens_limit_deg,
    main,
    parse_pattern,
    pose_angles_deg,
    same_numbering,
)
from avapp.camera import (
    CameraModel,
    load_rig,
    mount_pose,
    read_camera_file,
    read_rig,
    rvec_tvec,
    write_camera_file,
    write_rig,
)
from avapp.errors import ConfigError

DATA = Path(__file__).resolve().parents[1] / "data" / "calib"
LEFT = sorted(str(p) for p in DATA.glob("left[0-9]*.jpg"))
RIGHT = sorted(str(p) for p in DATA.glob("right[0-9]*.jpg"))
BOARD = Board(9, 6, 0.025)


@pytest.fixture(scope="module")
def left_views() -> list[Detection]:
    return [detect(path, BOARD) for path in LEFT]


@pytest.fixture(scope="module")
def right_views() -> list[Detection]:
    return [detect(path, BOARD) for path in RIGHT]


def _published() -> tuple[npt.NDArray[np.float64], float]:
    storage = cv2.FileStorage(str(DATA / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    try:
        return np.asarray(storage.getNode("camera_matrix").mat()), storage.getNode("avg_reprojection_error").real()
    finally:
        storage.release()


def _corners(views: list[Detection]) -> list[npt.NDArray[np.float64]]:
    return [v.corners for v in views if v.corners is not None]


def _blank_image(path: Path) -> str:
    rng = np.random.default_rng(5)
    cv2.imwrite(str(path), rng.integers(90, 160, (480, 640), dtype=np.uint8))
    return str(path)


def test_the_sample_set_is_complete() -> None:
    assert len(LEFT) == len(RIGHT) == 13


def test_every_sample_board_is_found_with_subpixel_corners(left_views: list[Detection]) -> None:
    assert all(v.corners is not None and v.corners.shape == (54, 2) for v in left_views)
    # Refined: not on the integer/half-pixel grid findChessboardCorners starts from.
    corners = np.concatenate(_corners(left_views))
    assert np.mean(np.abs(corners * 2.0 - np.round(corners * 2.0)) > 0.01) > 0.9


def test_calibration_of_the_samples_matches_opencvs_published_intrinsics(left_views: list[Detection]) -> None:
    fit = calibrate(BOARD.object_points(), _corners(left_views), (640, 480), "standard")
    published, published_rms = _published()
    ours = fit.camera_matrix
    for (r, c), name in zip(((0, 0), (1, 1), (0, 2), (1, 2)), ("fx", "fy", "cx", "cy"), strict=True):
        assert ours[r, c] == pytest.approx(published[r, c], rel=0.01), name
    # Measured here: fx 536.07, fy 536.01, cx 342.37, cy 235.53 against 535.92, 535.92, 342.28, 235.57.
    assert np.max(np.abs(ours - published)) < 1.0
    assert len(fit.per_view_px) == 13
    assert fit.rms_px == pytest.approx(published_rms, abs=0.05)
    # The worst view is the 2nd, as in OpenCV's result.
    assert int(np.argmax(fit.per_view_px)) == 1


def test_the_three_lens_models_fit_the_samples(left_views: list[Detection]) -> None:
    fits = {
        m: calibrate(BOARD.object_points(), _corners(left_views), (640, 480), m)
        for m in ("standard", "rational", "fisheye")
    }
    assert fits["standard"].dist_coeffs.shape == (5,)
    assert fits["rational"].dist_coeffs.shape == (8,)
    assert fits["fisheye"].dist_coeffs.shape == (4,)
    # The rational model has three more parameters: it can only fit as well or better.
    assert fits["rational"].rms_px <= fits["standard"].rms_px + 1e-6
    for fit in fits.values():
        assert fit.rms_px < 0.5
        assert fit.camera_matrix[0, 0] == pytest.approx(535.9, rel=0.01)


def test_the_stereo_pairs_rectify_to_rows(left_views: list[Detection], right_views: list[Detection]) -> None:
    stereo = calibrate_stereo(BOARD.object_points(), _corners(left_views), _corners(right_views), (640, 480))
    # Measured here: mean |y_left - y_right| 0.141 px over 13 x 54 corners; baseline 0.0836 m (25 mm squares).
    assert stereo.mean_vertical_px < 0.5
    assert stereo.views == 13
    assert 0.05 < float(np.linalg.norm(stereo.translation)) < 0.12
    assert stereo.translation[0] < 0.0  # the right eye is to the right: p_right = R p_left + T
    # Rectified: both eyes share rows (same fy, cy) and P2 carries the baseline along x only.
    assert stereo.proj_left[1, 2] == pytest.approx(stereo.proj_right[1, 2])
    assert stereo.proj_right[1, 3] == pytest.approx(0.0, abs=1e-9)


def test_cli_calibrates_writes_the_camera_file_and_names_a_missing_board(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from avapp.main import main as avapp_main  # through the subcommand table

    blank = _blank_image(tmp_path / "no_board.png")
    out = tmp_path / "left.yaml"
    code = avapp_main(["calibrate", "--pattern", "9x6", "--square", "0.025", "--out", str(out), *LEFT, blank])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    skipped = [line for line in captured.err.splitlines() if "skipped" in line]
    assert skipped == [f"avapp calibrate: {blank}: no 9x6 chessboard found, skipped"]
    for model in ("standard", "rational", "fisheye"):
        assert any(line.split()[:1] == [model] for line in captured.out.splitlines()), model
    assert "left02.jpg: 1.2" in captured.out  # per image
    camera = read_camera_file(out)
    published, _ = _published()
    np.testing.assert_allclose(camera.camera_matrix, published, rtol=0.01, atol=1e-9)
    assert (camera.width_px, camera.height_px) == (640, 480)
    assert camera.dist_coeffs.shape == (5,)


def test_cli_writes_the_rational_model(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], left_views: list[Detection]
) -> None:
    out = tmp_path / "left.yaml"
    args = ["--pattern", "9x6", "--square", "0.025", "--model", "rational", "--out", str(out), *LEFT]
    code = main(args)
    err = capsys.readouterr().err
    assert code == 0, err
    camera = read_camera_file(out)
    assert camera.dist_coeffs.shape == (8,)
    # Thirteen views do not pin k4-k6 down (a near pole-zero pair about 16 degrees off axis):
    # whether the fit folds inside the boards' field depends on the OpenCV build (5.1: at 16.0
    # degrees; 4.11: not), and the command says so exactly when it does.
    fit = calibrate(BOARD.object_points(), _corners(left_views), (640, 480), "rational")
    folds_in_field = lens_limit_deg(fit) < board_field_deg(BOARD.object_points(), fit)
    assert ("inside the boards'" in err) == folds_in_field
    assert camera.max_field_radius == pytest.approx(math.tan(math.radians(lens_limit_deg(fit))))


def test_a_lens_that_folds_inside_its_field_is_found() -> None:
    # The rational fit of the left samples by OpenCV 5.1: its radial factor's numerator and
    # denominator nearly vanish together at r = 0.288, where r_d turns back by about a pixel.
    d = [-24.2098889, 147.181824, 0.00182524411, -0.000360159195, -7.84715165, -23.935163, 140.541153, 32.2829169]
    k = np.array([[536.024, 0.0, 342.852], [0.0, 535.876, 235.734], [0.0, 0.0, 1.0]])
    camera = CameraModel("left", 640, 480, k, np.array(d), np.eye(4))
    assert math.degrees(math.atan(camera.max_field_radius)) == pytest.approx(16.0, abs=0.1)
    with pytest.raises(ValueError, match="folds"):
        camera.pixel_rays()
    r = np.linspace(0.28, 0.295, 20001)
    s = r * r
    r_d = r * (1 + s * (d[0] + s * (d[1] + s * d[4]))) / (1 + s * (d[5] + s * (d[6] + s * d[7])))
    first_fall = r[np.argmax(np.diff(r_d) < 0.0)]
    assert first_fall == pytest.approx(camera.max_field_radius, abs=1e-4)


def test_cli_stereo_writes_opencvs_names(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "pair.yaml"
    code = main(["--pattern", "9x6", "--square", "0.025", "--out", str(out), "--stereo", *LEFT, "--right", *RIGHT])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "mean |y_left - y_right| 0.1" in captured.out
    storage = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    try:
        shapes = {
            key: storage.getNode(key).mat().shape
            for key in ("M1", "D1", "M2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q")
        }
    finally:
        storage.release()
    assert shapes["M1"] == shapes["M2"] == shapes["R"] == (3, 3)
    assert shapes["P1"] == shapes["P2"] == (3, 4)
    assert shapes["Q"] == (4, 4) and shapes["T"] == (3, 1)


def test_floor_board_corners_give_back_the_cameras_pose() -> None:
    camera = load_rig("r2g").pair("front").left
    board = Board(9, 6, 0.03)
    base_from_board = base_from_floor_board(0.60, 0.15, math.radians(-90.0))
    corners_base = (base_from_board @ np.column_stack([board.object_points(), np.ones(54)]).T).T[:, :3]
    rvec, tvec = rvec_tvec(camera.camera_from_base)
    px, _ = cv2.projectPoints(corners_base.reshape(-1, 1, 3), rvec, tvec, camera.camera_matrix, camera.dist_coeffs)
    pose, rms = camera_pose_from_board(np.asarray(px, dtype=np.float64).reshape(-1, 2), board, camera, base_from_board)
    np.testing.assert_allclose(pose, camera.base_from_camera, atol=1e-6)
    assert rms < 1e-4
    yaw, pitch, roll = pose_angles_deg(mount_pose(x_m=0, y_m=0, z_m=0.1, yaw_rad=0.3, pitch_down_rad=0.2, roll_rad=0.1))
    assert (yaw, pitch, roll) == pytest.approx(tuple(math.degrees(a) for a in (0.3, 0.2, 0.1)))


def _render_floor_board(
    camera: CameraModel, board: Board, base_from_board: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """A grayscale image of a chessboard (one square of white margin) lying on a grey floor."""
    rays = camera.pixel_rays().reshape(-1, 3) @ camera.base_from_camera[:3, :3].T
    origin = camera.position_m
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (base_from_board[2, 3] - origin[2]) / rays[:, 2]
    floor = origin + t[:, None] * rays
    local = (floor - base_from_board[:3, 3]) @ base_from_board[:3, :3]
    s = board.square_m
    i = np.floor(local[:, 0] / s + 1.0)
    j = np.floor(local[:, 1] / s + 1.0)
    on_board = (i >= 0) & (i <= board.cols) & (j >= 0) & (j <= board.rows) & (t > 0)
    margin = (i >= -1) & (i <= board.cols + 1) & (j >= -1) & (j <= board.rows + 1) & (t > 0)
    image = np.full(len(rays), 110.0)
    image[margin] = 235.0
    image[on_board & ((i + j) % 2 == 0)] = 25.0
    gray = image.reshape(camera.height_px, camera.width_px).astype(np.uint8)
    return np.asarray(cv2.GaussianBlur(gray, (3, 3), 0.8))


def test_cli_extrinsics_writes_the_pose_into_the_rig(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rig = load_rig("r2g")
    camera = rig.pair("front").left
    board = Board(9, 6, 0.03)
    image = tmp_path / "floor.png"
    cv2.imwrite(str(image), _render_floor_board(camera, board, base_from_floor_board(0.60, 0.15, math.radians(-90.0))))
    out = tmp_path / "rig"
    args = ["--extrinsics", "--rig", "r2g", "--eye", "front_left", "--board-pose", "0.60,0.15,-90"]
    code = main([*args, "--pattern", "9x6", "--square", "0.03", "--out", str(out), str(image)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    written = read_rig(out / "rig.yaml")
    found = written.pair("front").left.base_from_camera
    # A rendered image, corners found in it: within millimetres and a tenth of a degree.
    assert np.max(np.abs(found[:3, 3] - camera.base_from_camera[:3, 3])) < 0.003
    angle = math.degrees(math.acos(min(1.0, (np.trace(found[:3, :3].T @ camera.base_from_camera[:3, :3]) - 1) / 2)))
    assert angle < 0.2
    # The other eyes are untouched.
    assert written.pair("rear").right.same_as(rig.pair("rear").right, tolerance=1e-9)


def test_pattern_text_is_parsed() -> None:
    assert parse_pattern("9x6") == (9, 6)
    assert parse_pattern(" 8X6 ") == (8, 6)
    for bad in ("9by6", "9x", "x6", "1x6", "9x6x2", ""):
        with pytest.raises(ConfigError, match="--pattern"):
            parse_pattern(bad)


@pytest.mark.parametrize(
    "argv",
    [
        ["--pattern", "9by6", "--square", "0.025", "--out", "x.yaml", "img.jpg"],
        ["--pattern", "9x6", "--square", "-1", "--out", "x.yaml", "img.jpg"],
        ["--pattern", "9x6", "--square", "0.025", "--out", "x.yaml"],
        ["--pattern", "9x6", "--square", "0.025", "--model", "pinhole", "--out", "x.yaml", "img.jpg"],
        ["--square", "0.025", "--out", "x.yaml", "img.jpg"],
        ["--pattern", "9x6", "--square", "0.025", "--out", "x.yaml", "--stereo", "a.jpg", "--right", "b.jpg", "c.jpg"],
        ["--pattern", "9x6", "--square", "0.025", "--extrinsics", "img.jpg"],
    ],
)
def test_bad_command_lines_are_one_line_and_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert len(captured.err.strip().splitlines()) == 1, captured.err
    assert captured.err.startswith("avapp calibrate: ")


def test_too_few_boards_is_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blank = _blank_image(tmp_path / "blank.png")
    missing = str(tmp_path / "missing.jpg")
    code = main(["--pattern", "9x6", "--square", "0.025", "--out", str(tmp_path / "x.yaml"), blank, missing, *LEFT[:2]])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert lines[0].endswith("no 9x6 chessboard found, skipped")
    assert lines[1] == f"avapp calibrate: {missing}: not a readable image, skipped"
    assert "at least 3 images, found 2" in lines[2]
    assert not (tmp_path / "x.yaml").exists()


def test_an_unwritable_output_is_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "no" / "such" / "dir" / "left.yaml"
    assert main(["--pattern", "9x6", "--square", "0.025", "--out", str(out), *LEFT]) == 2
    assert "cannot write" in capsys.readouterr().err.strip().splitlines()[-1]


def test_cli_writes_the_fisheye_model_and_the_file_reads_back_as_that_lens(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "left.yaml"
    assert main(["--pattern", "9x6", "--square", "0.025", "--model", "fisheye", "--out", str(out), *LEFT]) == 0
    # The boards reach 29.5 degrees off axis; the fitted fisheye polynomial turns back at 40.7,
    # short of the image corners, and the command says so.
    assert "folds 40.7 deg off axis, inside the image but beyond the boards' 29.5 deg" in capsys.readouterr().err
    camera = read_camera_file(out)
    assert camera.lens_model == "fisheye" and camera.dist_coeffs.shape == (4,)
    assert "distortion_model: fisheye" in out.read_text()
    # Its projection is cv2.fisheye's, and undistortion inverts it over the image.
    points = np.array([[0.1, -0.05, 1.0], [-0.4, 0.3, 1.0], [0.5, 0.35, 1.2]])
    fisheye: Any = cv2.fisheye
    expected, _ = fisheye.projectPoints(
        points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera.camera_matrix, camera.dist_coeffs
    )
    pixels = camera.project_camera(points).pixels
    np.testing.assert_allclose(pixels, expected.reshape(-1, 2), atol=1e-9)
    np.testing.assert_allclose(camera.undistort_pixels(pixels), points[:, :2] / points[:, 2:], atol=1e-7)
    with pytest.raises(ValueError, match="folds"):
        camera.pixel_rays()
    valid = CameraModel(
        "fish", 640, 480, camera.camera_matrix, np.array([0.02, -0.005, 0.001, 0.0]), np.eye(4), "fisheye"
    )
    rays = valid.pixel_rays()
    assert rays.shape == (480, 640, 3)
    assert valid.field_of_view_deg()[0] > 60.0
    again = tmp_path / "again.yaml"
    write_camera_file(camera, again)
    assert read_camera_file(again).same_as(camera)
    bad = tmp_path / "bad.yaml"
    bad.write_text(out.read_text().replace("distortion_model: fisheye", "distortion_model: mirror"))
    with pytest.raises(ConfigError, match=r"key 'distortion_model': must be one of pinhole, fisheye"):
        read_camera_file(bad)


def test_the_fisheye_stereo_pair_rectifies_too(left_views: list[Detection], right_views: list[Detection]) -> None:
    stereo = calibrate_stereo(BOARD.object_points(), _corners(left_views), _corners(right_views), (640, 480), "fisheye")
    # Measured here: 0.149 px.
    assert stereo.mean_vertical_px < 0.5


def test_a_stereo_fit_that_runs_away_is_exit_2_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "pair.yaml"
    args = ["--pattern", "9x6", "--square", "0.025", "--model", "rational", "--out", str(out)]
    assert main([*args, "--stereo", *LEFT, "--right", *RIGHT]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    # Measured: pair RMS 3.8e17 px (OpenCV 5.1), 8.3e15 px (4.11) against the eyes' 0.4 px.
    assert len(err) == 1 and "diverged" in err[0]
    assert not out.exists()


def test_a_fisheye_cameras_pose_from_floor_board_corners() -> None:
    k = np.array([[420.0, 0.0, 639.5], [0.0, 420.0, 359.5], [0.0, 0.0, 1.0]])
    pose = mount_pose(x_m=0.2, y_m=0.0, z_m=0.15, yaw_rad=0.05, pitch_down_rad=math.radians(15.0), roll_rad=0.02)
    camera = CameraModel("fish", 1280, 720, k, np.array([0.05, -0.01, 0.002, -0.0005]), pose, "fisheye")
    board = Board(9, 6, 0.03)
    base_from_board = base_from_floor_board(0.60, 0.15, math.radians(-90.0))
    corners_base = (base_from_board @ np.column_stack([board.object_points(), np.ones(54)]).T).T[:, :3]
    pixels = camera.project(corners_base).pixels
    found, rms = camera_pose_from_board(pixels, board, camera, base_from_board)
    np.testing.assert_allclose(found, pose, atol=1e-6)
    assert rms < 1e-4


def _cone_csv(path: Path, camera: CameraModel, noise_px: float) -> None:
    rng = np.random.default_rng(21)
    points = np.array([[0.3, 0.0], [0.6, 0.4], [1.0, -0.3], [0.5, -0.45], [1.4, 0.5], [0.8, 0.05]])
    # The side eye looks along -y: turn the layout to its side of the car.
    points = points @ np.array([[0.0, -1.0], [1.0, 0.0]])
    centres = np.column_stack([points, np.full(len(points), 0.035)])
    rvec, tvec = rvec_tvec(camera.camera_from_base)
    px, _ = cv2.projectPoints(centres.reshape(-1, 1, 3), rvec, tvec, camera.camera_matrix, camera.dist_coeffs)
    pixels = np.asarray(px, dtype=np.float64).reshape(-1, 2) + rng.normal(0.0, noise_px, (len(points), 2))
    assert camera.project(centres).visible.all()
    rows = [f"{u:.4f},{v:.4f},{x:.4f},{y:.4f},{z:.4f}" for (u, v), (x, y, z) in zip(pixels, centres, strict=True)]
    path.write_text("# cone centres in the right_left eye\nu_px,v_px,x_m,y_m,z_m\n" + "\n".join(rows) + "\n")


@pytest.mark.parametrize(("noise_px", "position_m", "angle_deg"), [(0.0, 1e-4, 0.01), (0.5, 0.01, 0.5)])
def test_cli_extrinsics_from_cones_at_known_places(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], noise_px: float, position_m: float, angle_deg: float
) -> None:
    camera = load_rig("r2g").pair("right").left
    csv = tmp_path / "cones.csv"
    _cone_csv(csv, camera, noise_px)
    out = tmp_path / "rig"
    code = main(["--extrinsics", "--rig", "r2g", "--eye", "right_left", "--cones", str(csv), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "right_left: 6 cones" in captured.out
    found = read_rig(out / "rig.yaml").pair("right").left.base_from_camera
    assert np.max(np.abs(found[:3, 3] - camera.base_from_camera[:3, 3])) < position_m
    cos = (np.trace(found[:3, :3].T @ camera.base_from_camera[:3, :3]) - 1.0) / 2.0
    assert math.degrees(math.acos(min(1.0, cos))) < angle_deg


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("u,v,x,y,z\n1,2,3,4,5\n", "line 1: expected the header u_px,v_px,x_m,y_m,z_m"),
        ("u_px,v_px,x_m,y_m,z_m\n1,2,3,4\n", "row 2: expected five numbers"),
        ("u_px,v_px,x_m,y_m,z_m\n1,2,3,4,nan\n", "row 2: expected five numbers"),
        ("u_px,v_px,x_m,y_m,z_m\n1,2,3,4,0\n5,6,7,8,0\n", "needs at least 4 points"),
    ],
)
def test_a_bad_cone_file_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, message: str
) -> None:
    csv = tmp_path / "cones.csv"
    csv.write_text(text)
    out = tmp_path / "rig"
    assert main(["--extrinsics", "--rig", "r2g", "--eye", "right_left", "--cones", str(csv), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()


def test_cli_writes_a_calibrated_lens_into_a_rig_and_keeps_the_pose(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rig = load_rig("r2g").scaled(640, 480)
    folder = tmp_path / "rig"
    write_rig(rig, folder)
    args = ["--pattern", "9x6", "--square", "0.025", "--rig", str(folder), "--eye", "front_left", *LEFT]
    assert main(args) == 0, capsys.readouterr().err
    written = read_rig(folder / "rig.yaml")
    eye = written.pair("front").left
    published, _ = _published()
    np.testing.assert_allclose(eye.camera_matrix, published, rtol=0.01, atol=1e-9)
    np.testing.assert_allclose(eye.base_from_camera, rig.pair("front").left.base_from_camera, atol=1e-12)
    assert written.pair("front").right.same_as(rig.pair("front").right, tolerance=1e-9)
    # The shipped rig's eyes are 1280 x 720: the samples' 640 x 480 lens does not fit its pair.
    capsys.readouterr()
    assert main(["--pattern", "9x6", "--square", "0.025", "--rig", "r2g", "--eye", "front_left", *LEFT]) == 2
    assert "different image sizes" in capsys.readouterr().err.strip().splitlines()[-1]


def test_a_board_numbered_from_the_other_end_in_one_eye_is_renumbered(
    left_views: list[Detection], right_views: list[Detection]
) -> None:
    left, right = _corners(left_views), _corners(right_views)
    flipped = [c[::-1].copy() if i % 3 == 0 else c for i, c in enumerate(right)]
    fixed = [same_numbering(lc, rc) for lc, rc in zip(left, flipped, strict=True)]
    for a, b in zip(fixed, right, strict=True):
        np.testing.assert_array_equal(a, b)
    stereo = calibrate_stereo(BOARD.object_points(), left, fixed, (640, 480))
    assert stereo.mean_vertical_px < 0.5
