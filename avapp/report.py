"""What a run leaves behind, computed from its run log: ``python -m avapp report RUN``.

``RUN/log.mcap`` holds every message of the run (see ``avapp.runlog``);
``summary.json``, ``trajectory.csv`` and ``trajectory.png`` are computed from
it, so any run can be reported again, a killed one included (its summary
covers the part that ran, ``exit_reason`` "killed").

``summary.json`` (schema version 1) is read by later tools and users; its
keys never change meaning within a schema version:

| key | unit | meaning |
|---|---|---|
| schema | - | 1 |
| scenario, vehicle, controller, feedforward, seed | - | what was run (feedforward: null for pure pursuit) |
| success | bool | route completed, no collision, and the CTE never beyond the course's margin |
| route_completed | bool | the car reached the route end within the goal tolerance |
| lap_time_s | s | sim time from start to route completion (null if not completed); all laps with --laps |
| laps | count | laps of a closed course completed (the route's laps once completed; 0 on an open route not completed) |
| duration_s | s | sim time the run lasted |
| route_length_m | m | length of the route |
| cte_rms_m, cte_max_m | m | true cross-track error to the route, RMS and max of abs, up to completion |
| course_margin_m | m | largest CTE the course allows (null: no margin given) |
| collisions | count | contacts between the car and any cone, obstacle or wall |
| min_clearance_m | m | smallest distance between the car's body and anything |
| steer_saturation_share | 1 | share of control ticks whose steering demand hit the limit |
| steer_cmd_rate_rms_radps | rad/s | RMS rate of the commanded steering up to completion (chattering) |
| control_period_ms | ms | p50 / p99 / max interval between control commands |
| control_overruns | count | control periods missed (an interval of k periods counts k - 1) |
| realtime_factor | 1 | sim time / wall time |
| gate_stops | count | times the safety gate left ENGAGED |
| pose_rmse_m | m | position of the estimate (``vehicle_state``, at its stamp) against the simulator's truth, RMS |
| yaw_rate_rmse_radps, sideslip_rmse_rad | rad/s, rad | the estimated yaw rate and sideslip against the truth, RMS |
| odometry_only_rmse_m | m | the dead-reckoning twin (``odometry``) against the truth, RMS (null: none ran) |
| pipeline_latency_ms | ms | p50, p95: ``cones`` capture to the next command; ``state`` stamp to command |
| messages | count | messages in the run log, per topic |
| exit_reason | - | route_completed, duration, signal, error, or killed (no end in the log) |

``trajectory.csv`` has one row per simulator tick with the columns of
``TRAJECTORY_COLUMNS`` (true state from the simulator, commands from the app).
"""

from __future__ import annotations

import itertools
import json
import math
import os
from array import array
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import TYPE_CHECKING, Any

import numpy as np

from avapp.messages import (
    ActuatorCommand,
    AppEvent,
    ConeDetections,
    ControlCommand,
    GateState,
    Route,
    RunInfo,
    VehicleState,
)
from avapp.pipeline.path import Path

if TYPE_CHECKING:  # the simulator's message types load only to read a sim run
    from avapp.sim.topics import SimScene, SimTruth

SCHEMA_VERSION = 1
LOG_NAME = "log.mcap"
IN_PROGRESS_NAME = "IN_PROGRESS"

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


# A car this far off the route near its start at its first fix is elsewhere on the route.
FAR_FROM_START_M = 0.5


class Completion:
    """Whether the car has reached the end of the route (shared by the referee and the report).

    The car's place on the route is tracked tick by tick (a hinted projection
    from the route start), so that a course driven several times, whose laps
    lie on top of each other, is done only at the end of the last lap.
    """

    def __init__(self, route: Path, goal_tolerance_m: float) -> None:
        self.route = route
        self.goal_tolerance_m = goal_tolerance_m
        self.completed_at_s: float | None = None
        self.max_progress_m = 0.0
        self._hint: int | None = 0
        self._end = route.point_at(route.length_m)

    def reached(self, x_m: float, y_m: float, now_s: float) -> bool:
        """Whether the route is completed (the referee's check, once per tick)."""
        if self.completed_at_s is None:
            self.update(x_m, y_m, now_s)
        return self.completed_at_s is not None

    def update(self, x_m: float, y_m: float, now_s: float) -> tuple[float, float]:
        """Project the car on the route; returns (cross-track error m, progress m)."""
        proj = self.route.project(x_m, y_m, hint_index=self._hint)
        if self.max_progress_m == 0.0 and abs(proj.cross_track_error_m) > FAR_FROM_START_M:
            # The first fix far from the route's start (a process started again mid-course): find it anywhere.
            proj = self.route.project(x_m, y_m)
        self._hint = proj.index
        self.max_progress_m = max(self.max_progress_m, proj.s_m)
        if self.completed_at_s is None:
            at_end = math.hypot(x_m - self._end[0], y_m - self._end[1]) <= self.goal_tolerance_m
            if at_end and proj.s_m >= self.route.length_m - self.goal_tolerance_m:
                self.completed_at_s = now_s
        return proj.cross_track_error_m, proj.s_m


@dataclass
class Scorer:
    """The run's figures, one row per simulator tick, from its messages in log order.

    A row for tick t holds the true state published at t and the latest
    commands published up to the end of tick t, as the car had them.
    """

    route: Path
    goal_tolerance_m: float
    control_max_age_s: float
    cte_sq_sum_m2: float = 0.0
    cte_count: int = 0
    cte_max_m: float = 0.0
    min_clearance_m: float = math.inf
    saturated_ticks: int = 0
    control_ticks: int = 0
    gate_stops: int = 0
    collisions: int = 0
    collisions_xy: list[tuple[float, float]] = field(default_factory=list)
    steer_rate_sq_sum: float = 0.0
    steer_rate_count: int = 0
    last_t_s: float = 0.0
    _completion: Completion | None = None
    _truth: SimTruth | None = None
    _control: tuple[float, ControlCommand] | None = None
    _actuator: ActuatorCommand | None = None
    _last_steer_cmd: tuple[float, float] | None = None
    _last_gate: GateState | None = None

    def __post_init__(self) -> None:
        self._completion = Completion(self.route, self.goal_tolerance_m)

    @property
    def completed_at_s(self) -> float | None:
        assert self._completion is not None
        return self._completion.completed_at_s

    @property
    def max_progress_m(self) -> float:
        assert self._completion is not None
        return self._completion.max_progress_m

    def control(self, message: ControlCommand, log_time_s: float) -> None:
        self._control = (log_time_s, message)

    def actuator(self, message: ActuatorCommand) -> None:
        self._actuator = message

    def truth(self, message: SimTruth) -> tuple[Any, ...] | None:
        """Start tick ``message.stamp_s``; returns the finished row of the tick before."""
        row = self.finish()
        self._truth = message
        return row

    def finish(self) -> tuple[Any, ...] | None:
        """The row of the tick in progress (None before the first truth)."""
        car = self._truth
        if car is None:
            return None
        self._truth = None
        assert self._completion is not None
        now_s = car.stamp_s
        self.last_t_s = now_s
        was_done = self._completion.completed_at_s is not None
        cte, progress = self._completion.update(car.x_m, car.y_m, now_s)
        if not was_done:
            self.cte_sq_sum_m2 += cte * cte
            self.cte_count += 1
            self.cte_max_m = max(self.cte_max_m, abs(cte))
        self.min_clearance_m = min(self.min_clearance_m, car.clearance_m)
        if car.collisions > self.collisions:
            self.collisions_xy.append((car.x_m, car.y_m))
        self.collisions = car.collisions
        control = None
        if self._control is not None and now_s - self._control[0] <= self.control_max_age_s:
            control = self._control[1]
        done = self._completion.completed_at_s is not None
        if control is not None:
            self.control_ticks += 1
            self.saturated_ticks += int(control.steer_saturated)
            last = self._last_steer_cmd
            if last is not None and now_s > last[0] and not done:
                rate = (control.steer_angle_rad - last[1]) / (now_s - last[0])
                self.steer_rate_sq_sum += rate * rate
                self.steer_rate_count += 1
            self._last_steer_cmd = (now_s, control.steer_angle_rad)
        actuator = self._actuator
        gate = actuator.gate_state if actuator is not None else GateState.STOPPED
        if gate is not GateState.ENGAGED and self._last_gate is GateState.ENGAGED:
            self.gate_stops += 1
        self._last_gate = gate
        sideslip = math.atan2(car.vy_mps, abs(car.vx_mps)) if abs(car.vx_mps) > 1e-6 else 0.0
        return (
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
            cte,
            progress,
            car.clearance_m,
            gate.value,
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


def _percentiles_ms(intervals_s: list[float]) -> dict[str, float]:
    """p50, p99 and max of the intervals in milliseconds (NaN before two samples)."""
    if not intervals_s:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    ordered = sorted(intervals_s)

    def pick(q: float) -> float:
        return round(1e3 * ordered[min(len(ordered) - 1, int(q * (len(ordered) - 1) + 0.5))], 6)

    return {"p50": pick(0.50), "p99": pick(0.99), "max": round(1e3 * ordered[-1], 6)}


def _clean(value: Any) -> Any:
    # JSON has no NaN or infinity: unknown figures are null.
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    return value


def write_atomic(path: FsPath, text: str) -> None:
    """Write ``text`` to a temporary name beside ``path``, then rename it into place."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


@dataclass
class RunReport:
    summary: dict[str, Any]
    rows: int  # trajectory rows (one per simulator tick)
    plot: Any  # avapp.plot.PlotData, or None for a run without a simulator


class _Rows:
    """Trajectory rows streamed to a CSV file; only the plot's columns stay in memory."""

    def __init__(self, csv_path: FsPath | None) -> None:
        self.count = 0
        self.columns: list[array[float]] = [array("d") for _ in _PLOT_COLUMNS]
        self._handle = open(csv_path, "w", encoding="utf-8") if csv_path is not None else None  # noqa: SIM115
        if self._handle is not None:
            self._handle.write(",".join(TRAJECTORY_COLUMNS) + "\n")

    def append(self, row: tuple[Any, ...]) -> None:
        self.count += 1
        for column, index in zip(self.columns, _PLOT_COLUMNS, strict=True):
            column.append(row[index])
        if self._handle is not None:
            self._handle.write(",".join(_fmt(v) for v in row) + "\n")

    def close(self) -> None:
        if self._handle is not None:
            self._handle.close()


# t, x, y, yaw, commanded steering, actual steering
_PLOT_COLUMNS = (0, 1, 2, 3, 8, 9)


class _EstimateErrors:
    """The estimate and the dead-reckoning twin against the truth at their stamps; pipeline latencies."""

    def __init__(self) -> None:
        self._truth: dict[int, SimTruth] = {}
        self._order: list[int] = []
        self._errors: dict[str, list[float]] = {"vehicle_state": [], "odometry": []}
        self._yaw_rate: list[float] = []
        self._sideslip: list[float] = []
        self._pending_cones: list[float] = []
        self._state_stamp_s: float | None = None
        self.cones_latency_s: list[float] = []
        self.state_latency_s: list[float] = []

    def truth(self, message: SimTruth) -> None:
        key = round(message.stamp_s * 1e6)
        self._truth[key] = message
        self._order.append(key)
        if len(self._order) > 400:  # a few seconds back is enough for any stamp
            for old in self._order[:200]:
                self._truth.pop(old, None)
            del self._order[:200]

    def estimate(self, topic: str, message: VehicleState) -> None:
        if topic == "vehicle_state":
            self._state_stamp_s = message.stamp_s
        t = self._truth.get(round(message.stamp_s * 1e6))
        if t is None or not (math.isfinite(message.x_m) and math.isfinite(message.y_m)):
            return
        self._errors[topic].append(math.hypot(message.x_m - t.x_m, message.y_m - t.y_m))
        if topic == "vehicle_state" and math.isfinite(message.yaw_rate_radps):
            self._yaw_rate.append(message.yaw_rate_radps - t.yaw_rate_radps)
            if abs(t.vx_mps) > 0.1 and abs(message.vx_mps) > 0.1:
                true_beta = math.atan2(t.vy_mps, t.vx_mps)
                self._sideslip.append(math.atan2(message.vy_mps, message.vx_mps) - true_beta)

    def cones(self, stamp_s: float) -> None:
        self._pending_cones.append(stamp_s)

    def command(self, log_time_s: float) -> None:
        self.cones_latency_s.extend(log_time_s - stamp_s for stamp_s in self._pending_cones)
        self._pending_cones.clear()
        if self._state_stamp_s is not None:
            self.state_latency_s.append(log_time_s - self._state_stamp_s)

    def summary(self) -> dict[str, Any]:
        def rms(values: list[float]) -> float | None:
            return math.sqrt(sum(v * v for v in values) / len(values)) if values else None

        def p50_p95_ms(values: list[float]) -> dict[str, float] | None:
            if not values:
                return None
            ordered = sorted(values)
            return {
                name: round(ordered[min(len(ordered) - 1, int(q * len(ordered)))] * 1e3, 3)
                for name, q in (("p50", 0.5), ("p95", 0.95))
            }

        return {
            "pose_rmse_m": rms(self._errors["vehicle_state"]),
            "yaw_rate_rmse_radps": rms(self._yaw_rate),
            "sideslip_rmse_rad": rms(self._sideslip),
            "odometry_only_rmse_m": rms(self._errors["odometry"]),
            "pipeline_latency_ms": {
                "cones": p50_p95_ms(self.cones_latency_s),
                "state": p50_p95_ms(self.state_latency_s),
            },
        }


def analyse(log_path: FsPath, *, course_margin_m: float | None = None, csv_path: FsPath | None = None) -> RunReport:
    """Read a run log and compute its summary and plot data; the trajectory rows go to ``csv_path``."""
    from avapp.runlog import LATCHED_TOPICS, read_run_messages, run_log_segments, topic_counts

    info: RunInfo | None = None
    route_msg: Route | None = None
    scene: SimScene | None = None
    scorer: Scorer | None = None
    rows = _Rows(csv_path)
    control_stamps: list[float] = []
    exit_reason = "killed"
    last_log_s = 0.0
    last_wall_s = 0.0
    control_period_s = 0.01
    segments = run_log_segments(log_path) or [log_path]
    counts: dict[str, int] = {}
    for segment in segments:  # a rotated log: its files' counts, the repeated latched topics once
        for name, n in topic_counts(segment).items():
            if n:
                counts[name] = 1 if name in LATCHED_TOPICS else counts.get(name, 0) + n
    # Only the topics the report needs: a node's own message types need not be importable here.
    needed = (
        "sim_truth",
        "control_command",
        "actuator_command",
        "events",
        "run_info",
        "route",
        "sim_scene",
        "vehicle_state",
        "odometry",
        "cones",
    )
    estimates = _EstimateErrors()
    for item in read_run_messages(log_path, topics=needed):
        last_log_s = max(last_log_s, item.log_time_s)
        last_wall_s = max(last_wall_s, item.publish_time_s)
        message = item.message
        if item.topic == "sim_truth":
            estimates.truth(message)
            if scorer is not None and (row := scorer.truth(message)) is not None:
                rows.append(row)
        elif item.topic in ("vehicle_state", "odometry"):
            estimates.estimate(item.topic, message)
        elif item.topic == "cones" and isinstance(message, ConeDetections):
            estimates.cones(message.stamp_s)
        elif item.topic == "control_command":
            estimates.command(item.log_time_s)
            control_stamps.append(item.log_time_s)
            if scorer is not None:
                scorer.control(message, item.log_time_s)
        elif item.topic == "actuator_command":
            if scorer is not None:
                scorer.actuator(message)
        elif item.topic == "events" and isinstance(message, AppEvent) and message.kind == "stop":
            exit_reason = message.detail
        elif item.topic == "run_info":
            info = message
        elif item.topic == "route":
            route_msg = message
            from avapp.topics import CONTROL_COMMAND

            control_period_s = CONTROL_COMMAND.period_s
            scorer = Scorer(
                Path(np.column_stack([message.x_m, message.y_m])),
                message.goal_tolerance_m,
                CONTROL_COMMAND.max_age_s,
            )
        elif item.topic == "sim_scene":
            scene = message
    if scorer is not None and (row := scorer.finish()) is not None:
        rows.append(row)
    rows.close()
    if course_margin_m is None and info is not None:
        course_margin_m = info.course_margin_m
    intervals = [b - a for a, b in itertools.pairwise(control_stamps)]
    overruns = sum(max(0, round(dt / control_period_s) - 1) for dt in intervals)
    s = scorer
    completed = s is not None and s.completed_at_s is not None
    within = s is not None and (course_margin_m is None or s.cte_max_m <= course_margin_m)
    summary: dict[str, Any] = {
        "schema": SCHEMA_VERSION,
        "scenario": info.scenario if info else None,
        "vehicle": info.vehicle if info else None,
        "controller": info.controller if info else None,
        "feedforward": (info.feedforward if info.controller == "sliding" else None) if info else None,
        "seed": info.seed if info else None,
        "success": bool(completed and s is not None and s.collisions == 0 and within),
        "route_completed": completed,
        "lap_time_s": s.completed_at_s if s else None,
        "laps": _laps_done(route_msg, s),
        "duration_s": s.last_t_s if s and rows.count else last_log_s,
        "route_length_m": s.route.length_m if s else None,
        "cte_rms_m": s.cte_rms_m if s else math.nan,
        "cte_max_m": s.cte_max_m if s else math.nan,
        "course_margin_m": course_margin_m,
        "collisions": s.collisions if s else 0,
        "min_clearance_m": s.min_clearance_m if s else math.nan,
        "steer_saturation_share": s.saturated_ticks / s.control_ticks if s and s.control_ticks else 0.0,
        "steer_cmd_rate_rms_radps": s.steer_cmd_rate_rms_radps if s else math.nan,
        "control_period_ms": _percentiles_ms(intervals),
        "control_overruns": overruns,
        "realtime_factor": last_log_s / last_wall_s if last_wall_s > 0 else math.inf,
        "gate_stops": s.gate_stops if s else 0,
        **estimates.summary(),
        "messages": dict(sorted(counts.items())),
        "exit_reason": exit_reason,
    }
    plot = None
    if s is not None and route_msg is not None and rows.count:
        plot = _plot_data(route_msg, scene, rows, s, info, summary)
    return RunReport(summary, rows.count, plot)


def _laps_done(route: Route | None, scorer: Scorer | None) -> int:
    if route is None or scorer is None:
        return 0
    if scorer.completed_at_s is not None:
        return route.laps
    if route.lap_length_m <= 0.0:
        return 0
    return min(route.laps, int(scorer.max_progress_m // route.lap_length_m))


def _plot_data(
    route: Route,
    scene: SimScene | None,
    rows: _Rows,
    s: Scorer,
    info: RunInfo | None,
    summary: dict[str, Any],
) -> Any:
    from avapp.plot import PlotData

    t_s, x_m, y_m, yaw_rad, steer_cmd_rad, steer_rad = (np.frombuffer(c, dtype=float) for c in rows.columns)
    cones = np.column_stack([scene.cones_x_m, scene.cones_y_m]) if scene and scene.cones_x_m else np.zeros((0, 2))
    obstacles = [np.column_stack([p.x_m, p.y_m]) for p in scene.obstacles] if scene else []
    walls = [np.column_stack([p.x_m, p.y_m]) for p in scene.walls] if scene else []
    if info is not None:
        ff = f", feedforward {info.feedforward}" if info.controller == "sliding" else ""
        what = f"{info.scenario} ({info.vehicle}), {info.controller}{ff}, seed {info.seed}"
    else:
        what = "run"
    title = f"{what}: cte rms {summary['cte_rms_m']:.3f} m, collisions {summary['collisions']}"
    return PlotData(
        route_xy=np.column_stack([route.x_m, route.y_m]),
        cones_xy=cones,
        obstacles=obstacles,
        walls=walls,
        t_s=t_s,
        x_m=x_m,
        y_m=y_m,
        yaw_rad=yaw_rad,
        steer_cmd_rad=steer_cmd_rad,
        steer_rad=steer_rad,
        max_steer_rad=info.max_steer_rad if info else math.nan,
        collisions_xy=np.array(s.collisions_xy, dtype=float).reshape(-1, 2),
        title=title,
    )


def write_report(run_dir: FsPath, report: RunReport, csv_tmp: FsPath | None = None) -> None:
    """trajectory.csv (from ``csv_tmp``), trajectory.png and summary.json into ``run_dir``, each atomically."""
    if csv_tmp is not None:
        if report.rows:
            os.replace(csv_tmp, run_dir / "trajectory.csv")
        else:
            csv_tmp.unlink(missing_ok=True)
    if report.plot is not None:
        from avapp.plot import write_plot

        tmp = run_dir / ".trajectory.tmp.png"
        write_plot(tmp, report.plot)
        os.replace(tmp, run_dir / "trajectory.png")
    # The summary last: its presence says the run's outputs are complete.
    write_atomic(run_dir / "summary.json", json.dumps(_clean(report.summary), indent=2) + "\n")
    (run_dir / IN_PROGRESS_NAME).unlink(missing_ok=True)


def report_run(run_dir: FsPath, *, course_margin_m: float | None = None) -> dict[str, Any]:
    """Redo a run's outputs from ``run_dir/log.mcap``; returns the summary."""
    csv_tmp = run_dir / ".trajectory.csv.tmp"
    report = analyse(run_dir / LOG_NAME, course_margin_m=course_margin_m, csv_path=csv_tmp)
    write_report(run_dir, report, csv_tmp)
    return report.summary


# --- figures: ``avapp report RUN...`` ----------------------------------------------------------

FIGURES = ("report_trajectory.png", "report_cte.png", "report_steering.png", "report_speed.png", "report_gate.png")
# A route stretch curves when its curvature passes this (1/m): radius under 50 m.
CURVE_KAPPA_PER_M = 0.02
_GATE_ROWS = ("engaged", "stopping", "stopped")


@dataclass
class RunSeries:
    """What the figures show of one run: its trajectory rows, route, cones, margin and the gate's vetoes."""

    label: str
    columns: dict[str, np.ndarray[Any, np.dtype[np.float64]]]
    gate_state: list[str]
    route_xy: np.ndarray[Any, np.dtype[np.float64]]
    cones_xy: np.ndarray[Any, np.dtype[np.float64]]
    margin_m: float | None
    max_steer_rad: float
    vetoes: dict[str, list[float]]  # reason -> log times of the gate commands that carried it

    @classmethod
    def load(cls, run_dir: FsPath, label: str | None = None) -> RunSeries:
        """A run's series from its trajectory.csv and log (the report is redone first if it is missing)."""
        import csv

        from avapp.runlog import read_run_messages

        if not (run_dir / "trajectory.csv").is_file() or not (run_dir / "summary.json").is_file():
            report_run(run_dir)
        with open(run_dir / "trajectory.csv", encoding="utf-8", newline="") as handle:
            rows = list(csv.DictReader(handle))
        numeric = [c for c in TRAJECTORY_COLUMNS if c != "gate_state"]
        columns = {c: np.array([float(r[c]) for r in rows], dtype=float) for c in numeric}
        route = np.zeros((0, 2))
        cones = np.zeros((0, 2))
        max_steer = math.nan
        vetoes: dict[str, list[float]] = {}
        for item in read_run_messages(
            run_dir / LOG_NAME, topics={"route", "sim_scene", "run_info", "actuator_command"}
        ):
            m = item.message
            if item.topic == "route":
                route = np.column_stack([m.x_m, m.y_m]).astype(float)
            elif item.topic == "sim_scene" and m.cones_x_m:
                cones = np.column_stack([m.cones_x_m, m.cones_y_m]).astype(float)
            elif item.topic == "run_info":
                max_steer = m.max_steer_rad
            elif item.topic == "actuator_command":
                for reason in m.reasons:
                    vetoes.setdefault(reason, []).append(item.log_time_s)
        summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
        return cls(
            label or run_dir.name,
            columns,
            [r["gate_state"] for r in rows],
            route,
            cones,
            summary.get("course_margin_m"),
            max_steer,
            vetoes,
        )


def route_curvature(route_xy: np.ndarray[Any, np.dtype[np.float64]]) -> tuple[Any, Any]:
    """Arc length (m) at each route point and the signed curvature there (1/m, + = left, REP 103)."""
    xy = np.asarray(route_xy, dtype=float).reshape(-1, 2)
    if len(xy) < 3:
        return np.zeros(len(xy)), np.zeros(len(xy))
    seg = np.diff(xy, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    s = np.concatenate([[0.0], np.cumsum(length)])
    heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    turn = np.diff(heading)
    ds = np.maximum(0.5 * (length[:-1] + length[1:]), 1e-9)
    kappa = np.concatenate([[0.0], turn / ds, [0.0]])
    return s, kappa


def distance_bands(route_xy: np.ndarray[Any, np.dtype[np.float64]]) -> list[Any]:
    """The curves of the route as stretches of its arc length (m), labelled R or L."""
    from avapp.plot import Band

    s, kappa = route_curvature(route_xy)
    side = np.where(kappa > CURVE_KAPPA_PER_M, 1, np.where(kappa < -CURVE_KAPPA_PER_M, -1, 0))
    bands = []
    start = 0
    for i in range(1, len(side) + 1):
        if i == len(side) or side[i] != side[start]:
            if side[start] != 0 and s[i - 1] - s[start] > 0.05:
                bands.append(Band(float(s[start]), float(s[i - 1]), "L" if side[start] > 0 else "R"))
            start = i
    return bands


def curve_bands(run: RunSeries) -> list[Any]:
    """The stretches of time during which the car was in a curve of the route, labelled R or L."""
    from avapp.plot import Band

    t, progress = run.columns["t_s"], run.columns["progress_m"]
    if len(t) == 0 or len(run.route_xy) < 3:
        return []
    s, kappa = route_curvature(run.route_xy)
    k = np.interp(progress, s, kappa)
    side = np.where(k > CURVE_KAPPA_PER_M, 1, np.where(k < -CURVE_KAPPA_PER_M, -1, 0))
    bands = []
    start = 0
    for i in range(1, len(side) + 1):
        if i == len(side) or side[i] != side[start]:
            if side[start] != 0 and t[i - 1] - t[start] > 0.05:
                bands.append(Band(float(t[start]), float(t[i - 1]), "L" if side[start] > 0 else "R"))
            start = i
    return bands


def figure_panels(runs: list[RunSeries]) -> dict[str, Any]:
    """The report's figures (name -> image): trajectory, CTE, delta(t) with the curves, speed, gate and vetoes."""
    from avapp.plot import Panel, Series, palette, render_chart, render_tracks

    one = len(runs) == 1
    names = ", ".join(r.label for r in runs)
    title = names if one else f"{len(runs)} runs: {names}"
    colors = [palette(i) for i in range(len(runs))]
    out: dict[str, Any] = {}
    first = runs[0]
    out["report_trajectory.png"] = render_tracks(
        f"trajectory over the route: {title}",
        first.route_xy,
        first.cones_xy,
        [(r.label, r.columns["x_m"], r.columns["y_m"], c) for r, c in zip(runs, colors, strict=True)],
    )
    margin = first.margin_m
    hlines = ((margin, f"+{margin:.2f} m margin"), (-margin, f"-{margin:.2f} m")) if margin else ()
    out["report_cte.png"] = render_chart(
        f"cross-track error: {title}",
        [
            Panel(
                "cross-track error [m], + = left of the route",
                tuple(
                    Series(r.label, r.columns["t_s"], r.columns["cte_m"], c) for r, c in zip(runs, colors, strict=True)
                ),
                hlines=hlines,
            ),
            Panel(
                "|cross-track error| [m]",
                tuple(
                    Series(r.label, r.columns["t_s"], np.abs(r.columns["cte_m"]), c)
                    for r, c in zip(runs, colors, strict=True)
                ),
            ),
        ],
    )
    limit = first.max_steer_rad
    steer: list[Series] = []
    for r, c in zip(runs, colors, strict=True):
        if one:
            steer.append(
                Series("commanded", r.columns["t_s"], r.columns["steer_cmd_rad"], (60, 170, 60), style="dashed")
            )
        steer.append(Series(r.label if not one else "actual (wheel)", r.columns["t_s"], r.columns["steer_rad"], c))
    lim = abs(limit) * 1.1 if math.isfinite(limit) and limit > 0 else None
    limits = ((limit, f"+{limit:.3f} rad"), (-limit, f"-{limit:.3f} rad")) if lim else ()
    along = tuple(
        Series(r.label if not one else "actual (wheel)", r.columns["progress_m"], r.columns["steer_rad"], c)
        for r, c in zip(runs, colors, strict=True)
    )
    out["report_steering.png"] = render_chart(
        f"steering delta(t), the route's curves shaded (R right, L left; REP 103: right is negative): {title}",
        [
            Panel(
                "steering angle delta [rad], + = left" + ("" if one else f" (curves as {first.label} met them)"),
                tuple(steer),
                bands=tuple(curve_bands(first)),
                hlines=limits,
                y_range=(-lim, lim) if lim else None,
            ),
            Panel(
                "the same along the route: delta over the distance driven",
                along,
                bands=tuple(distance_bands(first.route_xy)),
                hlines=limits,
                y_range=(-lim, lim) if lim else None,
                x_label="distance along the route [m]",
            ),
        ],
    )
    speed: list[Series] = []
    for r, c in zip(runs, colors, strict=True):
        speed.append(Series(r.label, r.columns["t_s"], r.columns["vx_mps"], c))
        speed.append(Series(f"{r.label} target", r.columns["t_s"], r.columns["target_speed_mps"], c, style="dashed"))
    out["report_speed.png"] = render_chart(
        f"speed and its target: {title}", [Panel("speed [m/s] (target: thin)", tuple(speed))]
    )
    reasons = sorted({reason for r in runs for reason in r.vetoes})
    rows = (*_GATE_ROWS, *reasons)
    marks: list[Series] = []
    for k, (r, c) in enumerate(zip(runs, colors, strict=True)):
        t = r.columns["t_s"]
        offset = (k - (len(runs) - 1) / 2) * min(0.6 / max(len(runs), 1), 0.2)
        for i, state in enumerate(_GATE_ROWS):
            y = np.where(np.array([g == state for g in r.gate_state], dtype=bool), i + offset, np.nan)
            marks.append(Series(r.label, t, y, c, width=6))
        for reason, times in r.vetoes.items():
            marks.append(
                Series(
                    r.label, np.asarray(times, float), np.full(len(times), rows.index(reason) + offset), c, style="dots"
                )
            )
    out["report_gate.png"] = render_chart(
        f"gate states and vetoes (actuator_command.reasons): {title}",
        [Panel("gate state, and each veto reason while it acted", tuple(marks), rows=rows)],
    )
    return out


def write_figures(run_dirs: list[FsPath], out_dir: FsPath, labels: list[str] | None = None) -> list[FsPath]:
    """The report's PNGs of one run, or of several overlaid, into ``out_dir``; returns their paths."""
    from avapp.plot import write_image

    runs = [RunSeries.load(d, labels[i] if labels else None) for i, d in enumerate(run_dirs)]
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, image in figure_panels(runs).items():
        tmp = out_dir / f".{name}.tmp.png"
        write_image(tmp, image)
        os.replace(tmp, out_dir / name)
        written.append(out_dir / name)
    return written


def main(argv: list[str] | tuple[str, ...]) -> int:
    """``avapp report RUN...``: summary.json, trajectory.csv and trajectory.png again, and the report's PNGs.

    One run: its PNGs go into the run. Several: each run's outputs again, and
    the PNGs with the runs overlaid into ``--out`` (default: ``compare`` beside the first run).
    """
    import argparse
    import sys

    from avapp.errors import AvappError, ConfigError

    class Parser(argparse.ArgumentParser):
        def error(self, message: str) -> Any:
            raise ConfigError(message)

    parser = Parser(prog="avapp report", description=(main.__doc__ or "").splitlines()[0])
    parser.add_argument("runs", type=FsPath, nargs="+", metavar="RUN", help="run directories holding log.mcap")
    parser.add_argument("--out", type=FsPath, metavar="DIR", help="where the overlaid PNGs of several runs go")
    parser.add_argument("--label", action="append", default=[], help="a run's name in the legends (one per RUN)")
    where: FsPath | None = None
    try:
        args = parser.parse_args(list(argv))
        if args.label and len(args.label) != len(args.runs):
            raise ConfigError(f"--label: give one per RUN ({len(args.runs)}), got {len(args.label)}")
        for run in args.runs:
            where = run
            if not (run / LOG_NAME).is_file():
                raise ConfigError(f"{run}: no {LOG_NAME} there")
            summary = report_run(run)
            print(
                f"{run}: {summary['exit_reason']}, completed {summary['route_completed']}, "
                f"collisions {summary['collisions']}, duration {summary['duration_s']:.2f} s"
            )
        out = args.runs[0] if len(args.runs) == 1 else (args.out or args.runs[0].parent / "compare")
        where = out
        written = write_figures(args.runs, out, args.label or None)
    except AvappError as error:
        print(f"avapp report: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"avapp report: {where}: {error.strerror or error}", file=sys.stderr)
        return 2
    print(f"figures: {', '.join(str(p) for p in written)}")
    return 0


@dataclass(frozen=True)
class ConeErrors:
    """Perception's cones against where the simulator has them: one error (m) per cone reported within range."""

    errors_m: list[float]
    ranges_m: list[float]
    reports: int  # cone reports read (within range or not)
    # Signed, reported minus the nearest true cone, as seen from base_link: a mean bearing error is
    # a horizontal bias of the detector's boxes (1 px of a 640-wide eye is about 3 mrad).
    bearing_errors_rad: list[float] = field(default_factory=list)
    range_errors_m: list[float] = field(default_factory=list)

    def percentile_m(self, q: float) -> float:
        return float(np.percentile(self.errors_m, q)) if self.errors_m else math.nan


def state_position_errors(log_path: FsPath) -> list[tuple[float, float]]:
    """(stamp s, |estimate - truth| m) of every state the controller was given, against the truth at its stamp."""
    from avapp.runlog import read_messages

    truth: dict[int, Any] = {}
    errors: list[tuple[float, float]] = []
    for m in read_messages(log_path, ["sim_truth", "vehicle_state"]):
        key = round(m.message.stamp_s * 1e6)
        if m.topic == "sim_truth":
            truth[key] = m.message
        elif (t := truth.get(key)) is not None:
            errors.append((m.message.stamp_s, math.hypot(m.message.x_m - t.x_m, m.message.y_m - t.y_m)))
    return errors


def cone_position_errors(log_path: FsPath, *, max_range_m: float = 2.0) -> ConeErrors:
    """Each cone perception reported within ``max_range_m``: its distance to the nearest true cone.

    The report (in base_link at its capture stamp) is placed in the map
    through the true pose at that stamp (interpolated between the plant's
    ticks), so that only perception's error is measured, not the estimate's;
    the true cones are the course's (``sim_scene``), a lap that knocks none over.
    """
    from avapp.runlog import read_run_messages

    truth: list[tuple[float, float, float, float]] = []
    reports: list[Any] = []
    cones_xy = np.zeros((0, 2))
    for item in read_run_messages(log_path, topics={"sim_truth", "sim_scene", "cones"}):
        m = item.message
        if item.topic == "sim_truth":
            truth.append((m.stamp_s, m.x_m, m.y_m, m.yaw_rad))
        elif item.topic == "sim_scene":
            cones_xy = np.column_stack([m.cones_x_m, m.cones_y_m]).astype(np.float64)
        else:
            reports.append(m)
    if not truth or not len(cones_xy):
        raise ValueError(f"{log_path}: no sim_truth or no cones on the course: not a simulated cone run")
    t = np.array(truth)
    yaw = np.unwrap(t[:, 3])
    errors: list[float] = []
    ranges: list[float] = []
    bearings: list[float] = []
    range_errors: list[float] = []
    count = 0
    for report in reports:
        count += len(report.cones)
        if not report.cones or not t[0, 0] <= report.stamp_s <= t[-1, 0]:
            continue
        x = float(np.interp(report.stamp_s, t[:, 0], t[:, 1]))
        y = float(np.interp(report.stamp_s, t[:, 0], t[:, 2]))
        heading = float(np.interp(report.stamp_s, t[:, 0], yaw))
        c, s = math.cos(heading), math.sin(heading)
        for cone in report.cones:
            range_m = math.hypot(cone.x_m, cone.y_m)
            if not range_m <= max_range_m:
                continue
            mx, my = x + c * cone.x_m - s * cone.y_m, y + s * cone.x_m + c * cone.y_m
            distances = np.hypot(cones_xy[:, 0] - mx, cones_xy[:, 1] - my)
            nearest = int(np.argmin(distances))
            errors.append(float(distances[nearest]))
            ranges.append(range_m)
            # The true cone in base_link, for the signed errors.
            dx, dy = cones_xy[nearest, 0] - x, cones_xy[nearest, 1] - y
            tx, ty = c * dx + s * dy, -s * dx + c * dy
            bearings.append(math.remainder(math.atan2(cone.y_m, cone.x_m) - math.atan2(ty, tx), math.tau))
            range_errors.append(range_m - math.hypot(tx, ty))
    return ConeErrors(errors, ranges, count, bearings, range_errors)
