"""Path: arc length, projection (signs, hint window), interpolation, curvature."""

from __future__ import annotations

import math

import numpy as np
import pytest

from avapp.pipeline.path import Path, wrap_angle


def test_rejects_degenerate_paths() -> None:
    with pytest.raises(ValueError):
        Path([[0.0, 0.0]])
    with pytest.raises(ValueError):
        Path([[1.0, 1.0], [1.0, 1.0]])
    with pytest.raises(ValueError):
        Path(np.zeros((3, 3)))


def test_length_and_duplicate_vertices() -> None:
    # 3-4-5 triangle legs: 3 + 4 = 7 m; the duplicate vertex is dropped.
    p = Path([[0.0, 0.0], [3.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    assert p.length_m == pytest.approx(7.0, abs=1e-12)
    assert p.n_segments == 2


def test_projection_sign_left_positive() -> None:
    p = Path([[0.0, 0.0], [10.0, 0.0]])
    left = p.project(4.0, 0.5)
    assert left.cross_track_error_m == pytest.approx(0.5, abs=1e-12)
    assert left.s_m == pytest.approx(4.0, abs=1e-12)
    assert left.distance_m == pytest.approx(0.5, abs=1e-12)
    assert left.heading_rad == pytest.approx(0.0, abs=1e-12)
    right = p.project(4.0, -0.25)
    assert right.cross_track_error_m == pytest.approx(-0.25, abs=1e-12)
    # Beyond the end: clamped to the end point, distance sqrt(1^2 + 1^2).
    beyond = p.project(11.0, 1.0)
    assert beyond.s_m == pytest.approx(10.0, abs=1e-12)
    assert beyond.distance_m == pytest.approx(math.sqrt(2.0), abs=1e-12)
    assert beyond.cross_track_error_m > 0.0


def test_projection_sign_on_a_path_going_minus_x() -> None:
    # Heading pi: left of the path is -y.
    p = Path([[10.0, 0.0], [0.0, 0.0]])
    proj = p.project(3.0, -1.0)
    assert proj.cross_track_error_m == pytest.approx(1.0, abs=1e-12)
    assert proj.s_m == pytest.approx(7.0, abs=1e-12)
    assert abs(proj.heading_rad) == pytest.approx(math.pi, abs=1e-12)


def test_hint_window_keeps_the_right_branch_of_a_hairpin() -> None:
    # Out along y = 0 for 20 m, U-turn, back along y = 1.0: the returning branch
    # is 1.0 m away. A point at (5, 0.6) is closer to the return branch.
    xs = np.arange(0.0, 20.0 + 1e-9, 0.1)
    out = np.column_stack([xs, np.zeros_like(xs)])
    th = np.linspace(-math.pi / 2, math.pi / 2, 32)[1:-1]
    turn = np.column_stack([20.0 + 0.5 * np.cos(th), 0.5 + 0.5 * np.sin(th)])
    back = np.column_stack([xs[::-1], np.ones_like(xs)])
    p = Path(np.vstack([out, turn, back]))
    assert p.window_m == pytest.approx(max(1.0, 20.0 * p.length_m / p.n_segments))
    global_proj = p.project(5.0, 0.6)
    assert global_proj.s_m > 20.0  # the return branch wins without a hint
    hint = p.project(5.0, 0.0).index
    hinted = p.project(5.0, 0.6, hint_index=hint)
    assert hinted.s_m == pytest.approx(5.0, abs=1e-9)
    assert hinted.cross_track_error_m == pytest.approx(0.6, abs=1e-9)
    # Out-of-range hints are clamped, not errors.
    assert p.project(0.0, 0.0, hint_index=-5).s_m == pytest.approx(0.0)
    assert p.project(0.0, 1.0, hint_index=10_000).s_m == pytest.approx(p.length_m, abs=1e-9)


def test_point_and_heading_at_are_clamped() -> None:
    p = Path([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    assert p.point_at(1.5) == pytest.approx((1.5, 0.0))
    assert p.point_at(5.0) == pytest.approx((3.0, 2.0))
    assert p.point_at(-1.0) == pytest.approx((0.0, 0.0))
    assert p.point_at(99.0) == pytest.approx((3.0, 4.0))
    assert p.heading_at(1.0) == pytest.approx(0.0)
    assert p.heading_at(5.0) == pytest.approx(math.pi / 2)
    assert p.heading_at(99.0) == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("spacing_m", [0.05, 0.2, 0.5])
def test_curvature_of_a_sampled_circle(spacing_m: float) -> None:
    r = 4.0
    th = np.arange(0.0, math.pi, spacing_m / r)
    left = Path(np.column_stack([r * np.sin(th), r * (1.0 - np.cos(th))]))
    s = 0.5 * left.length_m
    # Chords are shorter than the arc: kappa_est = dth / (2 r sin(dth / 2))
    # = (1 / r)(1 + dth^2 / 24), 0.07 % at dth = 0.5 / 4 rad.
    assert left.curvature_at(s) == pytest.approx(1.0 / r, rel=1e-3)
    right = Path(np.column_stack([r * np.sin(th), -r * (1.0 - np.cos(th))]))
    assert right.curvature_at(s) == pytest.approx(-1.0 / r, rel=1e-3)


def test_curvature_across_the_pi_wrap() -> None:
    # A left circle traversed through heading +-pi (its top point, going -x).
    r = 2.0
    th = np.arange(0.5 * math.pi, 1.5 * math.pi, 0.05 / r)
    p = Path(np.column_stack([r * np.cos(th), r * np.sin(th)]))
    for s in np.linspace(0.3, p.length_m - 0.3, 11):
        assert p.curvature_at(float(s)) == pytest.approx(1.0 / r, rel=1e-3)
    straight = Path([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    assert straight.curvature_at(1.0) == 0.0


def test_wrap_angle_half_open() -> None:
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3.0 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-0.5) == pytest.approx(-0.5)
    assert wrap_angle(2.0 * math.pi + 0.25) == pytest.approx(0.25)


def test_scalar_window_search_is_the_numpy_search_to_the_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    """A hinted window is searched on Python floats: the same projection as numpy's, ties and NaN included."""
    import avapp.pipeline.path as path_module

    rng = np.random.default_rng(5)
    theta = np.linspace(0.0, 2.0 * np.pi, 300)
    path = Path(np.column_stack([3.0 * np.cos(theta), 2.0 * np.sin(2.0 * theta)]))
    queries = [
        (float(x), float(y), int(h))
        for x, y, h in zip(*rng.uniform(-4, 4, (2, 500)), rng.integers(0, 299, 500), strict=True)
    ]
    queries += [(0.0, 0.0, 10), (math.nan, 0.0, 5), (3.0, 0.0, 0)]
    # A closed square of 40 segments searched whole: ties between its first and last segment.
    square = Path([[0.0, 0.0], *([x, 0.0] for x in np.linspace(0.1, 1.0, 10)), [1.0, 1.0], [0.0, 1.0], [0.0, 0.0]])
    corners = [(0.0, 0.0, None), (-0.5, -0.5, None), (0.5, 0.5, None), (1.0, 1.0, None), (0.05, 0.0, 0)]

    def answers() -> list[str]:
        return [repr(path.project(x, y, hint_index=h)) for x, y, h in queries] + [
            repr(square.project(x, y, hint_index=h)) for x, y, h in corners
        ]

    scalar = answers()
    assert square.project(0.0, 0.0).index == 0
    monkeypatch.setattr(path_module, "_SCALAR_SEARCH_MAX", 0)
    assert answers() == scalar
