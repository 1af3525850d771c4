"""The app's configuration: typed defaults here, values in ``config.toml``.

Loading checks every key (see ``avapp.configload``); ``main`` turns a
``ConfigError`` into one line and exit code 2. ``--set section.key=value``
overrides one key after the file is read.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from avapp.configload import apply_override, build, parse_override, read_toml, setting
from avapp.errors import ConfigError
from avapp.pipeline.lateral import PurePursuitParams, SlidingModeParams
from avapp.pipeline.longitudinal import SpeedParams
from avapp.safety.gate import SafetyConfig
from avapp.vehicle import MODEL3, PROFILES, R2G, VehicleParams

DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / "config.toml"
CONTROLLERS = ("sliding", "pursuit")


@dataclass(frozen=True)
class AppConfig:
    vehicle: str = setting("r2g", choices=tuple(PROFILES))
    controller: str = setting("sliding", choices=CONTROLLERS)


@dataclass(frozen=True)
class TruthPerceptionConfig:
    camera_fov_deg: float = setting(120.0, unit="deg", above=0.0, max=360.0)
    max_range_m: float = setting(2.5, unit="m", above=0.0)
    noise_per_m: float = setting(0.02, unit="m/m", min=0.0)
    miss_probability: float = setting(0.05, unit="1", min=0.0, max=1.0)


@dataclass(frozen=True)
class TruthEstimatorConfig:
    position_noise_m: float = setting(0.001, unit="m", min=0.0)
    yaw_noise_rad: float = setting(0.001, unit="rad", min=0.0)
    velocity_noise_mps: float = setting(0.005, unit="m/s", min=0.0)
    yaw_rate_noise_radps: float = setting(0.005, unit="rad/s", min=0.0)


@dataclass(frozen=True)
class SimConfig:
    scenario: str = "cone-track"
    seed: int = setting(0, min=0)
    perception: str = setting("truth", choices=("truth",))
    estimator: str = setting("truth", choices=("truth", "odometry"))
    physics_substep_s: float = setting(0.0025, unit="s", above=0.0, max=0.01)
    truth_perception: TruthPerceptionConfig = field(default_factory=TruthPerceptionConfig)
    truth_estimator: TruthEstimatorConfig = field(default_factory=TruthEstimatorConfig)


@dataclass(frozen=True)
class DriversConfig:
    """The car's devices; the ``sim`` platform replaces each with its simulated twin."""

    motor: str = "vesc"
    servo: str = "vesc"
    serial_port: str = "/dev/ttyACM0"
    serial_baudrate: int = setting(115200, unit="baud", min=1)
    read_timeout_s: float = setting(0.05, unit="s", above=0.0, max=10.0)
    lockstep_read_timeout_s: float = setting(2.0, unit="s", above=0.0, max=60.0)


@dataclass(frozen=True)
class LoggingConfig:
    level: str = setting("info", choices=("debug", "info", "warning", "error"))
    status_line_hz: float = setting(2.0, unit="Hz", above=0.0, max=50.0)
    run_dir: str = "runs"


@dataclass(frozen=True)
class SlidingTuning:
    """Tunables of the sliding-mode law; geometry comes from the vehicle."""

    lookahead_m: float = setting(2.0, unit="m", above=0.0)
    a11: float = setting(2.0, min=0.0)
    a12: float = setting(0.2, min=0.0)
    a0: float = setting(1.0, min=0.0)
    boundary_layer: float = setting(0.4, unit="rad", above=0.0)
    gamma0: float = setting(2.0, unit="rad", min=0.0)
    feedforward: str = setting("kinematic", choices=("study", "kinematic"))
    min_speed_mps: float = setting(0.5, unit="m/s", above=0.0)
    heading_rate_filter_s: float = setting(0.05, unit="s", min=0.0)

    def params(self, vehicle: VehicleParams) -> SlidingModeParams:
        return SlidingModeParams(**asdict(self), wheelbase_m=vehicle.wheelbase_m, max_steer_rad=vehicle.max_steer_rad)


@dataclass(frozen=True)
class PursuitTuning:
    lookahead_m: float = setting(2.0, unit="m", above=0.0)
    lookahead_gain_s: float = setting(0.0, unit="s", min=0.0)

    def params(self, vehicle: VehicleParams) -> PurePursuitParams:
        return PurePursuitParams(**asdict(self), wheelbase_m=vehicle.wheelbase_m, max_steer_rad=vehicle.max_steer_rad)


@dataclass(frozen=True)
class ControlProfile:
    sliding: SlidingTuning = field(default_factory=SlidingTuning)
    pursuit: PursuitTuning = field(default_factory=PursuitTuning)
    speed: SpeedParams = field(default_factory=SpeedParams)


# The study's validation values (CARLA, Model 3): L = 2.0 m, a11 = 2,
# a12 = 0.2, a0 = 1, Phi = 0.4 rad, gamma0 = 2; gamma_p = 2.5 1/s gives 5 m/s.
MODEL3_CONTROL = ControlProfile(
    sliding=SlidingTuning(),
    pursuit=PursuitTuning(lookahead_m=4.0, lookahead_gain_s=0.0),
    speed=SpeedParams(
        gamma_p_per_s=2.5,
        lambda_mps=0.0,
        top_speed_mps=5.0,
        max_accel_mps2=2.0,
        max_decel_mps2=3.0,
        kp_duty_per_mps=0.05,
        ki_duty_per_m=0.02,
        kd_duty_per_mps2=0.0,
        feedforward_duty_per_mps=1.0 / MODEL3.no_load_speed_mps,
        max_duty=0.6,
        min_duty=-0.3,
        integral_limit_duty=0.2,
        lateral_accel_limit_mps2=0.0,
    ),
)
# r2g: lengths scaled by the wheelbase ratio (0.257 / 2.875 ~ 1/11) but kept
# above a few servo-resolution steps; dimensionless gains kept except the
# boundary layer: with Phi = 0.4 rad the 1:10 car's heading loop is too fast
# for its 6 rad/s servo and a 70 ms control stall starts a steering limit
# cycle (tests/sim/test_disturbance.py); Phi = 0.8 rad halves the loop gain.
R2G_CONTROL = ControlProfile(
    sliding=SlidingTuning(lookahead_m=0.25, boundary_layer=0.8, min_speed_mps=0.2),
    pursuit=PursuitTuning(lookahead_m=0.4, lookahead_gain_s=0.0),
    speed=SpeedParams(
        gamma_p_per_s=6.0,
        lambda_mps=0.0,
        top_speed_mps=1.5,
        max_accel_mps2=2.0,
        max_decel_mps2=3.0,
        kp_duty_per_mps=0.1,
        ki_duty_per_m=0.1,
        kd_duty_per_mps2=0.0,
        feedforward_duty_per_mps=1.0 / R2G.no_load_speed_mps,
        max_duty=0.6,
        min_duty=-0.3,
        integral_limit_duty=0.2,
        lateral_accel_limit_mps2=0.0,
    ),
)


@dataclass(frozen=True)
class Config:
    app: AppConfig = field(default_factory=AppConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    drivers: DriversConfig = field(default_factory=DriversConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    vehicle: dict[str, VehicleParams] = field(default_factory=lambda: dict(PROFILES))
    control: dict[str, ControlProfile] = field(default_factory=lambda: {"r2g": R2G_CONTROL, "model3": MODEL3_CONTROL})

    def vehicle_profile(self, name: str) -> tuple[VehicleParams, ControlProfile]:
        try:
            return self.vehicle[name], self.control[name]
        except KeyError:
            raise ConfigError(f"vehicle profile {name!r} needs both [vehicle.{name}] and [control.{name}]") from None


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Read ``path`` (default: the repository's config.toml) and apply ``--set`` overrides."""
    source = str(path if path is not None else DEFAULT_CONFIG_PATH)
    table: dict[str, Any] = read_toml(source)
    for text in overrides:
        parts, value = parse_override(text)
        apply_override(table, parts, value, source)
    config: Config = build(Config, table, None, key="", source=source)
    return config
