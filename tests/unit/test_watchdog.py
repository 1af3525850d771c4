"""The collision watchdog's parts: stopping distance, swept footprint, cone memory, verdict, map file."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from avapp.errors import ConfigError
from avapp.profiles import R2G
from avapp.safety.obstacle_map import load_obstacle_map, wall_outline
from avapp.safety.watchdog import (
    COLLISION_BRAKE,
    COLLISION_LIMITED,
    COLLISION_STEER,
    LATERAL_ACCEL_LIMITED,
    POSE_UNKNOWN,
    CollisionWatchdog,
    ConeMemory,
    Footprint,
    WatchdogConfig,
    allowed_speed_mps,
    contact_distance_m,
    outline_samples,
    requested,
    steering_profile,
    stopping_distance_m,
)

BOX = Footprint(-0.1, 0.3, 0.1)  # rear axle frame: 0.1 m behind it to 0.3 m ahead, 0.2 m wide


def _contact(points: list[tuple[float, float]], *, k: float = 0.0, direction: int = 1, r: float = 0.0) -> float:
    xy = np.array(points, dtype=np.float64).reshape(-1, 2)
    return contact_distance_m(
        xy, np.full(len(xy), r), curvatures_1pm=np.full(100, k), direction=direction, footprint=BOX, step_m=0.01
    )


def test_the_allowed_speed_stops_exactly_in_the_free_distance() -> None:
    for free_m in (0.2, 0.5, 1.0, 3.0):
        v = allowed_speed_mps(free_m, 4.0, 0.05, 0.05)
        assert stopping_distance_m(v, 4.0, 0.05, 0.05) == pytest.approx(free_m)
    assert allowed_speed_mps(0.04, 4.0, 0.05, 0.05) == 0.0  # within the margin: standstill only
    assert allowed_speed_mps(math.inf, 4.0, 0.05, 0.05) == math.inf


def test_a_point_straight_ahead_is_met_where_the_front_reaches_it() -> None:
    # The front is 0.3 m ahead of the rear axle: a point 1.0 m ahead is met after 0.7 m.
    assert _contact([(1.0, 0.0)]) == pytest.approx(0.69, abs=0.011)
    assert _contact([(1.0, 0.0)], r=0.1) == pytest.approx(0.59, abs=0.011)
    # Beside the path, or behind going forward: never met within the arc.
    assert _contact([(0.8, 0.15)]) == math.inf
    assert _contact([(-0.5, 0.0)]) == math.inf
    # Reversing meets the point behind; the rear is 0.1 m behind the axle.
    assert _contact([(-0.5, 0.0)], direction=-1) == pytest.approx(0.39, abs=0.011)


def test_a_turn_sweeps_into_a_point_beside_the_straight_path() -> None:
    point = [(0.6, 0.3)]
    assert _contact(point) == math.inf
    assert _contact(point, k=1.5) < 0.7  # left turn towards it
    assert _contact(point, k=-1.5) == math.inf  # right turn away from it


def test_what_is_already_within_the_margin_never_pins_the_car() -> None:
    # 2 cm beside the body with a 5 cm margin: driving on, or away, is allowed; closing in stops halfway.
    beside = [(0.1, 0.12)]
    assert _contact(beside, r=0.05) == math.inf
    assert _contact(beside, r=0.05, k=-2.0) == math.inf  # turning away
    assert _contact(beside, r=0.05, k=2.0) < 0.2  # turning into it
    # Touching the body: left out, the car may move off it.
    assert _contact([(0.1, 0.1)], r=0.05, k=-2.0) == math.inf


def test_the_steering_slews_from_where_it_is() -> None:
    profile = steering_profile(0.0, 0.5, speed_mps=1.0, rate_radps=2.0, steps=50, step_m=0.01)
    assert profile[0] == pytest.approx(0.01)  # 2 rad/s at 1 m/s: 2 rad per m, half a step in
    assert profile[-1] == pytest.approx(0.5)
    assert np.all(np.diff(profile) >= 0)


def test_outline_samples_cover_every_edge_within_the_spacing() -> None:
    outline = wall_outline(0.0, 0.0, 2.0, 0.0, 0.1)
    samples = outline_samples(outline, 0.04)
    # Every point of the outline's edges is within half a spacing of a sample.
    edge = np.column_stack([np.linspace(-0.0, 2.0, 401), np.full(401, 0.05)])
    d = np.min(np.hypot(edge[:, None, 0] - samples[None, :, 0], edge[:, None, 1] - samples[None, :, 1]), axis=1)
    assert d.max() <= 0.02 + 1e-9


def test_the_cone_memory_fuses_sightings_and_forgets() -> None:
    memory = ConeMemory(memory_s=1.0)
    memory.add(np.array([[1.0, 0.0]]), np.array([0.02**2]), now_s=0.0)
    assert len(memory.points(0.0)[0]) == 0  # one sighting is not yet a cone
    memory.add(np.array([[1.02, 0.0], [3.0, 3.0]]), np.array([0.02**2, 0.02**2]), now_s=0.1)
    xy, sigma = memory.points(0.1)
    assert len(xy) == 1
    assert xy[0] == pytest.approx([1.01, 0.0])  # the same cone, averaged
    assert sigma[0] == pytest.approx(0.02 / math.sqrt(2))
    memory.add(np.array([[3.0, 3.01]]), np.array([0.02**2]), now_s=0.5)
    assert len(memory.points(1.05)[0]) == 2
    kept, _ = memory.points(1.2)  # the first cone, last seen at 0.1 s, is forgotten a second later
    assert len(kept) == 1 and kept[0] == pytest.approx([3.0, 3.005])
    # A sighting that no other confirms goes within half a second.
    lone = ConeMemory(memory_s=3.0)
    lone.add(np.array([[5.0, 5.0]]), np.array([0.02**2]), now_s=0.0)
    lone.add(np.array([[5.3, 5.0]]), np.array([0.02**2]), now_s=0.6)  # too far off to be the same cone
    lone.add(np.array([[5.0, 5.0]]), np.array([0.02**2]), now_s=0.7)
    assert len(lone.points(0.7)[0]) == 0


def _watchdog(**overrides: object) -> CollisionWatchdog:
    config = WatchdogConfig(**overrides)  # type: ignore[arg-type]
    # One cone 1.5 m ahead of the car's centre on the x axis; the car at the origin heading +x.
    return CollisionWatchdog(config, R2G, top_speed_mps=2.0, cone_map_xy=[(1.5, 0.0)])


POSE = (0.0, 0.0, 0.0)


def test_far_from_everything_the_command_passes() -> None:
    wd = _watchdog()
    verdict = wd.judge(0.0, 0.2, 0.0, 0.5, 0.0, POSE, 0.0)
    assert verdict.reasons == () and not verdict.brake
    assert verdict.contact_distance_m == pytest.approx(1.5 - R2G.body_length_m / 2 - 0.055, abs=0.03)


def test_at_speed_inside_the_stop_zone_it_brakes_and_steers_clear() -> None:
    wd = _watchdog()
    verdict = wd.judge(0.0, 0.3, 0.0, 3.0, 0.0, POSE, 0.0)
    assert verdict.brake and COLLISION_BRAKE in verdict.reasons
    # Braking, it steers on the path nearest to the command that the brake keeps clear.
    assert COLLISION_STEER in verdict.reasons and verdict.steer_override_rad != 0.0
    assert verdict.warn


def test_approaching_it_caps_the_duty_to_the_allowed_speed() -> None:
    wd = _watchdog()
    verdict = wd.judge(0.0, 0.8, 0.0, 0.5, 0.0, (1.0, 0.0, 0.0), 0.0)
    assert COLLISION_LIMITED in verdict.reasons
    assert 0.0 < verdict.duty_limit < 0.8
    assert verdict.allowed_speed_mps < 2.0


def test_stopped_at_the_cone_it_holds_forward_but_lets_the_car_reverse_or_steer_away() -> None:
    # The car's front 3 cm from the cone (within the margin).
    x = 1.5 - R2G.body_length_m / 2 - 0.025 - 0.03
    wd = _watchdog()
    pose = (x, 0.0, 0.0)
    forward = wd.judge(0.0, 0.2, 0.0, 0.0, 0.0, pose, 0.0)
    assert forward.duty_limit == pytest.approx(0.0, abs=1e-9) and not forward.brake
    reverse = wd.judge(0.0, -0.1, 0.0, 0.0, 0.0, pose, 0.0)
    assert reverse.direction == -1 and reverse.reasons == ()
    away = wd.judge(R2G.max_steer_rad, 0.2, 0.0, 0.0, 0.0, (x - 0.3, 0.0, 0.0), 0.0)
    assert away.duty_limit > 0.0


def test_at_speed_the_steering_is_capped_by_the_lateral_acceleration() -> None:
    wd = _watchdog()
    verdict = wd.judge(R2G.max_steer_rad, 0.2, 0.0, 2.0, 0.0, (10.0, 10.0, 0.0), 0.0)
    assert LATERAL_ACCEL_LIMITED in verdict.reasons
    kappa = math.tan(verdict.steer_limit_rad) / R2G.wheelbase_m
    assert 2.0**2 * kappa == pytest.approx(WatchdogConfig().max_lateral_accel_mps2)


def test_without_a_pose_it_allows_no_motion() -> None:
    wd = _watchdog()
    verdict = wd.judge(0.0, 0.2, 0.0, 0.0, 0.0, None, 0.0)
    assert POSE_UNKNOWN in verdict.reasons and verdict.duty_limit == 0.0
    moving = wd.judge(0.0, 0.2, 0.0, 1.0, 0.0, None, 0.0)
    assert moving.brake


def test_a_speed_that_is_not_finite_brakes() -> None:
    verdict = _watchdog().judge(0.0, 0.2, 0.0, math.nan, 0.0, POSE, 0.0)
    assert verdict.brake


def test_a_non_finite_or_missing_command_is_judged_as_a_hold() -> None:
    assert requested(None, None, arming=False) == (0.0, 0.0, 1.0)
    from avapp.messages import ControlCommand

    nan = ControlCommand(0.0, math.nan, 0.2, 0.0, 0.0, 0.0, False, False, "sliding")
    assert requested(None, nan, arming=False) == (0.0, 0.0, 1.0)


def test_the_map_file_reads_cones_boxes_and_walls(tmp_path: Path) -> None:
    path = tmp_path / "room.toml"
    path.write_text(
        "[[cones]]\nx_m = 1.0\ny_m = 2.0\n"
        "[[obstacles]]\ncenter_x_m = 2.0\ncenter_y_m = 0.0\nlength_m = 0.4\nwidth_m = 0.2\nyaw_deg = 90\n"
        "[[walls]]\nx1_m = 0.0\ny1_m = 0.0\nx2_m = 4.0\ny2_m = 0.0\nthickness_m = 0.1\n"
    )
    room = load_obstacle_map(str(path))
    assert room.cones_xy == ((1.0, 2.0),)
    assert len(room.outlines) == 2
    box = room.outlines[0]
    assert np.ptp(box[:, 0]) == pytest.approx(0.2) and np.ptp(box[:, 1]) == pytest.approx(0.4)


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("[[cones]]\nx_m = 1.0\n", "cones[0]: missing key 'y_m'"),
        ("[[cones]]\nx_m = 1.0\ny_m = 1.0\nz_m = 0\n", "cones[0]: unknown key 'z_m'"),
        ("[[walls]]\nx1_m = nan\ny1_m = 0\nx2_m = 1\ny2_m = 0\nthickness_m = 0.1\n", "walls[0].x1_m"),
        ("[[doors]]\n", "unknown table 'doors'"),
    ],
)
def test_a_bad_map_file_is_one_line_naming_the_key(tmp_path: Path, text: str, says: str) -> None:
    path = tmp_path / "room.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=says.replace("[", r"\[").replace("]", r"\]")) as info:
        load_obstacle_map(str(path))
    assert "\n" not in str(info.value)


class _PlainConeMemory(ConeMemory):
    """``ConeMemory`` with its update written plainly: each match written back as it is made."""

    def add(self, xy: np.ndarray, var_m2: np.ndarray, now_s: float) -> None:
        self._points = None
        self.version += 1
        keep = now_s - self._seen_s <= self.memory_s
        keep &= (self._count >= self.confirm_after) | (now_s - self._seen_s <= 0.5)
        if not keep.all():
            self._xy, self._var, self._seen_s, self._count = (
                self._xy[keep],
                self._var[keep],
                self._seen_s[keep],
                self._count[keep],
            )
        new = np.ones(len(xy), dtype=bool)
        if len(self._xy) and len(xy):
            d = np.hypot(self._xy[:, None, 0] - xy[None, :, 0], self._xy[:, None, 1] - xy[None, :, 1])
            gate = self.gate_sigmas * np.sqrt(self._var[:, None] + var_m2[None, :])
            rows, cols = np.nonzero(d <= gate)
            gated: dict[int, list[tuple[int, float]]] = {}
            for i, j, dij in zip(rows.tolist(), cols.tolist(), d[rows, cols].tolist(), strict=True):
                gated.setdefault(j, []).append((i, dij))
            taken: set[int] = set()
            for j in sorted(gated):
                best, best_d = -1, math.inf
                for i, dij in gated[j]:
                    if dij < best_d and i not in taken:
                        best, best_d = i, dij
                if best < 0:
                    continue
                i = best
                w_old, w_new = 1.0 / float(self._var[i]), 1.0 / float(var_m2[j])
                (x_old, y_old), (x_new, y_new) = self._xy[i].tolist(), xy[j].tolist()
                self._xy[i] = (
                    (w_old * x_old + w_new * x_new) / (w_old + w_new),
                    (w_old * y_old + w_new * y_new) / (w_old + w_new),
                )
                self._var[i] = 1.0 / (w_old + w_new)
                self._seen_s[i] = now_s
                self._count[i] += 1
                taken.add(i)
                new[j] = False
        self._xy = np.vstack([self._xy, xy[new]])
        self._var = np.concatenate([self._var, var_m2[new]])
        self._seen_s = np.concatenate([self._seen_s, np.full(int(new.sum()), now_s)])
        self._count = np.concatenate([self._count, np.ones(int(new.sum()), dtype=np.int64)])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cone_memory_is_its_plain_update_to_the_bit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cones = rng.uniform(-3.0, 3.0, (40, 2))
    fast, plain = ConeMemory(memory_s=1.0), _PlainConeMemory(memory_s=1.0)
    for tick in range(400):
        now_s = tick / 15.0
        seen = cones[rng.random(len(cones)) < 0.3]
        # Noisy sightings, now and then two of one cone, and now and then nothing.
        xy = np.concatenate([seen + rng.normal(0.0, 0.02, seen.shape), seen[:2] + 0.01]) if tick % 7 else seen[:0]
        var = rng.uniform(1e-5, 1e-3, len(xy))
        fast.add(xy.copy(), var.copy(), now_s)
        plain.add(xy.copy(), var.copy(), now_s)
        for name in ("_xy", "_var", "_seen_s", "_count"):
            a, b = getattr(fast, name), getattr(plain, name)
            assert a.shape == b.shape and a.tobytes() == b.tobytes()
