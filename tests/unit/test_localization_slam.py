"""SLAM and map covariances in the cone EKF against hand-computed cases: a cone joining the map, tentative cones,
false detections, gating, retired cones, late captures; the known map's covariance in the gate."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from avapp.pipeline.cone_map import MapCone, load_map
from avapp.pipeline.estimation import OdometryEstimator
from avapp.pipeline.localization import (
    N_STATE,
    YAW,
    ConeEkf,
    ConeObservation,
    LocalizationConfig,
    LocalizationNode,
    SlamConfig,
    X,
    Y,
    initialise_landmark,
)
from avapp.pipeline.odometry import Pose2D
from avapp.profiles import PROFILES

R2G = PROFILES["r2g"]
TINY_S = 1e-6
VAR = 1e-4  # (1 cm)^2
SMALL = (VAR, 0.0, VAR)


def _slam(**slam: float) -> ConeEkf:
    config = LocalizationConfig(mode="slam", slam=replace(SlamConfig(), **slam))  # type: ignore[arg-type]
    return ConeEkf(R2G, config, (), start_xy_yaw=(0.0, 0.0, 0.0), slam=True)


def _see(ekf: ConeEkf, t_s: float, *cones: tuple[float, float]) -> None:
    ekf.add_cones(t_s, [ConeObservation(x, y, SMALL) for x, y in cones])
    ekf.advance(t_s, 0.0)


def test_a_landmark_from_one_observation_has_the_hand_computed_mean_and_covariance() -> None:
    yaw = 0.5
    state = np.zeros(N_STATE)
    state[X], state[Y], state[YAW] = 1.0, 2.0, yaw
    cov = np.diag([0.01, 0.02, 0.003, 0.1, 0.1, 0.1])
    cov[X, YAW] = cov[YAW, X] = 0.001
    obs = ConeObservation(2.0, 0.5, (0.0004, 0.0001, 0.0009))
    new_state, new_cov = initialise_landmark(state, cov, obs)
    c, s = math.cos(yaw), math.sin(yaw)
    # m = p + R(yaw) z
    assert new_state[N_STATE:] == pytest.approx([1.0 + c * 2.0 - s * 0.5, 2.0 + s * 2.0 + c * 0.5])
    # G_x = [[1, 0, -s zx - c zy], [0, 1, c zx - s zy]] on (x, y, yaw); G_z = R(yaw).
    g = np.array([[1.0, 0.0, -s * 2.0 - c * 0.5], [0.0, 1.0, c * 2.0 - s * 0.5]])
    rot = np.array([[c, -s], [s, c]])
    r_z = np.array([[0.0004, 0.0001], [0.0001, 0.0009]])
    p_pose = cov[:3, :3]
    assert new_cov[N_STATE:, N_STATE:] == pytest.approx(g @ p_pose @ g.T + rot @ r_z @ rot.T)
    assert new_cov[N_STATE:, :3] == pytest.approx(g @ p_pose)
    assert new_cov[N_STATE:, 3:N_STATE] == pytest.approx(np.zeros((2, 3)))  # velocities: uncorrelated here
    assert np.allclose(new_cov, new_cov.T) and np.all(np.linalg.eigvalsh(new_cov) > 0.0)


def test_seen_once_with_one_sighting_to_confirm_it_joins_the_state_as_computed() -> None:
    ekf = _slam(confirm_sightings=1)
    pose_cov = ekf.full_cov
    _see(ekf, TINY_S, (1.0, 0.5))
    assert list(ekf.landmark_ids) == [0]
    expected_state, expected_cov = initialise_landmark(
        np.array([0.0] * N_STATE), pose_cov, ConeObservation(1.0, 0.5, SMALL)
    )
    assert ekf.full_state[N_STATE:] == pytest.approx(expected_state[N_STATE:], abs=1e-9)
    assert ekf.full_cov[N_STATE:, N_STATE:] == pytest.approx(expected_cov[N_STATE:, N_STATE:], rel=1e-3)
    assert ekf.counters.landmarks_created == 1 and ekf.cone_map().cones[0].observations == 1


def test_a_cone_is_tentative_until_its_third_sighting() -> None:
    ekf = _slam()  # confirm_sightings = 3
    _see(ekf, 0.05, (1.0, 0.5))
    _see(ekf, 0.10, (1.005, 0.5))
    assert list(ekf.landmark_ids) == [] and ekf.tentative_count == 1
    _see(ekf, 0.15, (0.995, 0.5))
    assert list(ekf.landmark_ids) == [0] and ekf.tentative_count == 0
    # Initialised from the third observation, then each sighting matches it.
    assert ekf.full_state[N_STATE:] == pytest.approx([0.995, 0.5], abs=1e-3)
    var_before = ekf.full_cov[N_STATE, N_STATE]
    _see(ekf, 0.20, (1.0, 0.5))
    assert ekf.counters.last is not None and ekf.counters.last.matched == ((0, 0),)
    assert ekf.full_cov[N_STATE, N_STATE] < var_before
    assert ekf.cone_map().cones[0].observations == 4


def test_a_cone_farther_than_the_new_cone_range_is_not_mapped_until_it_comes_closer() -> None:
    ekf = _slam(confirm_sightings=1)  # new_cone_range_m = 2
    _see(ekf, 0.05, (2.5, 0.5))
    assert list(ekf.landmark_ids) == [] and ekf.tentative_count == 0  # not even tentative
    _see(ekf, 0.10, (1.9, 0.5))
    assert list(ekf.landmark_ids) == [0]
    _see(ekf, 0.15, (1.9, 0.5), (2.5, 0.5))  # mapped: seen far it still matches; the far new one is not mapped
    assert list(ekf.landmark_ids) == [0] and ekf.counters.last is not None
    assert ekf.counters.last.matched == ((0, 0),)


def test_a_false_detection_never_seen_again_is_dropped_and_counted() -> None:
    ekf = _slam()
    _see(ekf, 0.05, (1.0, 0.5), (1.6, -0.7))  # the second one is a ghost
    _see(ekf, 0.10, (1.0, 0.5))
    _see(ekf, 0.15, (1.0, 0.5))
    assert list(ekf.landmark_ids) == [0] and ekf.tentative_count == 1
    _see(ekf, 0.70, (1.0, 0.5))  # more than tentative_timeout_s = 0.5 s after the ghost
    assert ekf.tentative_count == 0 and ekf.counters.false_detections == 1
    assert len(ekf.cone_map()) == 1


def test_gating_an_unmatched_observation_near_a_mapped_cone_is_no_new_cone() -> None:
    ekf = _slam(confirm_sightings=1)
    _see(ekf, 0.05, (1.0, 0.0))
    # 10 cm off: far outside the 1 cm gate, inside min_separation_m (15 cm): rejected, not a new cone.
    _see(ekf, 0.10, (1.0, 0.10))
    assert list(ekf.landmark_ids) == [0]
    assert ekf.counters.last is not None and ekf.counters.last.rejected == 1
    # 30 cm off: a new cone.
    _see(ekf, 0.15, (1.0, 0.30))
    assert list(ekf.landmark_ids) == [0, 1]


def test_association_uses_the_landmarks_correlation_with_the_pose() -> None:
    """Two cones seen together move together with the pose: a shifted capture still gates, one at a time does not."""
    ekf = _slam(confirm_sightings=1)
    _see(ekf, 0.05, (1.0, 0.4), (1.0, -0.4))
    assert list(ekf.landmark_ids) == [0, 1]
    # Both seen 5 mm left of where they were: within the observations' own 1 cm noise, so both match
    # (the landmarks' covariance, from the same pose, is mostly shared with the pose's).
    _see(ekf, 0.10, (1.0, 0.405), (1.0, -0.395))
    assert ekf.counters.last is not None and len(ekf.counters.last.matched) == 2


def test_a_mapped_cone_unseen_where_it_should_be_is_retired() -> None:
    ekf = _slam(confirm_sightings=1, retire_after_misses=3)
    cones = [(1.0, 0.4), (1.0, -0.4), (1.4, 0.0)]
    _see(ekf, 0.05, *cones)
    assert list(ekf.landmark_ids) == [0, 1, 2]
    for k in range(3):  # the third cone knocked away: the other two still seen
        _see(ekf, 0.1 + 0.05 * k, *cones[:2])
    assert ekf.counters.retired == 1
    assert [c.id for c in ekf.cone_map().cones] == [0, 1]
    # Where it went it is a new cone.
    _see(ekf, 0.3, *cones[:2], (1.6, 0.5))
    assert [c.id for c in ekf.cone_map().cones] == [0, 1, 3]


def test_misses_do_not_count_while_perception_sees_nothing_it_knows() -> None:
    ekf = _slam(confirm_sightings=1, retire_after_misses=2)
    _see(ekf, 0.05, (1.0, 0.4), (1.0, -0.4))
    for k in range(5):  # only a ghost now and then: no capture matches two cones
        _see(ekf, 0.1 + 0.05 * k, (0.3, 0.9 + 0.3 * k))
    assert ekf.counters.retired == 0


def _drive(ekf: ConeEkf, cone_map: list[tuple[float, float]], *, delay_s: float) -> None:
    """0.8 m/s straight; cones within 2 m at 15 Hz, delivered ``delay_s`` late."""
    rng = np.random.default_rng(5)
    pending: list[tuple[float, float, list[ConeObservation]]] = []
    next_capture = 0.05
    for k in range(1, 151):
        now = round(k * 0.01, 6)
        x = 0.8 * now
        if k % 2 == 0:
            ekf.add_wheel_speed(now, 0.8 + 0.005 * rng.standard_normal())
        if now >= next_capture - 1e-9 and now < 1.3:
            next_capture += 1 / 15
            obs = [
                ConeObservation(mx - x + 0.005 * rng.standard_normal(), my + 0.005 * rng.standard_normal(), SMALL)
                for mx, my in cone_map
                if math.hypot(mx - x, my) < 2.0
            ]
            pending.append((now + delay_s, now, obs))
        for item in [p for p in pending if p[0] <= now + 1e-9]:
            ekf.add_cones(item[1], item[2])
            pending.remove(item)
        ekf.advance(now, 0.0)


def test_late_captures_build_the_map_they_build_on_time() -> None:
    cone_map = [(x, side) for x in np.arange(0.4, 3.2, 0.4) for side in (-0.3, 0.3)]
    on_time, late = _slam(), _slam()
    _drive(on_time, cone_map, delay_s=0.0)
    _drive(late, cone_map, delay_s=0.08)
    assert late.counters.replays > 10
    assert on_time.landmark_ids == late.landmark_ids and len(on_time.landmark_ids) == len(cone_map)
    assert np.allclose(late.full_state, on_time.full_state, atol=1e-9)
    assert np.allclose(late.full_cov, on_time.full_cov, atol=1e-12)
    # And the map is where the cones are, but for one shift of all of it: the car starts at 0.8 m/s
    # while the filter starts at rest, and the cones mapped first carry the lag of its position.
    built = on_time.cone_map().xy
    offsets = np.array(
        [min(((mx - bx, my - by) for mx, my in cone_map), key=lambda d: math.hypot(*d)) for bx, by in built]
    )
    assert np.max(np.hypot(*offsets.T)) < 0.03
    assert np.max(np.hypot(*(offsets - offsets.mean(axis=0)).T)) < 0.01  # observation noise: 5 mm


def test_a_known_map_cones_covariance_widens_the_gate() -> None:
    obs = [ConeObservation(1.0, 0.2, SMALL)]  # 20 cm from the mapped cone at (1, 0)
    exact = ConeEkf(R2G, LocalizationConfig(), [(1.0, 0.0)], start_xy_yaw=(0.0, 0.0, 0.0))
    exact.add_cones(TINY_S, obs)
    exact.advance(TINY_S, 0.0)
    # S_yy = P_yy + P_yawyaw (the cone is 1 m ahead) + R = 0.0025 + 0.0009 + 0.0001: d2 = 11.4 > 9.21.
    assert exact.counters.rejected == 1
    loose = ConeEkf(
        R2G, LocalizationConfig(), [(1.0, 0.0)], cone_map_cov=[np.eye(2) * 0.01], start_xy_yaw=(0.0, 0.0, 0.0)
    )
    loose.add_cones(TINY_S, obs)
    loose.advance(TINY_S, 0.0)
    assert loose.counters.matched == 1  # the map's 0.01 m^2 in S: d2 = 0.04 / 0.0135 = 3.0
    # The car moves right (the cone looked 20 cm left) by the gain of y: P_yy / S_yy.
    config = LocalizationConfig()
    var_p, var_yaw, var_m = config.initial_position_std_m**2, config.initial_yaw_std_rad**2, 0.01
    assert loose.state[Y] == pytest.approx(-0.2 * var_p / (var_p + var_yaw + VAR + var_m), rel=1e-3)


def test_the_node_writes_the_slam_map_when_the_run_ends(tmp_path: Path) -> None:
    ekf = _slam(confirm_sightings=1)
    _see(ekf, 0.05, (1.0, 0.4), (1.0, -0.4))
    node = LocalizationNode(ekf, OdometryEstimator(R2G, Pose2D(0.0, 0.0, 0.0)), map_out=tmp_path / "cone_map.csv")
    message = node.map_message(0.5)
    assert message.source == "slam" and [c.id for c in message.cones] == [0, 1]
    node.close()
    written = load_map(tmp_path / "cone_map.csv")
    assert written == ekf.cone_map() and np.allclose(written.xy, [(1.0, 0.4), (1.0, -0.4)], atol=1e-3)
    assert "2 cones confirmed" in (tmp_path / "cone_map.csv").read_text()


def test_a_known_map_is_published_as_loaded() -> None:
    ekf = ConeEkf(
        R2G, LocalizationConfig(), [(1.0, 0.0)], cone_map_cov=[np.eye(2) * 4e-6], start_xy_yaw=(0.0, 0.0, 0.0)
    )
    node = LocalizationNode(ekf, OdometryEstimator(R2G, Pose2D(0.0, 0.0, 0.0)), map_source="file:m.csv")
    message = node.map_message(1.0)
    assert message.source == "file:m.csv" and message.cones == (MapCone(0, 1.0, 0.0, 4e-6, 0.0, 4e-6),)


def test_an_observation_between_the_gate_and_the_new_cone_distance_is_left_out() -> None:
    ekf = _slam(confirm_sightings=1)
    _see(ekf, 0.05, (1.0, 0.0))
    noisy = (0.0025, 0.0, 0.0025)  # 5 cm: a far cone
    # 20 cm off: d2 = 0.04 / (0.0025 + the cone's 1e-4 and the pose's) = 15 > 9.21 (no match) but < 25.
    ekf.add_cones(0.10, [ConeObservation(1.0, 0.20, noisy)])
    ekf.advance(0.10, 0.0)
    assert list(ekf.landmark_ids) == [0] and ekf.tentative_count == 0
    assert ekf.counters.last is not None and ekf.counters.last.rejected == 1
    # 30 cm off: d2 = 35 > 25, clearly another cone.
    ekf.add_cones(0.15, [ConeObservation(1.0, 0.30, noisy)])
    ekf.advance(0.15, 0.0)
    assert list(ekf.landmark_ids) == [0, 1]


def test_a_far_observation_in_the_wide_gate_but_farther_than_two_cones_stand_is_no_match() -> None:
    ekf = _slam(confirm_sightings=1, new_cone_range_m=3.0)
    _see(ekf, 0.05, (2.5, 0.0), (1.0, 0.4))
    before = ekf.state.copy()
    far = (0.01, 0.0, 0.01)  # 10 cm: the gate passes 25 cm (d2 = 0.0625 / 0.0101 = 6.2 < 9.21)
    ekf.add_cones(0.10, [ConeObservation(2.5, 0.25, far)])
    ekf.advance(0.10, 0.0)
    assert ekf.counters.last is not None and ekf.counters.last.matched == ()
    assert abs(ekf.state[Y] - before[Y]) < 1e-6  # the car is not pulled towards the neighbour
