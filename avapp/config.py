"""The app's configuration: typed defaults, optionally a TOML file on top, then ``--set`` overrides.

``Config()`` is the whole default configuration: the sections below plus the
vehicle and control profiles of ``avapp.profiles``. No file is needed to run;
``config.toml`` in the repository is rendered from these defaults
(``python -m avapp.config > config.toml``) and shows every key with its unit
and meaning. Loading checks every key (see ``avapp.configload``); ``main``
turns a ``ConfigError`` into one line and exit code 2.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

from avapp.configload import Settings, apply_overrides, build, invalid, read_toml, render_toml, section, setting
from avapp.drivers.cameras import CamerasConfig
from avapp.drivers.gamepad import GamepadSettings
from avapp.errors import ConfigError
from avapp.pipeline.cone_path import ConePathConfig
from avapp.pipeline.detector import DetectorConfig
from avapp.pipeline.localization import LocalizationConfig
from avapp.pipeline.prediction import PredictionConfig
from avapp.pipeline.stereo import StereoConfig
from avapp.profiles import CONTROL_PROFILES, PROFILES, SECTION_NOTES
from avapp.profiles import ControlProfile as ControlProfile  # re-exported: the type of Config.control
from avapp.safety.degraded import DegradedConfig
from avapp.safety.gate import SafetyConfig
from avapp.safety.liveness import LivenessConfig
from avapp.safety.watchdog import WatchdogConfig
from avapp.vehicle import VehicleParams
from avapp.view.config import ViewConfig

CONTROLLERS = ("sliding", "pursuit")


@dataclass(frozen=True, kw_only=True)
class AppConfig(Settings):
    vehicle: str = setting(
        "r2g",
        choices=tuple(PROFILES),
        help="vehicle profile driven on the car: a [vehicle.NAME] and [control.NAME] pair",
    )
    controller: str = setting(
        "sliding",
        choices=CONTROLLERS,
        help='lateral controller: "sliding" (the study\'s law) or "pursuit" (baseline)',
    )
    course: str = setting(
        "none",
        help='the car\'s course file (avapp/course.py: start, route, cone map); "none": the car has no mission',
    )


@dataclass(frozen=True, kw_only=True)
class TruthPerceptionConfig(Settings):
    camera_fov_deg: float = setting(
        120.0,
        unit="deg",
        above=0.0,
        max=360.0,
        help="horizontal field of view of each of the four cameras (ELP 1 MP: 120)",
    )
    max_range_m: float = setting(2.5, unit="m", above=0.0, help="farthest cone reported")
    noise_per_m: float = setting(
        0.02,
        unit="m/m",
        min=0.0,
        help="position noise (std) per m of distance, like inverse perspective projection",
    )
    miss_probability: float = setting(
        0.05, unit="1", min=0.0, max=1.0, help="chance that a visible cone is missed in one cycle"
    )


@dataclass(frozen=True, kw_only=True)
class TruthEstimatorConfig(Settings):
    position_noise_m: float = setting(0.001, unit="m", min=0.0, help="std of the x and y noise")
    yaw_noise_rad: float = setting(0.001, unit="rad", min=0.0, help="std of the heading noise")
    velocity_noise_mps: float = setting(0.005, unit="m/s", min=0.0, help="std of the body-velocity noise")
    yaw_rate_noise_radps: float = setting(0.005, unit="rad/s", min=0.0, help="std of the yaw-rate noise")


@dataclass(frozen=True, kw_only=True)
class SimCamerasConfig(Settings):
    enabled: bool = setting(False, help="render the rig's stereo cameras (costly: off unless the run needs images)")
    render_width_px: int = setting(640, unit="px", min=16, max=4096, help="width each eye is rendered at (K scaled)")
    render_height_px: int = setting(360, unit="px", min=16, max=4096, help="height each eye is rendered at")
    render_workers: int = setting(2, min=0, max=16, help="processes rendering the eyes (0: in the app's process)")


TIMING_PROFILES = ("realistic", "ideal")


@dataclass(frozen=True, kw_only=True)
class SimTimingConfig(Settings):
    profile: str = setting(
        "realistic",
        choices=TIMING_PROFILES,
        help='"realistic": the latencies and quantisation below; "ideal": every sensor delivers at once, exactly',
    )
    state_latency_s: float = setting(
        0.06,
        unit="s",
        min=0.0,
        max=1.0,
        help="the truth estimator's state, capture to delivery: the camera's latency (a pose from the cones)",
    )
    camera_latency_s: float = setting(
        0.06,
        unit="s",
        min=0.0,
        max=1.0,
        help="the rendered cameras: a frame read now was exposed this long ago (USB capture and transfer)",
    )
    cones_latency_s: float = setting(
        0.08,
        unit="s",
        min=0.0,
        max=1.0,
        help="truth perception's cones, capture to delivery: camera (60 ms) plus detection",
    )
    telemetry_latency_s: float = setting(
        0.004,
        unit="s",
        min=0.0,
        max=0.1,
        help="VESC telemetry, sample to reply: the serial round trip of COMM_GET_VALUES",
    )
    quantise_telemetry: bool = setting(
        True,
        help="report ERPM, duty and currents in the VESC's integer units (ERPM 1, duty 1/1000, current 1/100 A)",
    )

    def latency_s(self, name: str) -> float:
        """A latency by its field name, zero in the ideal profile."""
        return 0.0 if self.profile == "ideal" else float(getattr(self, name))

    @property
    def quantised(self) -> bool:
        return self.profile != "ideal" and self.quantise_telemetry


@dataclass(frozen=True, kw_only=True)
class SimConfig(Settings):
    scenario: str = setting(
        "cone-track", help="scenario run by --sim without --scenario (python -m avapp --list-scenarios)"
    )
    seed: int = setting(0, min=0, help="seed of every random source (sensor noise); same seed, same run with --fast")
    perception: str = setting(
        "camera",
        choices=("camera", "truth"),
        help='cone source: "camera" = the rendered cameras through the detector ([detector]) onto the floor, as on'
        ' the car (renders every eye: slow); "truth" = simulator ground truth seen through camera-like limits (fast'
        " runs and tests)",
    )
    estimator: str = setting(
        "auto",
        choices=("auto", "truth", "odometry", "ekf"),
        help='state source: "auto" = "ekf" on camera perception, "truth" on truth perception;'
        ' "truth" = simulator ground truth with white noise,'
        ' "odometry" = dead reckoning from ERPM and steering (drifts),'
        ' "ekf" = wheel speed, steering and cones against the course\'s cone map (avapp/pipeline/localization.py)',
    )
    driver: str = setting(
        "hands_off",
        choices=("hands_off", "route", "inattentive", "adversarial"),
        help='the scripted driver at the sim gamepad: "hands_off" arms and lets the system drive,'
        ' "route" drives the route itself, "inattentive" lets go now and then, "adversarial" aims at obstacles',
    )
    driver_mode: str = setting(
        "assist",
        choices=("assist", "auto", "manual"),
        help="the mode the scripted driver selects after arming (auto: the driver holds the deadman)",
    )
    driver_rearm_s: float = setting(
        2.0,
        unit="s",
        above=0.0,
        help="the scripted driver presses arm (and the mode) again this often: a disarmed car is re-armed",
    )
    physics_substep_s: float = setting(
        0.0025,
        unit="s",
        above=0.0,
        max=0.01,
        help="physics integration step (the plant runs at 100 Hz in substeps)",
    )
    truth_perception: TruthPerceptionConfig = field(
        default_factory=TruthPerceptionConfig,
        metadata=section('the "truth" cone source: what the simulated cameras see'),
    )
    truth_estimator: TruthEstimatorConfig = field(
        default_factory=TruthEstimatorConfig,
        metadata=section('the "truth" state source: the noise on the ground truth'),
    )
    cameras: SimCamerasConfig = field(
        default_factory=SimCamerasConfig,
        metadata=section("the rig's stereo cameras rendered from the world (avapp/sim/render.py)"),
    )
    timing: SimTimingConfig = field(
        default_factory=SimTimingConfig,
        metadata=section("sensor timing: each source samples the truth at capture, delivers after its latency"),
    )

    @property
    def state_source(self) -> str:
        """The estimator that runs: ``estimator``, with "auto" resolved from the cone source.

        On the cameras the car drives on its own estimate, as on the car; on
        truth perception, on the truth (the fast path of tests and sweeps).
        """
        if self.estimator != "auto":
            return self.estimator
        return "ekf" if self.perception == "camera" else "truth"


@dataclass(frozen=True, kw_only=True)
class DriversConfig(Settings):
    """The car's devices; the ``sim`` platform replaces each with its simulated twin."""

    motor: str = setting("vesc", help="motor controller driver")
    servo: str = setting("vesc", help="steering servo driver (the VESC's servo output)")
    serial_port: str = setting("/dev/ttyACM0", help="the VESC's USB serial link, shared by motor and servo")
    serial_baudrate: int = setting(115200, unit="baud", min=1, help="speed of the serial link")
    read_timeout_s: float = setting(
        0.05,
        unit="s",
        above=0.0,
        max=10.0,
        help="a device reading not back within this is a device fault (the gate stops the car)",
    )
    lockstep_read_timeout_s: float = setting(
        2.0,
        unit="s",
        above=0.0,
        max=60.0,
        help="of wall time, the same bound in --fast runs (a hung call holds virtual time)",
    )
    camera_rate_hz: float = setting(10.0, unit="Hz", above=0.0, max=60.0, help="frames read from each stereo camera")
    camera_start_timeout_s: float = setting(
        10.0,
        unit="s",
        above=0.0,
        max=60.0,
        help="of wall time, the longest wait for a camera's first frame (a USB camera streams only after its"
        " start-up; the simulator's render workers start with the first frame); later frames: the read timeout",
    )
    camera_jpeg_quality: int = setting(80, unit="1", min=1, max=100, help="JPEG quality of the frames in the run log")
    vesc_timeout_s: float = setting(
        0.09,
        unit="s",
        min=0.0,
        max=10.0,
        help="the VESC firmware's command timeout (timeout_msec) as set on the car: set 90 ms in VESC Tool, the"
        " loop guard's deadline, so that a killed process's car brakes within 100 ms (the firmware's default is"
        " 1000 ms: 1.5 m of blind driving at 1.5 m/s); the sim VESC applies it; 0 = off",
    )
    vesc_timeout_brake_current_a: float = setting(
        5.0,
        unit="A",
        min=0.0,
        max=100.0,
        help="the brake current the VESC applies on that timeout (timeout_brake_current, set 5 A in VESC Tool;"
        " the firmware's default 0 A coasts on)",
    )
    vesc_low_battery_v: float = setting(
        9.9,
        unit="V",
        min=0.0,
        help="VESC input voltage below which the battery counts as low, a motor fault (3-cell LiPo: 3.3 V a cell)",
    )
    vesc_max_fet_temp_c: float = setting(
        80.0,
        unit="degC",
        help="VESC MOSFET temperature above which the motor counts as faulted (the firmware derates from 85)",
    )
    vesc_max_motor_temp_c: float = setting(
        80.0,
        unit="degC",
        help="motor temperature above which the motor counts as faulted (the firmware derates from 85)",
    )


@dataclass(frozen=True, kw_only=True)
class LoggingConfig(Settings):
    level: str = setting("info", choices=("debug", "info", "warning", "error"), help="debug, info, warning or error")
    status_line_hz: float = setting(
        2.0, unit="Hz", above=0.0, max=50.0, help="refresh rate of the one-line status on a terminal"
    )
    run_dir: str = setting(
        "runs", help="each run without --out writes RUN_DIR/<scenario>-<UTC time>/ (log.mcap, summary.json, ...)"
    )
    max_file_mb: float = setting(
        0.0, unit="MB", min=0.0, help="start a new log file (log.1.mcap, ...) once the current one is this big; 0 = no"
    )
    max_file_age_s: float = setting(
        0.0, unit="s", min=0.0, help="start a new log file once the current one holds this long of the run; 0 = never"
    )
    max_total_mb: float = setting(
        0.0,
        unit="MB",
        min=0.0,
        help="cap on the run's log files together: past it the oldest after the first are deleted; 0 = none",
    )
    camera_log_hz: float = setting(
        0.0, unit="Hz", min=0.0, help="each camera's frames (JPEG) into the log at most this often; 0 = every frame"
    )


_VEHICLE_HELP = """vehicle profiles
Servo: position (0..1) = servo_offset + servo_gain_per_rad * steer angle."""

_CONTROL_HELP = """control, per vehicle profile
Sliding mode (eq. 5.2-5.3): delta = -gamma sat((psi - psi_d) / Phi) + feed-forward,
gamma = a11 |beta| + a12 |r| / v + a0 |beta| |r| + gamma0 / 2.
Speed (eq. 5.4): v_d = gamma_p * rho + lambda, rho = distance to the look-ahead point."""


@dataclass(frozen=True, kw_only=True)
class Config(Settings):
    app: AppConfig = field(default_factory=AppConfig, metadata=section("what the car drives and how it steers"))
    sim: SimConfig = field(default_factory=SimConfig, metadata=section("the simulator (--sim)"))
    drivers: DriversConfig = field(
        default_factory=DriversConfig,
        metadata=section("the car's devices; --sim replaces each with its simulated twin"),
    )
    safety: SafetyConfig = field(
        default_factory=SafetyConfig, metadata=section("the safety gate between the controller and the actuators")
    )
    localization: LocalizationConfig = field(
        default_factory=LocalizationConfig,
        metadata=section('the "ekf" estimator: pose and velocities from wheel speed, steering and cones'),
    )
    cone_path: ConePathConfig = field(
        default_factory=ConePathConfig,
        metadata=section('the path from the cones: the centre line between the rows (scenario route = "cones")'),
    )
    prediction: PredictionConfig = field(
        default_factory=PredictionConfig,
        metadata=section("latency compensation: the controller steers the state predicted to when its command acts"),
    )
    liveness: LivenessConfig = field(
        default_factory=LivenessConfig,
        metadata=section("the loop guard: a thread outside the event loop brakes when the control loop stalls"),
    )
    watchdog: WatchdogConfig = field(
        default_factory=WatchdogConfig,
        metadata=section("the collision watchdog: every command's swept footprint against the known obstacles"),
    )
    degraded: DegradedConfig = field(
        default_factory=DegradedConfig,
        metadata=section("degraded modes: a camera or the cones lost cap the speed and blind the floor (hazard H10)"),
    )
    gamepad: GamepadSettings = field(default_factory=GamepadSettings, metadata=section("the driver's pad and modes"))
    cameras: CamerasConfig = field(default_factory=CamerasConfig, metadata=section("the car's stereo cameras"))
    detector: DetectorConfig = field(default_factory=DetectorConfig, metadata=section("cone detection in the images"))
    stereo: StereoConfig = field(default_factory=StereoConfig, metadata=section("stereo obstacles: what is not a cone"))
    logging: LoggingConfig = field(default_factory=LoggingConfig, metadata=section("logs and run outputs"))
    view: ViewConfig = field(default_factory=ViewConfig, metadata=section("the top view and the live view"))
    vehicle: dict[str, VehicleParams] = field(default_factory=lambda: dict(PROFILES), metadata=section(_VEHICLE_HELP))
    control: dict[str, ControlProfile] = field(
        default_factory=lambda: dict(CONTROL_PROFILES), metadata=section(_CONTROL_HELP)
    )

    def validate(self) -> None:
        """Each vehicle profile carries the name of its table."""
        for name, vehicle in self.vehicle.items():
            if vehicle.name != name:
                raise invalid(
                    self, f"vehicle.{name}.name", f"must be {name!r} (the profile's table), got {vehicle.name!r}"
                )

    def vehicle_profile(self, name: str) -> tuple[VehicleParams, ControlProfile]:
        try:
            return self.vehicle[name], self.control[name]
        except KeyError:
            raise ConfigError(f"vehicle profile {name!r} needs both [vehicle.{name}] and [control.{name}]") from None


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """The typed defaults, with the TOML file ``path`` (if given) on top, then each ``--set`` override.

    Errors are one line naming their source: the file for what it holds,
    ``--set TEXT`` for an override.
    """
    config = Config()
    if path is not None:
        source = str(path)
        config = build(Config, read_toml(source), None, key="", source=source)
    result: Config = apply_overrides(config, overrides)
    return result


_PREAMBLE = """\
avapp configuration: every key with its default, unit and meaning. Rendered
from the typed defaults (avapp/config.py, avapp/profiles.py) by
`python -m avapp.config > config.toml`: change a default there, then
regenerate. avapp runs on these defaults without any file; to change values,
pass a file with --config PATH (every key is optional: a missing key keeps
its default) or one key with --set section.key=value. An unknown key, a wrong
type or an out-of-range value stops start-up with one line naming the key.
Units: SI; angles in rad unless the name says deg; "1" means dimensionless."""


def render_default_config() -> str:
    """The text of ``config.toml``: every section and key of ``Config()`` with its unit and help."""
    return render_toml(Config(), preamble=_PREAMBLE, notes=SECTION_NOTES)


if __name__ == "__main__":
    sys.stdout.write(render_default_config())
