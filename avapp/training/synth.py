"""Synthetic training and test images: the simulator's rendered cones, with their boxes.

Each *scene* is one of the 1:10 scenarios (``cone-track``, ``slalom``) with
extra cones scattered around a few points of its route and its own floor
seed; each *frame* is one eye of the r2g rig (``RigRenderer``) at a pose
near the route. A cone's box is the extent of its eight corners (the base
and top squares of ``SceneStyle``) projected with the eye's
``CameraModel``, clipped to the image. A cone is labelled when its box is at
least ``min_height_px`` tall, at least half of it lies in the image and at
least half of its silhouette is not hidden by nearer cones (each cone's
silhouette is the convex hull of its projected corners). Everything is
drawn from one seed, so a set is the same on every machine.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from avapp.camera import CameraModel, load_rig
from avapp.sim.cameras import RigRenderer
from avapp.sim.render import SceneRenderer, style_for
from avapp.sim.scenario import Pose2D, Scenario, load_scenario

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

SCENARIOS = ("cone-track", "slalom")
MIN_VISIBLE = 0.5
MIN_SPACING_M = 0.12


@dataclass(frozen=True)
class SynthFrame:
    image: Image
    xyxy: FloatArray
    name: str


def cone_corners(scenario_cones_xy: FloatArray, base_m: float, top_m: float, height_m: float) -> FloatArray:
    """(M, 8, 3) corners in the map frame of each cone (axis-aligned, as drawn)."""
    hb, ht = base_m / 2.0, top_m / 2.0
    local = np.array(
        [[sx * h, sy * h, z] for h, z in ((hb, 0.0), (ht, height_m)) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    )
    out: FloatArray = np.zeros((len(scenario_cones_xy), 8, 3))
    out[:, :, :2] = scenario_cones_xy[:, None, :] + local[None, :, :2]
    out[:, :, 2] = local[None, :, 2]
    return out


def map_to_base(points_map: FloatArray, pose: Pose2D) -> FloatArray:
    c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
    dx, dy = points_map[..., 0] - pose.x_m, points_map[..., 1] - pose.y_m
    out: FloatArray = points_map.copy()
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    return out


def cone_boxes(model: CameraModel, corners_map: FloatArray, pose: Pose2D, *, min_height_px: float) -> FloatArray:
    """Labelled boxes (K, 4) of the cones an eye sees at ``pose`` (see the module docstring)."""
    if len(corners_map) == 0:
        return np.zeros((0, 4))
    base = map_to_base(corners_map, pose)
    proj = model.project(base.reshape(-1, 3))
    pixels = proj.pixels.reshape(-1, 8, 2)
    depth = proj.depth_m.reshape(-1, 8)
    w, h = model.width_px, model.height_px
    in_front = np.all(depth > 0.02, axis=1) & np.all(np.isfinite(pixels[:, :, 0]), axis=1)
    # Corners beyond the lens model's valid field project wrongly: skip cones with one there.
    cam = (
        base.reshape(-1, 3) @ model.base_from_camera[:3, :3]
        - model.base_from_camera[:3, 3] @ model.base_from_camera[:3, :3]
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        field = (np.hypot(cam[:, 0], cam[:, 1]) / cam[:, 2]).reshape(-1, 8)
    in_field = np.all(field <= model.max_field_radius, axis=1)
    order = np.argsort(depth.mean(axis=1))
    covered = np.zeros((h, w), dtype=np.uint8)
    boxes = []
    for i in order:
        if not (in_front[i] and in_field[i]):
            continue
        px = pixels[i]
        # The camera model's pixel i is centred at i; YOLO labels (and the flip augmentation) put
        # its centre at i + 0.5: the box in that convention, or mirrored frames learn a bias.
        x1, y1 = px.min(axis=0) + 0.5
        x2, y2 = px.max(axis=0) + 0.5
        if x2 < 0 or y2 < 0 or x1 >= w or y1 >= h:
            continue
        hull = cv2.convexHull(np.round(px * 4).astype(np.int32))
        mine = np.zeros((h, w), dtype=np.uint8)
        cv2.fillConvexPoly(mine, hull, (1,), lineType=cv2.LINE_8, shift=2)
        total = (x2 - x1) * (y2 - y1)
        cx1, cy1, cx2, cy2 = max(x1, 0.0), max(y1, 0.0), min(x2, float(w)), min(y2, float(h))
        inside = max(cx2 - cx1, 0.0) * max(cy2 - cy1, 0.0)
        silhouette = int(mine.sum())
        hidden = int(np.count_nonzero(mine & covered))
        covered |= mine
        if silhouette == 0 or inside < 0.5 * total or hidden > (1.0 - MIN_VISIBLE) * silhouette:
            continue
        if cy2 - cy1 < min_height_px:
            continue
        boxes.append([cx1, cy1, cx2, cy2])
    return np.array(boxes, dtype=np.float64).reshape(-1, 4)


def _scatter_cones(scenario: Scenario, rng: np.random.Generator, clusters: int) -> FloatArray:
    """The scenario's cones plus a few groups around random route points (none overlapping)."""
    cones = [tuple(c) for c in np.asarray(scenario.cones_xy)]
    route = np.asarray(scenario.route_xy)
    for _ in range(clusters):
        centre = route[rng.integers(len(route))]
        for _ in range(int(rng.integers(3, 10))):
            r, a = rng.uniform(0.15, 1.6), rng.uniform(-math.pi, math.pi)
            p = (centre[0] + r * math.cos(a), centre[1] + r * math.sin(a))
            if all(math.hypot(p[0] - q[0], p[1] - q[1]) >= MIN_SPACING_M for q in cones):
                cones.append(p)
    return np.array(cones, dtype=np.float64).reshape(-1, 2)


def _pose_near_route(scenario: Scenario, rng: np.random.Generator) -> Pose2D:
    route = np.asarray(scenario.route_xy)
    i = int(rng.integers(0, len(route) - 1))
    d = route[i + 1] - route[i]
    yaw = math.atan2(d[1], d[0]) + rng.normal(0.0, 0.35)
    off = rng.normal(0.0, 0.15, 2)
    return Pose2D(float(route[i, 0] + off[0]), float(route[i, 1] + off[1]), float(yaw))


def render_frames(
    *,
    seed: int,
    scenes: int,
    frames_per_scene: int,
    size_wh: tuple[int, int] = (640, 360),
    min_height_px: float = 8.0,
) -> Iterator[SynthFrame]:
    """``scenes x frames_per_scene`` labelled frames, the same for a seed on every machine."""
    rig = load_rig("r2g")
    rng = np.random.default_rng([seed, 0xC0E5])
    for scene in range(scenes):
        base = load_scenario(SCENARIOS[scene % len(SCENARIOS)])
        scenario = replace(base, cones_xy=_scatter_cones(base, rng, clusters=3))
        style = style_for(scenario)
        renderer = SceneRenderer(scenario, seed=int(rng.integers(1 << 30)))
        rig_renderer = RigRenderer(renderer, rig, render_size=size_wh)
        corners = cone_corners(np.asarray(scenario.cones_xy), style.cone_base_m, style.cone_top_m, style.cone_height_m)
        eyes = list(rig_renderer.views)
        for k in range(frames_per_scene):
            pose = _pose_near_route(scenario, rng)
            eye = eyes[int(rng.integers(len(eyes)))]
            image = rig_renderer.render_eye(eye, pose, sequence=int(rng.integers(1 << 20)))
            boxes = cone_boxes(rig_renderer.views[eye].model, corners, pose, min_height_px=min_height_px)
            yield SynthFrame(image, boxes, f"synth_{seed}_{scene:03d}_{k:02d}_{eye}")


def write_yolo_folder(frames: Iterator[SynthFrame], folder: Path) -> int:
    """Frames as a YOLO folder (images/*.png, labels/*.txt); returns the count."""
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "labels").mkdir(parents=True, exist_ok=True)
    n = 0
    for frame in frames:
        h, w = frame.image.shape[:2]
        cv2.imwrite(str(folder / "images" / f"{frame.name}.png"), frame.image)
        lines = [
            f"0 {(x1 + x2) / 2 / w:.6f} {(y1 + y2) / 2 / h:.6f} {(x2 - x1) / w:.6f} {(y2 - y1) / h:.6f}\n"
            for x1, y1, x2, y2 in frame.xyxy
        ]
        (folder / "labels" / f"{frame.name}.txt").write_text("".join(lines))
        n += 1
    return n
