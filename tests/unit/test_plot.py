"""The run plot: rendered on synthetic data and checked on its pixels."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from avapp import plot
from avapp.plot import HEIGHT, WIDTH, PlotData, nice_step, pose_xy_at, render_plot, write_plot

Image = npt.NDArray[np.uint8]
MAX_STEER = 0.5
COLLISION_XY = (0.0, 2.0)  # on the circle, a quarter lap in


def near(img: Image, color: tuple[int, int, int], tol: int = 25) -> npt.NDArray[np.bool_]:
    """Pixels within ``tol`` of ``color`` on every channel."""
    diff = np.abs(img.astype(np.int16) - np.array(color, dtype=np.int16))
    mask: npt.NDArray[np.bool_] = diff.max(axis=2) <= tol
    return mask


def window(mask: npt.NDArray[np.bool_], xy: npt.NDArray[Any], half: int) -> npt.NDArray[np.bool_]:
    col, row = int(xy[0]), int(xy[1])
    out: npt.NDArray[np.bool_] = mask[row - half : row + half + 1, col - half : col + half + 1]
    return out


def circle_data(samples: int = 600, route_points: int = 400, **changes: Any) -> PlotData:
    """A 2 m radius circle route driven counter-clockwise for three quarters of a lap, from (2, 0)."""
    phi = np.linspace(0.0, 2 * math.pi, route_points)
    route = np.stack([2 * np.cos(phi), 2 * np.sin(phi)], axis=1)
    theta = np.linspace(0.0, 1.5 * math.pi, samples)
    t = np.linspace(0.0, (samples - 1) * 0.01, samples)
    steer_cmd = 0.8 * np.sin(t)  # exceeds the limit: drawing must clip at the panel edge
    steer_cmd[:10] = np.nan  # no command before the first control tick
    data = PlotData(
        route_xy=route,
        cones_xy=np.array([[2.4, 0.0], [1.6, 0.0], [0.0, 2.4], [0.0, 1.6]]),
        obstacles=[np.array([[-0.3, -0.3], [0.3, -0.3], [0.3, 0.3], [-0.3, 0.3]])],
        walls=[np.array([[-2.6, -2.6], [2.6, -2.6]])],
        t_s=t,
        x_m=2 * np.cos(theta),
        y_m=2 * np.sin(theta),
        yaw_rad=theta + math.pi / 2,
        steer_cmd_rad=steer_cmd,
        steer_rad=np.clip(0.6 * np.sin(t - 0.3), -MAX_STEER, MAX_STEER),  # lags, saturates
        max_steer_rad=MAX_STEER,
        collisions_xy=np.array([COLLISION_XY]),
        title="circle (r2g), sliding, feedforward kinematic, seed 0: cte rms 0.000 m, collisions 1",
    )
    return dataclasses.replace(data, **changes)


def empty_series(n: int) -> dict[str, Any]:
    return {k: np.zeros(n) for k in ("t_s", "x_m", "y_m", "yaw_rad", "steer_cmd_rad", "steer_rad")}


@pytest.fixture(scope="module")
def circle() -> tuple[PlotData, Image]:
    data = circle_data()
    return data, render_plot(data)


def test_fixed_size_whatever_the_data(circle: tuple[PlotData, Image]) -> None:
    _, img = circle
    assert img.shape == (HEIGHT, WIDTH, 3) and img.dtype == np.uint8
    big = circle_data(route_xy=np.array([[0.0, 0.0], [500.0, 20.0]]))
    assert render_plot(big).shape == (HEIGHT, WIDTH, 3)


def test_collision_marked_where_it_happened(circle: tuple[PlotData, Image]) -> None:
    data, img = circle
    layout = plot._Layout.of(data)
    at = layout.map_px(np.array([COLLISION_XY]))[0]
    red = near(img, plot._COLLISION)
    assert window(red, at, 10).sum() >= 30  # the cross's strokes
    left, top, right, bottom = plot._MAP_BOX
    red_map = red[top:bottom, left:right].copy()
    red_map[at[1] - top - 12 : at[1] - top + 13, at[0] - left - 12 : at[0] - left + 13] = False
    assert red_map.sum() == 0  # nothing else on the map is collision red


def test_start_and_finish_markers_with_heading_arrows(circle: tuple[PlotData, Image]) -> None:
    data, img = circle
    layout = plot._Layout.of(data)
    for index, color in ((0, plot._START), (-1, plot._FINISH)):
        at = layout.map_px(np.array([[data.x_m[index], data.y_m[index]]]))[0]
        mask = near(img, color)
        assert window(mask, at, 4).sum() >= 40  # the filled marker
        yaw = float(data.yaw_rad[index])
        ahead = at + np.round(30 * np.array([math.cos(yaw), -math.sin(yaw)])).astype(int)
        behind = at - np.round(30 * np.array([math.cos(yaw), -math.sin(yaw)])).astype(int)
        assert window(mask, ahead, 3).any()  # the arrow points along the heading...
        assert not window(mask, behind, 3).any()  # ...not backwards


def test_route_and_cones_drawn(circle: tuple[PlotData, Image]) -> None:
    data, img = circle
    layout = plot._Layout.of(data)
    grey, blue = near(img, plot._ROUTE, tol=10), near(img, plot._TRACK)
    for angle_deg in (135, 180, 225):  # driven: the path over the route
        a = math.radians(angle_deg)
        p = layout.map_px(np.array([[2 * math.cos(a), 2 * math.sin(a)]]))[0]
        assert window(grey, p, 6).any() and window(blue, p, 2).any()
    not_driven = layout.map_px(np.array([[math.sqrt(2), -math.sqrt(2)]]))[0]
    assert window(grey, not_driven, 2).all() and not window(blue, not_driven, 6).any()
    assert not window(grey | blue, layout.map_px(np.array([[1.0, 0.0]]))[0], 20).any()
    cones = layout.map_px(data.cones_xy)
    orange = near(img, plot._CONE)
    assert all(window(orange, c, 2).sum() >= 5 for c in cones)
    obstacle = layout.map_px(np.array([[0.0, 0.0]]))[0]
    assert window(near(img, plot._OBSTACLE, tol=5), obstacle, 10).all()


def test_map_ticks_in_metres_at_a_nice_step(circle: tuple[PlotData, Image]) -> None:
    data, img = circle
    layout = plot._Layout.of(data)
    step = nice_step(plot._MAP_TICK_PX / layout.map_scale)
    assert step in (0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
    left, top, right, bottom = plot._MAP_BOX
    lo, hi = layout.map_view_m()
    xs = np.arange(math.ceil(lo[0] / step), math.floor(hi[0] / step) + 1) * step
    ys = np.arange(math.ceil(lo[1] / step), math.floor(hi[1] / step) + 1) * step
    assert len(xs) >= 4 and len(ys) >= 4
    dark = near(img, plot._FRAME, tol=30)
    for col in layout.map_px(np.stack([xs, np.zeros_like(xs)], axis=1))[:, 0]:
        assert dark[bottom + 3, col - 1 : col + 2].any()  # tick mark below the map
    for row in layout.map_px(np.stack([np.zeros_like(ys), ys], axis=1))[:, 1]:
        assert dark[row - 1 : row + 2, left - 3].any()  # tick mark left of the map
    # Equal aspect: a metre is as many pixels along x as along y, measured on the tick marks.
    x_marks = np.flatnonzero(np.diff(dark[bottom + 3, left:right].astype(np.int8)) == 1)
    y_marks = np.flatnonzero(np.diff(dark[top:bottom, left - 3].astype(np.int8)) == 1)
    assert len(x_marks) == len(xs) and len(y_marks) == len(ys)
    assert np.ptp(np.concatenate([np.diff(x_marks), np.diff(y_marks)])) <= 1
    # Tick labels: some text under each x tick.
    text = img[bottom + 8 : bottom + 30, left:right].min(axis=2) < 128
    assert text.any(axis=0).sum() > 5 * len(xs)


def test_time_ticks_in_seconds(circle: tuple[PlotData, Image]) -> None:
    data, img = circle
    layout = plot._Layout.of(data)
    _, _, _, bottom = plot._STEER_BOX
    dark = near(img, plot._FRAME, tol=30)
    # 6 s of samples: a tick every 0.5 s.
    for t in np.arange(0.0, float(data.t_s[-1]), 0.5):
        col = round(float(layout.time_col(t)))
        assert dark[bottom + 3, col - 1 : col + 2].any()


def test_steering_panel_scaled_to_the_limit(circle: tuple[PlotData, Image]) -> None:
    data, img = circle
    layout = plot._Layout.of(data)
    left, top, right, bottom = plot._STEER_BOX
    assert layout.steer_lim == pytest.approx(MAX_STEER * plot._STEER_MARGIN)
    limit = near(img, plot._LIMIT)
    inside = limit[top + 1 : bottom, left + 1 : right]
    rows_with_dashes = {top + 1 + r for r in np.flatnonzero(inside.sum(axis=1) > 0.4 * (right - left))}
    expected = {round(float(layout.steer_row(s * MAX_STEER))) for s in (1.0, -1.0)}
    assert expected <= rows_with_dashes
    assert all(min(abs(r - e) for e in expected) <= 1 for r in rows_with_dashes)
    # The limit rows sit a little inside the panel: limit + 10 %.
    for e in expected:
        assert 5 <= min(e - top, bottom - e) <= 20


def test_commanded_and_actual_steering_drawn_and_clipped(circle: tuple[PlotData, Image]) -> None:
    _, img = circle
    left, top, right, bottom = plot._STEER_BOX
    # The thin commanded line is anti-aliased: green-dominant pixels rather than its exact colour.
    bgr = img.astype(np.int16)
    cmd = (bgr[..., 1] > bgr[..., 0] + 40) & (bgr[..., 1] > bgr[..., 2] + 40)
    act = near(img, plot._STEER_ACT, tol=30)
    assert cmd[top:bottom, left:right].sum() > 300
    assert act[top:bottom, left:right].sum() > 500
    # The command passes the limit: its curve runs along the panel's edge rows, never beyond.
    assert cmd[top + 1 : top + 4, left:right].any() and cmd[bottom - 3 : bottom, left:right].any()
    map_bottom = plot._MAP_BOX[3]
    outside = cmd[map_bottom + 30 :, : plot._LEGEND_X].copy()
    outside[top - map_bottom - 30 : bottom - map_bottom - 30 + 1, left : right + 1] = False
    assert not outside.any()


def test_legend_explains_every_colour(circle: tuple[PlotData, Image]) -> None:
    _, img = circle
    legend = img[:, plot._LEGEND_X :]
    for color in (
        plot._ROUTE,
        plot._TRACK,
        plot._START,
        plot._FINISH,
        plot._CONE,
        plot._OBSTACLE,
        plot._COLLISION,
        plot._STEER_CMD,
        plot._STEER_ACT,
        plot._LIMIT,
    ):
        assert near(legend, color, tol=20).sum() >= 10, color


def test_title_drawn_on_top(circle: tuple[PlotData, Image]) -> None:
    _, img = circle
    band = img[10:42].min(axis=2) < 100
    assert band.any(axis=0).sum() > 400  # a long title line across the top
    assert render_plot(circle_data(title="x" * 400)).shape == (HEIGHT, WIDTH, 3)


@pytest.mark.parametrize(
    "changes",
    [
        pytest.param(empty_series(0), id="no samples"),
        pytest.param(empty_series(1), id="one sample"),
        pytest.param({"cones_xy": np.empty((0, 2)), "obstacles": [], "walls": []}, id="no cones or obstacles"),
        pytest.param({"collisions_xy": np.empty((0, 2))}, id="no collisions"),
        pytest.param({"steer_cmd_rad": np.full(600, np.nan)}, id="commanded all NaN"),
        pytest.param({"x_m": np.where(np.arange(600) % 50 < 5, np.nan, 1.0)}, id="gaps in the path"),
        pytest.param({"max_steer_rad": 0.0}, id="no steering limit"),
        pytest.param({"max_steer_rad": math.nan}, id="NaN steering limit"),
        pytest.param({"steer_cmd_rad": np.full(600, 1e30)}, id="huge command"),
        pytest.param(
            {**empty_series(0), "route_xy": np.empty((0, 2)), "cones_xy": np.empty((0, 2)), "obstacles": []}
            | {"walls": [], "collisions_xy": np.empty((0, 2))},
            id="nothing at all",
        ),
    ],
)
def test_empty_and_degenerate_cases_render(changes: dict[str, Any]) -> None:
    img = render_plot(circle_data(**changes))
    assert img.shape == (HEIGHT, WIDTH, 3)


def test_one_sample_shows_start_and_finish() -> None:
    series: dict[str, Any] = {k: np.array([0.0]) for k in ("t_s", "steer_cmd_rad", "steer_rad")}
    series |= {"x_m": np.array([2.0]), "y_m": np.array([0.0]), "yaw_rad": np.array([math.pi / 2])}
    data = circle_data(**series)
    img = render_plot(data)
    at = plot._Layout.of(data).map_px(np.array([[2.0, 0.0]]))[0]
    assert window(near(img, plot._START), at, 4).sum() >= 40  # start drawn over finish...
    assert window(near(img, plot._FINISH), at, 12).sum() >= 4  # ...whose corners still show


def test_series_of_different_lengths_rejected() -> None:
    with pytest.raises(ValueError, match="differ in length"):
        circle_data(steer_rad=np.zeros(3))


def test_write_plot_writes_a_png(tmp_path: Path, circle: tuple[PlotData, Image]) -> None:
    data, img = circle
    path = tmp_path / "trajectory.png"
    write_plot(path, data)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    back = cv2.imread(str(path))
    assert back is not None and np.array_equal(back, img)


def test_write_plot_reports_a_failed_write(tmp_path: Path) -> None:
    with pytest.raises(OSError):
        write_plot(tmp_path / "missing-dir" / "trajectory.png", circle_data())


def test_thousands_of_points_render() -> None:
    # Render speed is a benchmark figure (benchmarks/), not a timed test.
    image = render_plot(circle_data(samples=7000, route_points=7000))
    assert image.shape == (HEIGHT, WIDTH, 3)


@pytest.mark.parametrize(
    ("target", "step"),
    [(0.07, 0.1), (0.1, 0.1), (0.13, 0.2), (0.3, 0.5), (0.7, 1.0), (1.0, 1.0), (3.0, 5.0), (7.0, 10.0), (12.0, 20.0)],
)
def test_nice_step(target: float, step: float) -> None:
    assert nice_step(target) == pytest.approx(step)


def test_ticks_cover_the_range_without_minus_zero() -> None:
    values, decimals = plot._ticks(-0.37, 0.41, 0.2)
    assert values.tolist() == pytest.approx([-0.2, 0.0, 0.2, 0.4])
    assert decimals == 1
    assert f"{values[1]:.1f}" == "0.0"
    assert plot._ticks(-3.0, 12.0, 5.0)[1] == 0


def test_pose_xy_at() -> None:
    t = np.array([0.0, 1.0, 2.0])
    x, y = np.array([0.0, 1.0, 3.0]), np.array([0.0, -1.0, -1.0])
    out = pose_xy_at(t, x, y, np.array([0.5, 1.5, 9.0])).ravel()
    assert out.tolist() == pytest.approx([0.5, -0.5, 2.0, -1.0, 3.0, -1.0])
    assert pose_xy_at(t, x, y, np.array([])).shape == (0, 2)
    assert pose_xy_at(np.array([]), np.array([]), np.array([]), np.array([1.0])).shape == (0, 2)
