"""The watchdog's bounded sweep gives what the test of every point at every pose gives, to the bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from avapp.profiles import MODEL3, R2G
from avapp.safety.watchdog import Footprint, SweepTargets, arc_poses, arc_poses_reference, steering_profile

FOOTPRINTS = (Footprint.of(R2G), Footprint.of(MODEL3), Footprint(0.05, 0.3, 0.1))  # the last: axle ahead of the box


def _poses(curvatures: np.ndarray, direction: int, step_m: float) -> tuple[np.ndarray, ...]:
    dsigma = direction * step_m
    dtheta = curvatures * dsigma
    theta = np.concatenate([[0.0], np.cumsum(dtheta)])
    mid = theta[:-1] + 0.5 * dtheta
    tx = np.concatenate([[0.0], np.cumsum(np.cos(mid) * dsigma)])
    ty = np.concatenate([[0.0], np.cumsum(np.sin(mid) * dsigma)])
    return tx, ty, theta


def _every_pair_m(targets: SweepTargets, curvatures: np.ndarray, direction: int) -> float:
    first = targets._first_contact_full(arc_poses(curvatures, direction * targets.step_m), 0, targets.steps + 1)
    return math.inf if not math.isfinite(first) else max(int(first) - 1, 0) * targets.step_m


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_bounded_sweep_is_the_full_test(seed: int) -> None:
    rng = np.random.default_rng(seed)
    met = 0
    cases = 1500
    for case in range(cases):
        footprint = FOOTPRINTS[case % 3]
        scale = 10.0 if case % 3 == 1 else 1.0
        step_m, steps = 0.02 * scale, int(rng.integers(2, 80))
        count = int(rng.integers(1, 60))
        span_m = steps * step_m + 0.5 * scale
        points = rng.uniform(-span_m, span_m, (count, 2))
        radii = rng.uniform(0.0, 0.1 * scale, count)
        start = float(rng.choice([0.0, rng.uniform(-0.6, 0.6), 1e-9]))
        target = float(rng.choice([start, rng.uniform(-0.6, 0.6), 0.0, 1e-5]))
        speed = float(rng.choice([0.0, 0.5, 1.5, 3.0, math.inf]))
        profile = steering_profile(start, target, speed_mps=speed, rate_radps=6.0, steps=steps, step_m=step_m)
        curvatures = np.tan(profile) / (0.257 * scale)
        direction = int(rng.choice([1, -1]))
        if case % 2:
            # Points on the edges of the box at some pose (and a hair either side): where the bounds are tight.
            tx, ty, theta = _poses(curvatures, direction, step_m)
            for j in range(count):
                k, r = int(rng.integers(0, steps + 1)), radii[j]
                qx = float(rng.choice([footprint.x_min_m - r, footprint.x_max_m + r]))
                qy = float(rng.choice([1.0, -1.0])) * float(rng.uniform(0.0, footprint.half_width_m + r))
                qx += float(rng.choice([0.0, 1e-13, -1e-13, 1e-9, -1e-9]))
                c, s = math.cos(theta[k]), math.sin(theta[k])
                points[j] = (tx[k] + c * qx - s * qy, ty[k] + s * qx + c * qy)
        targets = SweepTargets.of(points, radii, steps=steps, footprint=footprint, step_m=step_m)
        if targets is None:
            continue
        expected = _every_pair_m(targets, curvatures, direction)
        assert targets.contact_distance_m(curvatures, direction) == expected, case
        met += math.isfinite(expected)
    # Both outcomes are well represented.
    assert 0.3 * cases < met < 0.95 * cases


def test_a_point_inside_the_body_now_blocks_only_motion_towards_it() -> None:
    footprint = Footprint.of(R2G)
    inside = np.array([[0.3, 0.0]])  # in the box now
    targets = SweepTargets.of(inside, np.array([0.055]), steps=50, footprint=footprint, step_m=0.02)
    assert targets is not None
    straight = np.zeros(50)
    assert targets.contact_distance_m(straight, 1) == 0.0
    assert targets.contact_distance_m(straight, -1) == math.inf


@pytest.mark.parametrize("seed", [0, 1])
def test_arc_poses_are_the_plain_ones_to_the_bit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for case in range(3000):
        n = int(rng.integers(0, 160))
        kind = case % 4
        if kind == 0:
            curvatures = rng.normal(0.0, 4.0, n)
        elif kind == 1:
            curvatures = np.full(n, float(rng.normal(0.0, 8.0)))
        elif kind == 2:
            curvatures = np.concatenate([rng.normal(0.0, 2.0, n // 3), np.full(n - n // 3, float(rng.normal()))])
        else:
            curvatures = np.tan(rng.uniform(-0.62, 0.62, n)) / 0.257
        dsigma = float(rng.choice([-1.0, 1.0])) * float(rng.choice([0.02, 0.2, rng.uniform(1e-4, 0.5)]))
        fast, plain = arc_poses(curvatures, dsigma), arc_poses_reference(curvatures, dsigma)
        for a, b in zip(fast, plain, strict=True):
            assert a.shape == b.shape and a.tobytes() == b.tobytes()


def test_the_steering_profile_is_its_formula_to_the_bit() -> None:
    rng = np.random.default_rng(3)
    for _ in range(3000):
        start, target = (float(v) for v in rng.choice([0.0, -0.0, 0.3, -0.3, rng.uniform(-0.6, 0.6)], 2))
        speed = float(rng.choice([0.0, 0.05, 1.0, math.inf, math.nan, rng.uniform(0.0, 3.0)]))
        steps, step_m = int(rng.integers(1, 120)), float(rng.choice([0.02, 0.2]))
        profile = steering_profile(start, target, speed_mps=speed, rate_radps=6.0, steps=steps, step_m=step_m)
        s = step_m * (np.arange(steps, dtype=np.float64) + 0.5)
        per_m = 6.0 / max(abs(speed), 0.1) if math.isfinite(speed) else math.inf
        change = target - start
        reach = np.minimum(per_m * s, abs(change)) if math.isfinite(per_m) else np.full(steps, abs(change))
        assert profile.tobytes() == (start + math.copysign(1.0, change) * reach).tobytes()


def _targets_plain(
    px: np.ndarray, py: np.ndarray, radii_m: np.ndarray, steps: int, fp: Footprint, step_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, float]:
    """``SweepTargets.of_xy``'s points, radii and floor worked out plainly, every step taken."""
    reach_m = math.hypot(max(abs(fp.x_min_m), abs(fp.x_max_m)), fp.half_width_m)
    dist_m = np.hypot(px, py)
    keep = (dist_m <= steps * step_m + reach_m + radii_m).nonzero()[0]
    px, py, r, dist_m = px[keep], py[keep], radii_m[keep], dist_m[keep]
    if len(keep) == 0:
        return px, py, r, dist_m, None, math.nan
    r_max = float(np.maximum.reduce(r))
    near = (dist_m <= reach_m + 1.5 * max(r_max, 0.01) + 1e-4).nonzero()[0]
    floor = None
    if len(near):
        nx, ny, nr = px[near], py[near], r[near]
        gap = np.maximum(np.maximum(fp.x_min_m - nx, nx - fp.x_max_m), np.abs(ny) - fp.half_width_m)
        close, within = gap <= nr, gap <= 0.01
        nr = np.where(close, np.minimum(nr, 0.01), nr)
        r[near] = np.where(within, gap + 1e-4, nr)
        r_max = float(np.maximum.reduce(r))
        if within.any():
            floor = np.zeros(len(px), dtype=bool)
            floor[near] = within
    return px, py, r, dist_m, floor, r_max


@pytest.mark.parametrize("seed", [0, 1])
def test_the_targets_are_the_plain_ones(seed: int) -> None:
    rng = np.random.default_rng(seed)
    floors = 0
    for case in range(2000):
        fp = FOOTPRINTS[case % 3]
        steps, step_m = int(rng.integers(1, 60)), 0.02
        count = int(rng.integers(1, 40))
        # Mostly beside the body (near, not within), some within the margin or the floor.
        points = rng.uniform(-1.2, 1.2, (count, 2)) * float(rng.choice([0.3, 1.0, 2.0]))
        radii = rng.uniform(0.0, 0.08, count)
        fast = SweepTargets.of_xy(points[:, 0], points[:, 1], radii.copy(), steps=steps, footprint=fp, step_m=step_m)
        plain = _targets_plain(points[:, 0], points[:, 1], radii.copy(), steps, fp, step_m)
        if fast is None:
            assert len(plain[0]) == 0
            continue
        for a, b in zip((fast.px, fast.py, fast.r, fast.dist_m), plain[:4], strict=True):
            assert a.tobytes() == b.tobytes()
        assert (fast.floor is None) == (plain[4] is None)
        if fast.floor is not None:
            floors += 1
            assert (fast.floor == plain[4]).all()
        assert fast.box_bounds == (fp.x_min_m - plain[5], fp.x_max_m + plain[5], fp.half_width_m + plain[5])
    assert floors > 0
