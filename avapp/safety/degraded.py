"""Degraded modes: the car goes on, slower, when one of its sensors fails, where that is safe.

The study asks that "the vehicle can still work if one of its elements
fail". Two failures have a mode of their own (docs/hazards.md, H10):

- **A camera lost** (``camera_lost``): a camera's frames stop coming (the
  device is gone, its reads fail) or stay byte-identical for
  ``camera_frozen_s`` while the car moves (a frozen driver; a real sensor's
  noise makes every frame differ). The floor only that camera saw (worked
  out from the rig: the points of the floor the lost eye sees and no
  healthy one does, out to ``blind_range_m``) is treated as occupied: its
  near edge, bearing by bearing, goes to the collision watchdog, which
  pins it to the floor where the car was when the camera was lost (an
  obstacle there does not move with the car), so the car never drives into
  floor it could not see. The speed is capped at
  ``camera_lost_speed_factor`` x the course's top speed. The front camera
  lost blinds the sector ahead: the car stops short of it and may turn or
  reverse away; the rear one lost forbids reversing into where it was; a
  side one lost forbids turning into that side's floor.
- **The cones lost** (``cones_lost``): perception reports no cone for
  ``cones_lost_after_s`` while the course's map has at least
  ``expect_min_cones`` within ``expect_cones_within_m`` (where any working
  perception sees some), or its topic goes stale. The pose is then
  odometry's alone: the speed is capped at ``cones_lost_speed_mps`` for
  ``cones_lost_distance_m`` (odometry drifts about 2 % of the distance
  driven, so 2 m keep it within 4 cm), then the car stops
  (``cones_lost_stop``) until the cones come back.

The node publishes ``degraded`` (10 Hz, and on every change); the watchdog
takes the speed cap and the blind points from it. It is an add-on
(``[degraded] enabled``, ``avapp.addons``).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from avapp.configload import Settings, setting
from avapp.messages import AppEvent
from avapp.pipeline.odometry import speed_from_erpm
from avapp.runtime import Inputs, Node, Outputs, Rate
from avapp.topics import CONES, EVENTS, MOTOR_TELEMETRY, VEHICLE_STATE, TopicSpec

if TYPE_CHECKING:
    from avapp.camera import Rig
    from avapp.drivers.nodes import Devices
    from avapp.pipeline.nodes import BuildContext

FloatArray = npt.NDArray[np.float64]

NOMINAL = "nominal"
CAMERA_LOST = "camera_lost"
CONES_LOST = "cones_lost"
CONES_LOST_STOP = "cones_lost_stop"


@dataclass(frozen=True, kw_only=True)
class DegradedConfig(Settings):
    enabled: bool = setting(True, help="degraded modes: a lost camera or lost cones cap the speed instead of stopping")
    camera_deadline_s: float = setting(
        0.5, unit="s", above=0.0, help="a camera with no frame for this long is lost (5 frames at 10 Hz)"
    )
    camera_frozen_s: float = setting(
        1.0, unit="s", above=0.0, help="a camera whose frames stay byte-identical this long while the car moves is lost"
    )
    camera_lost_speed_factor: float = setting(
        0.5, unit="1", above=0.0, max=1.0, help="the speed cap with a camera lost, as a share of the course's top speed"
    )
    blind_range_m: float = setting(
        2.0, unit="m", above=0.0, help="how far out the floor only a lost camera saw counts as occupied"
    )
    blind_bearing_step_deg: float = setting(3.0, unit="deg", above=0.0, max=30.0, help="bearing step of the blind edge")
    cones_lost_after_s: float = setting(
        0.5, unit="s", above=0.0, help="no cone reported this long, where the map has some near: the cones are lost"
    )
    expect_cones_within_m: float = setting(
        1.5, unit="m", above=0.0, help="mapped cones this near are ones a working perception reports"
    )
    expect_min_cones: int = setting(2, unit="1", min=1, help="this many mapped cones near: some must be reported")
    cones_lost_speed_mps: float = setting(0.5, unit="m/s", above=0.0, help="the speed cap on odometry alone")
    cones_lost_distance_m: float = setting(
        2.0, unit="m", above=0.0, help="distance driven on odometry alone before the car stops"
    )
    rate_hz: float = setting(100.0, unit="Hz", above=0.0, max=1000.0, help="how often the node judges")


@dataclass(frozen=True)
class DegradedMode:
    """What is degraded now; ``blind_*``: the near edge of the floor no healthy camera sees, in base_link."""

    stamp_s: float
    mode: str  # NOMINAL, CAMERA_LOST, CONES_LOST, CONES_LOST_STOP (the cones' mode wins)
    lost_cameras: tuple[str, ...]
    speed_cap_mps: float  # inf when nominal
    distance_on_odometry_m: float
    blind_x_m: tuple[float, ...] = ()
    blind_y_m: tuple[float, ...] = ()
    frame_id: str = "base_link"


DEGRADED = TopicSpec(
    "degraded",
    DegradedMode,
    10.0,
    "degraded_modes",
    "the degraded mode: lost cameras, the speed cap, the blind floor's edge",
)


def blind_edge(rig: Rig, lost: frozenset[str], *, range_m: float, bearing_step_deg: float) -> FloatArray:
    """The near edge (N, 2) in base_link of the floor only the ``lost`` cameras see.

    Floor points on a polar grid (every ``bearing_step_deg``, every 2 cm out
    to ``range_m``) are projected into the left eye of every pair; a point
    the lost eyes see and no healthy one does is blind. Floor no camera sees
    even when all work (right round the body) is not: the cone memory keeps
    what was seen there before. For each bearing with blind points the
    nearest is the edge.
    """
    bearings = np.radians(np.arange(-180.0, 180.0, bearing_step_deg))
    ranges = np.arange(0.02, range_m + 1e-9, 0.02)
    b, r = np.meshgrid(bearings, ranges, indexing="ij")
    points = np.column_stack([(r * np.cos(b)).ravel(), (r * np.sin(b)).ravel(), np.zeros(b.size)])
    seen_lost = np.zeros(len(points), dtype=bool)
    seen_healthy = np.zeros(len(points), dtype=bool)
    for pair in rig.pairs:
        visible = pair.eyes[0].project(points).visible
        if pair.name in lost:
            seen_lost |= visible
        else:
            seen_healthy |= visible
    blind = (seen_lost & ~seen_healthy).reshape(b.shape)
    edge: list[tuple[float, float]] = []
    for i in range(len(bearings)):
        hits = np.flatnonzero(blind[i])
        if len(hits):
            j = hits[0]
            edge.append((float(r[i, j] * math.cos(bearings[i])), float(r[i, j] * math.sin(bearings[i]))))
    return np.array(edge, dtype=np.float64).reshape(-1, 2)


class CameraHealth:
    """Whether each camera works: fresh frames that change while the car moves."""

    def __init__(self, names: tuple[str, ...], *, deadline_s: float, frozen_s: float) -> None:
        self.names = names
        self.deadline_s = deadline_s
        self.frozen_s = frozen_s
        self._last_s: dict[str, float] = {}  # the last frame's stamp (from the first look: the start)
        self._last_crc: dict[str, int] = {}
        self._last_sequence: dict[str, int] = {}
        self._same_moving_s = dict.fromkeys(names, 0.0)

    def frame(self, name: str, sequence: int, data: bytes, stamp_s: float, moving: bool) -> None:
        if self._last_sequence.get(name) == sequence:
            return  # the same message again
        self._last_sequence[name] = sequence
        crc = zlib.crc32(data)
        if crc != self._last_crc.get(name):
            self._same_moving_s[name] = 0.0
        elif moving:
            self._same_moving_s[name] += max(stamp_s - self._last_s.get(name, stamp_s), 0.0)
        self._last_crc[name] = crc
        self._last_s[name] = stamp_s

    def lost(self, now_s: float) -> frozenset[str]:
        for name in self.names:
            self._last_s.setdefault(name, now_s)  # a camera is given its deadline from the start
        return frozenset(
            name
            for name in self.names
            if now_s - self._last_s[name] > self.deadline_s or self._same_moving_s[name] >= self.frozen_s
        )


# Taken off the distance the cones' answer holds for: far beyond the rounding of the distances (m).
_EXPECTED_SLACK_MARGIN_M = 1e-9


class DegradedModesNode(Node):
    """Judges the cameras and the cones every tick; publishes ``degraded`` at 10 Hz and on each change."""

    name = "degraded_modes"
    outputs = (DEGRADED, EVENTS)
    declares = (DEGRADED,)

    def __init__(
        self,
        config: DegradedConfig,
        *,
        rig: Rig | None,
        camera_topics: dict[str, TopicSpec[Any]],
        cone_map_xy: npt.ArrayLike,
        top_speed_mps: float,
        erpm_per_mps: float,
    ) -> None:
        self.config = config
        self.rig = rig
        self.camera_topics = camera_topics
        self.cone_map_xy = np.asarray(cone_map_xy, dtype=np.float64).reshape(-1, 2)
        self.top_speed_mps = top_speed_mps
        self.erpm_per_mps = erpm_per_mps
        self.inputs = (CONES, VEHICLE_STATE, MOTOR_TELEMETRY, *camera_topics.values())
        self.trigger = Rate(config.rate_hz)
        self.health = CameraHealth(
            tuple(camera_topics), deadline_s=config.camera_deadline_s, frozen_s=config.camera_frozen_s
        )
        self._edges: dict[frozenset[str], FloatArray] = {}
        self._last_cones_s: float | None = None  # the last report with a cone in it (or none due)
        self._odometry_m = 0.0
        self._last_s: float | None = None
        self._last_published_s = -math.inf
        self._last_key: tuple[str, tuple[str, ...]] | None = None
        # ``_cones_expected`` as last worked out: the map, where, the answer, how far it holds (m).
        self._expected_at: tuple[FloatArray, float, float, bool, float] | None = None

    def edge(self, lost: frozenset[str]) -> FloatArray:
        if self.rig is None or not lost:
            return np.zeros((0, 2))
        if lost not in self._edges:
            self._edges[lost] = blind_edge(
                self.rig, lost, range_m=self.config.blind_range_m, bearing_step_deg=self.config.blind_bearing_step_deg
            )
        return self._edges[lost]

    def _cones_expected(self, state: Any) -> bool:
        if state is None or not len(self.cone_map_xy):
            return False
        x_m, y_m = state.x_m, state.y_m
        if not (math.isfinite(x_m) and math.isfinite(y_m)):
            return False
        # The answer holds while the car stays within the last answer's slack of where it was worked out.
        last = self._expected_at
        if last is not None and last[0] is self.cone_map_xy and math.hypot(x_m - last[1], y_m - last[2]) < last[4]:
            return last[3]
        return self._cones_expected_at(x_m, y_m)

    def _cones_expected_at(self, x_m: float, y_m: float) -> bool:
        """Whether at least ``expect_min_cones`` of the map's cones lie within ``expect_cones_within_m``.

        Also keeps how far the car may move before the answer can change: the k-th nearest cone's
        distance (k the count asked for) moves by at most the car's displacement, so the answer
        stands while that displacement is under the k-th distance's gap to the radius (less a
        margin far beyond the rounding of either).
        """
        cfg = self.config
        near = np.hypot(self.cone_map_xy[:, 0] - x_m, self.cone_map_xy[:, 1] - y_m)
        expected = int(np.count_nonzero(near <= cfg.expect_cones_within_m)) >= cfg.expect_min_cones
        k = cfg.expect_min_cones
        if k <= 0:
            slack_m = math.inf  # always expected
        elif k > len(near):
            slack_m = math.inf  # never expected
        else:
            kth_m = float(np.partition(np.where(np.isnan(near), math.inf, near), k - 1)[k - 1])
            gap_m = cfg.expect_cones_within_m - kth_m if expected else kth_m - cfg.expect_cones_within_m
            slack_m = gap_m - _EXPECTED_SLACK_MARGIN_M if math.isfinite(gap_m) else 0.0
        self._expected_at = (self.cone_map_xy, x_m, y_m, expected, slack_m)
        return expected

    def step(self, inputs: Inputs, now_s: float) -> Outputs:
        cfg = self.config
        dt_s = 0.0 if self._last_s is None else max(now_s - self._last_s, 0.0)
        self._last_s = now_s
        telemetry = inputs.fresh(MOTOR_TELEMETRY)
        speed_mps = abs(speed_from_erpm(telemetry.erpm, self.erpm_per_mps)) if telemetry is not None else math.nan
        moving = math.isfinite(speed_mps) and speed_mps > 0.1
        for name, topic in self.camera_topics.items():
            frame = inputs.latest(topic)
            if frame is not None:
                self.health.frame(name, frame.sequence, frame.data, frame.stamp_s, moving)
        lost = self.health.lost(now_s) if self.camera_topics else frozenset()
        state = inputs.latest(VEHICLE_STATE)
        if self._last_cones_s is None:
            self._last_cones_s = now_s  # counted from the start: nothing seen yet is not a loss yet
        fresh = inputs.fresh(CONES)
        expected = self._cones_expected(state)
        if fresh is not None and (fresh.cones or not expected):
            self._last_cones_s = now_s
        # A stale topic (the perception hung) or no cone where the map has some.
        cones_lost = expected and now_s - self._last_cones_s > cfg.cones_lost_after_s
        if cones_lost:
            if math.isfinite(speed_mps):
                self._odometry_m += speed_mps * dt_s
        else:
            self._odometry_m = 0.0
        cap = math.inf
        mode = NOMINAL
        if lost:
            mode, cap = CAMERA_LOST, cfg.camera_lost_speed_factor * self.top_speed_mps
        if cones_lost:
            stop = self._odometry_m >= cfg.cones_lost_distance_m
            mode = CONES_LOST_STOP if stop else CONES_LOST
            cap = 0.0 if stop else min(cap, cfg.cones_lost_speed_mps)
        key = (mode, tuple(sorted(lost)))
        out: dict[TopicSpec[Any], Any] = {}
        if key != self._last_key or now_s - self._last_published_s >= DEGRADED.period_s - 1e-9:
            edge = self.edge(lost)
            out[DEGRADED] = DegradedMode(
                now_s,
                mode,
                key[1],
                cap,
                self._odometry_m,
                tuple(edge[:, 0].tolist()),
                tuple(edge[:, 1].tolist()),
            )
            self._last_published_s = now_s
        if key != self._last_key:
            self._last_key = key
            detail = mode + (f": {', '.join(key[1])} lost" if key[1] else "")
            if math.isfinite(cap):
                detail += f", speed capped at {cap:.2f} m/s"
            out[EVENTS] = AppEvent(now_s, "degraded", self.name, detail)
        return out


def degraded_nodes(ctx: BuildContext, devices: Devices) -> list[Node]:
    """The add-on's factory: the node on the run's cameras and the course's map when ``[degraded] enabled``."""
    config: DegradedConfig = ctx.config.degraded
    if not config.enabled:
        return []
    from avapp.camera import load_rig
    from avapp.drivers.nodes import camera_topic

    rig = load_rig(ctx.vehicle.name) if devices.cameras else None
    topics = {name: camera_topic(name, ctx.config.drivers.camera_rate_hz) for name in devices.cameras}
    return [
        DegradedModesNode(
            config,
            rig=rig,
            camera_topics=topics,
            cone_map_xy=ctx.mission.cone_map_xy,
            top_speed_mps=ctx.mission.top_speed_mps,
            erpm_per_mps=ctx.vehicle.erpm_per_mps,
        )
    ]
