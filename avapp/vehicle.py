"""Physical and actuator parameters of the cars avapp drives or simulates.

Everything is SI and every name carries its unit. Two typed-default profiles
ship: ``R2G`` (the study's 1:10 R2-G touring car) and ``MODEL3`` (the Tesla
Model 3 the study drove in CARLA). ``PROFILES`` maps the config/scenario name
to the profile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from avapp.errors import ConfigError

_SUM_TOLERANCE_M = 1e-6


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Parameters of a single-track (bicycle) car with rear drive.

    Lengths in m, masses in kg, angles in rad, speeds in m/s. The steering
    servo is commanded with a position in 0..1:
    ``position = servo_offset + servo_gain_per_rad * steer_angle_rad``.
    """

    name: str
    wheelbase_m: float
    cg_to_front_m: float
    cg_to_rear_m: float
    track_width_m: float
    body_length_m: float
    body_width_m: float
    mass_kg: float
    yaw_inertia_kgm2: float
    cornering_stiffness_front_n_per_rad: float
    cornering_stiffness_rear_n_per_rad: float
    tire_friction_coeff: float
    max_steer_rad: float
    max_steer_rate_radps: float
    steer_time_constant_s: float
    no_load_speed_mps: float
    motor_time_constant_s: float
    erpm_per_mps: float
    motor_accel_mps2_per_a: float
    max_brake_decel_mps2: float
    max_brake_current_a: float
    drag_coeff_per_s: float
    servo_offset: float
    servo_gain_per_rad: float

    def validate(self) -> None:
        """Raise ``ConfigError`` (one line naming the field) if inconsistent."""
        where = f"vehicle '{self.name}'"
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "name":
                if not isinstance(value, str) or not value:
                    raise ConfigError(f"{where}: key 'name' must be a non-empty string")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{where}: key '{f.name}' must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ConfigError(f"{where}: key '{f.name}' must be finite, got {value!r}")
            # Offset may be 0 and the gain's sign depends on how the servo is
            # mounted; everything else is a strictly positive magnitude.
            if f.name not in ("servo_offset", "servo_gain_per_rad") and value <= 0.0:
                raise ConfigError(f"{where}: key '{f.name}' must be > 0, got {value!r}")
        axle_sum_m = self.cg_to_front_m + self.cg_to_rear_m
        if abs(axle_sum_m - self.wheelbase_m) > _SUM_TOLERANCE_M:
            raise ConfigError(
                f"{where}: key 'wheelbase_m' ({self.wheelbase_m}) must equal "
                f"cg_to_front_m + cg_to_rear_m ({axle_sum_m})"
            )
        if self.max_steer_rad >= math.pi / 2:
            raise ConfigError(f"{where}: key 'max_steer_rad' must be < pi/2, got {self.max_steer_rad}")
        if self.servo_gain_per_rad == 0.0:
            raise ConfigError(f"{where}: key 'servo_gain_per_rad' must not be 0")
        if not 0.0 <= self.servo_offset <= 1.0:
            raise ConfigError(f"{where}: key 'servo_offset' must be in [0, 1], got {self.servo_offset}")
        for angle_rad in (-self.max_steer_rad, self.max_steer_rad):
            position = self.servo_offset + self.servo_gain_per_rad * angle_rad
            if not 0.0 <= position <= 1.0:
                raise ConfigError(
                    f"{where}: key 'servo_gain_per_rad' maps steer {angle_rad:+.3f} rad "
                    f"to servo position {position:.3f}, outside [0, 1]"
                )

    @property
    def max_turn_curvature_per_m(self) -> float:
        """Kinematic curvature at full lock, tan(max_steer) / wheelbase (1/m)."""
        return math.tan(self.max_steer_rad) / self.wheelbase_m


def _erpm_per_mps(*, pole_pairs: int, gear_ratio: float, wheel_radius_m: float) -> float:
    """Electrical RPM per m/s of tread speed: pole pairs x gear x 60 / (2 pi r)."""
    return pole_pairs * gear_ratio * 60.0 / (2.0 * math.pi * wheel_radius_m)


# R2-G 1:10 touring car kit with the front drive disconnected (rear drive).
# Geometry from the kit: wheelbase 257 mm, track 170 mm, body 430 x 190 mm;
# the LiPos and the Jetson put the CG slightly behind mid-wheelbase.
# Cornering stiffness: f1tenth_gym's 1:10 car uses C_S = 4.718 (front) and
# 5.4562 (rear) per unit of mu * normal load with mu = 1.0489; with our static
# loads (9.3 N front, 10.3 N rear) that gives ~46 and ~59 N/rad per axle.
# Yaw inertia: a 0.43 x 0.19 m box of 2 kg has 0.037 kg m^2; mass is
# concentrated near the centre, so 0.03.
# Motor: Maxon EC-4pole 30 (2 pole pairs) on a 3S pack runs ~7500 rpm
# unloaded; with a 3.2:1 reduction and 32 mm wheel radius that is ~8 m/s.
# Torque constant ~20 mNm/A -> 2 N per A at the tread -> ~1 m/s^2 per A.
R2G = VehicleParams(
    name="r2g",
    wheelbase_m=0.257,
    cg_to_front_m=0.135,
    cg_to_rear_m=0.122,
    track_width_m=0.17,
    body_length_m=0.43,
    body_width_m=0.19,
    mass_kg=2.0,
    yaw_inertia_kgm2=0.03,
    cornering_stiffness_front_n_per_rad=46.0,
    cornering_stiffness_rear_n_per_rad=59.0,
    tire_friction_coeff=1.0,
    max_steer_rad=math.radians(35.0),
    max_steer_rate_radps=6.0,
    steer_time_constant_s=0.05,
    no_load_speed_mps=8.0,
    motor_time_constant_s=0.15,
    erpm_per_mps=_erpm_per_mps(pole_pairs=2, gear_ratio=3.2, wheel_radius_m=0.032),
    motor_accel_mps2_per_a=1.0,
    max_brake_decel_mps2=4.0,
    max_brake_current_a=20.0,
    drag_coeff_per_s=0.5,
    servo_offset=0.5,
    servo_gain_per_rad=0.65,
)

# Tesla Model 3 RWD: wheelbase 2.875 m, 4.69 x 1.85 m, ~1850 kg with 47/53
# front/rear weight split, yaw inertia ~3000 kg m^2. Cornering stiffness
# ~1e5 N/rad per axle (rear a bit stiffer: mild understeer). Drive: 3 pole
# pairs, 9.03:1 reduction, 0.334 m tyre radius. The no-load speed only sets
# the duty scale (5 m/s at duty 0.125), so it is well above the study's
# 5 m/s test speed.
MODEL3 = VehicleParams(
    name="model3",
    wheelbase_m=2.875,
    cg_to_front_m=1.524,
    cg_to_rear_m=1.351,
    track_width_m=1.58,
    body_length_m=4.69,
    body_width_m=1.85,
    mass_kg=1850.0,
    yaw_inertia_kgm2=3000.0,
    cornering_stiffness_front_n_per_rad=95_000.0,
    cornering_stiffness_rear_n_per_rad=110_000.0,
    tire_friction_coeff=0.9,
    max_steer_rad=0.6,
    max_steer_rate_radps=1.0,
    steer_time_constant_s=0.1,
    no_load_speed_mps=40.0,
    motor_time_constant_s=2.0,
    erpm_per_mps=_erpm_per_mps(pole_pairs=3, gear_ratio=9.03, wheel_radius_m=0.334),
    motor_accel_mps2_per_a=0.01,
    max_brake_decel_mps2=8.0,
    max_brake_current_a=400.0,
    drag_coeff_per_s=0.02,
    servo_offset=0.5,
    servo_gain_per_rad=0.6,
)

PROFILES: dict[str, VehicleParams] = {"r2g": R2G, "model3": MODEL3}
