"""The degraded modes' node: whether cones are due where the car is, as the plain count says."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from avapp.safety.degraded import DegradedConfig, DegradedModesNode


def _node(cones_xy: np.ndarray, **config: float) -> DegradedModesNode:
    return DegradedModesNode(
        DegradedConfig(**config),  # type: ignore[arg-type]
        rig=None,
        camera_topics={},
        cone_map_xy=cones_xy,
        top_speed_mps=1.5,
        erpm_per_mps=1909.86,
    )


def _plain(node: DegradedModesNode, x_m: float, y_m: float) -> bool:
    near = np.hypot(node.cone_map_xy[:, 0] - x_m, node.cone_map_xy[:, 1] - y_m)
    return int(np.count_nonzero(near <= node.config.expect_cones_within_m)) >= node.config.expect_min_cones


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cones_expected_is_the_plain_count_along_a_walk(seed: int) -> None:
    rng = np.random.default_rng(seed)
    cones = rng.uniform(-6.0, 6.0, (int(rng.integers(1, 80)), 2))
    node = _node(cones, expect_min_cones=int(rng.integers(1, 4)))
    x, y = 0.0, 0.0
    answers = set()
    for _ in range(4000):
        # Small steps mostly (a tick's travel), now and then a jump; and now and then onto the radius's edge.
        if rng.random() < 0.02:
            x, y = (float(v) for v in rng.uniform(-7.0, 7.0, 2))
        elif rng.random() < 0.02:
            j = int(rng.integers(len(cones)))
            angle = float(rng.uniform(0.0, 2.0 * math.pi))
            r = node.config.expect_cones_within_m + float(rng.choice([0.0, 1e-12, -1e-12]))
            x, y = float(cones[j, 0]) + r * math.cos(angle), float(cones[j, 1]) + r * math.sin(angle)
        else:
            x += float(rng.normal(0.0, 0.01))
            y += float(rng.normal(0.0, 0.01))
        got = node._cones_expected(SimpleNamespace(x_m=x, y_m=y))
        assert got == _plain(node, x, y)
        answers.add(got)
    assert answers == {True, False}


def test_cones_expected_edge_cases() -> None:
    node = _node(np.array([[0.0, 0.0], [1.0, 0.0], [math.nan, 0.0]]), expect_min_cones=2)
    assert not node._cones_expected(None)
    assert not node._cones_expected(SimpleNamespace(x_m=math.nan, y_m=0.0))
    assert node._cones_expected(SimpleNamespace(x_m=0.5, y_m=0.0))
    assert not node._cones_expected(SimpleNamespace(x_m=9.0, y_m=0.0))
    assert not _node(np.zeros((0, 2)))._cones_expected(SimpleNamespace(x_m=0.0, y_m=0.0))
    # More cones asked for than the map has: never expected; none asked for: always.
    few = _node(np.array([[0.0, 0.0]]), expect_min_cones=3)
    assert not few._cones_expected(SimpleNamespace(x_m=0.0, y_m=0.0))
    assert not few._cones_expected(SimpleNamespace(x_m=0.001, y_m=0.0))
