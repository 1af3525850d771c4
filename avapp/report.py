"""What a run leaves behind: ``summary.json``, ``trajectory.csv``, ``trajectory.png``.

``summary.json`` (schema version 1) is read by later tools and users; its
keys never change meaning within a schema version:

| key | unit | meaning |
|---|---|---|
| schema | - | 1 |
| scenario, vehicle, controller, feedforward, seed | - | what was run (feedforward: null for pure pursuit) |
| route_completed | bool | the car reached the route end within the goal tolerance |
| lap_time_s | s | sim time from start to route completion (null if not completed) |
| duration_s | s | sim time the run lasted |
| route_length_m | m | length of the route |
| cte_rms_m, cte_max_m | m | true cross-track error to the route, RMS and max of abs, up to completion |
| collisions | count | contacts between the car and any cone, obstacle or wall |
| min_clearance_m | m | smallest distance between the car's body and anything |
| steer_saturation_share | 1 | share of control ticks whose steering demand hit the limit |
| steer_cmd_rate_rms_radps | rad/s | RMS rate of the commanded steering up to completion (chattering) |
| control_period_ms | ms | p50 / p99 / max interval between control ticks |
| control_overruns | count | control ticks skipped because the loop was late |
| realtime_factor | 1 | sim time / wall time |
| gate_stops | count | times the safety gate left ENGAGED |
| exit_reason | - | route_completed, duration, signal or error |

``trajectory.csv`` has one row per control tick with the columns of
``TRAJECTORY_COLUMNS`` (true state from the simulator, commands from the app).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt

from avapp.messages import ActuatorCommand, ControlCommand, GateState
from avapp.pipeline.path import Path

if TYPE_CHECKING:  # the simulator (and pymunk) loads only when a run uses it
    from avapp.sim.world import CarState

SCHEMA_VERSION = 1

TRAJECTORY_COLUMNS = (
    "t_s",
    "x_m",
    "y_m",
    "yaw_rad",
    "vx_mps",
    "vy_mps",
    "yaw_rate_radps",
    "sideslip_rad",
    "steer_cmd_rad",
    "steer_rad",
    "duty",
    "target_speed_mps",
    "cte_m",
    "progress_m",
    "clearance_m",
    "gate_state",
)


@dataclass
class RunRecorder:
    """Collects one row per control tick and the run's figures."""

    route: Path
    goal_tolerance_m: float
    rows: list[tuple[Any, ...]] = field(default_factory=list)
    cte_sq_sum_m2: float = 0.0
    cte_count: int = 0
    cte_max_m: float = 0.0
    min_clearance_m: float = math.inf
    completed_at_s: float | None = None
    saturated_ticks: int = 0
    control_ticks: int = 0
    gate_stops: int = 0
    steer_rate_sq_sum: float = 0.0
    steer_rate_count: int = 0
    _last_steer_cmd: tuple[float, float] | None = None
    _hint: int | None = None
    _last_gate: GateState | None = None

    def record(
        self,
        car: CarState,
        *,
        control: ControlCommand | None,
        actuator: ActuatorCommand | None,
        clearance_m: float,
        now_s: float,
    ) -> None:
        proj = self.route.project(car.x_m, car.y_m, hint_index=self._hint)
        self._hint = proj.index
        if self.completed_at_s is None:
            cte = proj.cross_track_error_m
            self.cte_sq_sum_m2 += cte * cte
            self.cte_count += 1
            self.cte_max_m = max(self.cte_max_m, abs(cte))
            end_x, end_y = self.route.point_at(self.route.length_m)
            at_end = math.hypot(car.x_m - end_x, car.y_m - end_y) <= self.goal_tolerance_m
            if at_end and proj.s_m >= self.route.length_m - self.goal_tolerance_m:
                self.completed_at_s = now_s
        self.min_clearance_m = min(self.min_clearance_m, clearance_m)
        if control is not None:
            self.control_ticks += 1
            self.saturated_ticks += int(control.steer_saturated)
            last = self._last_steer_cmd
            if last is not None and now_s > last[0] and self.completed_at_s is None:
                rate = (control.steer_angle_rad - last[1]) / (now_s - last[0])
                self.steer_rate_sq_sum += rate * rate
                self.steer_rate_count += 1
            self._last_steer_cmd = (now_s, control.steer_angle_rad)
        gate = actuator.gate_state if actuator is not None else GateState.STOPPED
        if gate is not GateState.ENGAGED and self._last_gate is GateState.ENGAGED:
            self.gate_stops += 1
        self._last_gate = gate
        sideslip = math.atan2(car.vy_mps, abs(car.vx_mps)) if abs(car.vx_mps) > 1e-6 else 0.0
        self.rows.append(
            (
                now_s,
                car.x_m,
                car.y_m,
                car.yaw_rad,
                car.vx_mps,
                car.vy_mps,
                car.yaw_rate_radps,
                sideslip,
                control.steer_angle_rad if control is not None else math.nan,
                car.steer_angle_rad,
                actuator.duty if actuator is not None else 0.0,
                control.target_speed_mps if control is not None else math.nan,
                proj.cross_track_error_m,
                proj.s_m,
                clearance_m,
                gate.value,
            )
        )

    @property
    def steer_cmd_rate_rms_radps(self) -> float:
        """RMS rate of the commanded steering: how smooth (or chattering) the law is."""
        return math.sqrt(self.steer_rate_sq_sum / self.steer_rate_count) if self.steer_rate_count else math.nan

    @property
    def cte_rms_m(self) -> float:
        return math.sqrt(self.cte_sq_sum_m2 / self.cte_count) if self.cte_count else math.nan


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if math.isinf(value) else f"{value:.6f}")
    return str(value)


def write_trajectory_csv(path: FsPath, rows: list[tuple[Any, ...]]) -> None:
    with open(path, "w", encoding="utf-8") as handle:
        handle.write(",".join(TRAJECTORY_COLUMNS) + "\n")
        for row in rows:
            handle.write(",".join(_fmt(v) for v in row) + "\n")


def write_summary(path: FsPath, summary: dict[str, Any]) -> None:
    def clean(value: Any) -> Any:
        # JSON has no NaN or infinity: unknown figures are null.
        if isinstance(value, float) and not math.isfinite(value):
            return None
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items()}
        return value

    path.write_text(json.dumps(clean(summary), indent=2, sort_keys=False) + "\n", encoding="utf-8")


# --- plot -----------------------------------------------------------------

_BG = (255, 255, 255)
_ROUTE = (170, 170, 170)
_TRACK = (200, 90, 20)
_CONE = (0, 140, 255)
_OBSTACLE = (90, 90, 90)
_TEXT = (30, 30, 30)


def write_plot(
    path: FsPath,
    *,
    route_xy: npt.NDArray[Any],
    cones_xy: npt.NDArray[Any],
    obstacles: list[npt.NDArray[Any]],
    walls: list[npt.NDArray[Any]],
    rows: list[tuple[Any, ...]],
    title: str,
) -> None:
    """Trajectory over the route (top) and steering delta(t) (bottom), as one PNG."""
    width, map_h, plot_h, margin = 1200, 820, 300, 50
    canvas = np.full((map_h + plot_h, width, 3), _BG, dtype=np.uint8)
    traj = np.array([(r[1], r[2]) for r in rows], dtype=float).reshape(-1, 2)
    pts = [route_xy, traj] + ([cones_xy] if len(cones_xy) else []) + obstacles + walls
    allxy = np.vstack([p for p in pts if len(p)])
    lo, hi = allxy.min(axis=0), allxy.max(axis=0)
    span = np.maximum(hi - lo, 1e-6)
    scale = min((width - 2 * margin) / span[0], (map_h - 2 * margin) / span[1])

    def to_px(xy: npt.NDArray[Any]) -> npt.NDArray[Any]:
        px = (xy - lo) * scale
        out = np.empty_like(px)
        out[:, 0] = margin + px[:, 0]
        out[:, 1] = map_h - margin - px[:, 1]  # image y grows downwards
        pixels: npt.NDArray[Any] = np.round(out).astype(np.int32)
        return pixels

    for poly in obstacles:
        cv2.fillPoly(canvas, [to_px(poly)], _OBSTACLE)
    for segment in walls:
        cv2.polylines(canvas, [to_px(segment)], False, _OBSTACLE, 3, cv2.LINE_AA)
    cv2.polylines(canvas, [to_px(route_xy)], False, _ROUTE, 6, cv2.LINE_AA)
    if len(traj) > 1:
        cv2.polylines(canvas, [to_px(traj)], False, _TRACK, 2, cv2.LINE_AA)
    for x, y in to_px(cones_xy) if len(cones_xy) else []:
        cv2.circle(canvas, (int(x), int(y)), 4, _CONE, -1, cv2.LINE_AA)
    cv2.putText(canvas, title, (margin, 32), cv2.FONT_HERSHEY_SIMPLEX, 0.7, _TEXT, 2, cv2.LINE_AA)
    legend = "grey: route, blue: car, orange: cones, dark: obstacles"
    cv2.putText(canvas, legend, (margin, 56), cv2.FONT_HERSHEY_SIMPLEX, 0.5, _TEXT, 1, cv2.LINE_AA)
    bar_m = _nice_length(span.max() / 5)
    x0, y0 = width - margin - int(bar_m * scale), map_h - 20
    cv2.line(canvas, (x0, y0), (x0 + int(bar_m * scale), y0), _TEXT, 2)
    cv2.putText(canvas, f"{bar_m:g} m", (x0, y0 - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, _TEXT, 1, cv2.LINE_AA)

    # delta(t): commanded (thin) and actual (thick) steering angle.
    top, bottom = map_h + 30, map_h + plot_h - 40
    cv2.rectangle(canvas, (margin, top), (width - margin, bottom), _ROUTE, 1)
    cv2.putText(
        canvas,
        "steering angle delta(t) [rad], + = left; green: commanded, blue: actual",
        (margin, top - 8),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.55,
        _TEXT,
        1,
        cv2.LINE_AA,
    )
    if len(rows) > 1:
        t = np.array([r[0] for r in rows])
        cmd = np.array([r[8] for r in rows], dtype=float)
        act = np.array([r[9] for r in rows], dtype=float)
        limit = max(1e-3, float(np.nanmax(np.abs(np.concatenate([cmd, act])))))
        t_span = max(float(t[-1] - t[0]), 1e-6)

        def plot_px(values: npt.NDArray[Any]) -> npt.NDArray[Any]:
            xs = margin + (t - t[0]) / t_span * (width - 2 * margin)
            ys = (top + bottom) / 2 - np.nan_to_num(values) / limit * (bottom - top) / 2
            pixels: npt.NDArray[Any] = np.round(np.stack([xs, ys], axis=1)).astype(np.int32)
            return pixels

        mid = (top + bottom) // 2
        cv2.line(canvas, (margin, mid), (width - margin, mid), _ROUTE, 1)
        cv2.polylines(canvas, [plot_px(cmd)], False, (120, 180, 120), 1, cv2.LINE_AA)
        cv2.polylines(canvas, [plot_px(act)], False, _TRACK, 2, cv2.LINE_AA)
        for label, y in ((f"+{limit:.2f}", top + 14), (f"-{limit:.2f}", bottom - 4)):
            cv2.putText(canvas, label, (margin + 4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, _TEXT, 1)
        cv2.putText(
            canvas,
            f"t = {t[0]:.0f} .. {t[-1]:.1f} s",
            (width - margin - 160, bottom + 22),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            _TEXT,
            1,
            cv2.LINE_AA,
        )
    cv2.imwrite(str(path), canvas)


def _nice_length(target_m: float) -> float:
    exponent = math.floor(math.log10(max(target_m, 1e-6)))
    for mantissa in (1, 2, 5, 10):
        if mantissa * 10**exponent >= target_m:
            return float(mantissa * 10**exponent)
    return float(10 ** (exponent + 1))
