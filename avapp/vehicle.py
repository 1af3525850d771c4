"""Physical and actuator parameters of the cars avapp drives or simulates.

Everything is SI and every name carries its unit. The shipped profiles
(``R2G``, ``MODEL3``) are in ``avapp.profiles``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from avapp.configload import Settings, invalid, setting

_SUM_TOLERANCE_M = 1e-6


@dataclass(frozen=True, slots=True, kw_only=True)
class VehicleParams(Settings):
    """Parameters of a single-track (bicycle) car with rear drive.

    Lengths in m, masses in kg, angles in rad, speeds in m/s. The steering
    servo is commanded with a position in 0..1:
    ``position = servo_offset + servo_gain_per_rad * steer_angle_rad``.
    Every field is required: each profile chooses its own.
    """

    name: str = setting(help="profile name: the NAME of [vehicle.NAME]")
    wheelbase_m: float = setting(unit="m", above=0.0, help="front to rear axle")
    cg_to_front_m: float = setting(
        unit="m", above=0.0, help="centre of gravity to front axle (front + rear = wheelbase)"
    )
    cg_to_rear_m: float = setting(unit="m", above=0.0, help="centre of gravity to rear axle")
    track_width_m: float = setting(unit="m", above=0.0, help="between the left and right wheel centres")
    body_length_m: float = setting(unit="m", above=0.0, help="collision box length")
    body_width_m: float = setting(unit="m", above=0.0, help="collision box width")
    mass_kg: float = setting(unit="kg", above=0.0, help="total mass")
    yaw_inertia_kgm2: float = setting(unit="kg m^2", above=0.0, help="about the vertical axis through the CG")
    cornering_stiffness_front_n_per_rad: float = setting(unit="N/rad", above=0.0, help="front axle")
    cornering_stiffness_rear_n_per_rad: float = setting(unit="N/rad", above=0.0, help="rear axle")
    tire_friction_coeff: float = setting(unit="1", above=0.0, help="tyre-floor friction")
    max_steer_rad: float = setting(unit="rad", above=0.0, below=math.pi / 2, help="steering limit at the wheels")
    max_steer_rate_radps: float = setting(unit="rad/s", above=0.0, help="servo slew limit")
    steer_time_constant_s: float = setting(unit="s", above=0.0, help="servo lag")
    no_load_speed_mps: float = setting(unit="m/s", above=0.0, help="tread speed at duty 1.0")
    motor_time_constant_s: float = setting(unit="s", above=0.0, help="speed response to a duty step")
    erpm_per_mps: float = setting(
        unit="ERPM/(m/s)",
        above=0.0,
        help="electrical RPM per m/s of tread: pole pairs x gear x 60 / (2 pi x wheel radius)",
    )
    motor_accel_mps2_per_a: float = setting(unit="m/s^2/A", above=0.0, help="acceleration per A in current mode")
    max_brake_decel_mps2: float = setting(unit="m/s^2", above=0.0, help="deceleration at max_brake_current_a")
    max_brake_current_a: float = setting(unit="A", above=0.0, help="largest brake current")
    drag_coeff_per_s: float = setting(unit="1/s", above=0.0, help="linear drag on the wheel speed")
    servo_offset: float = setting(unit="1", min=0.0, max=1.0, help="servo position for straight ahead")
    servo_gain_per_rad: float = setting(
        unit="1/rad", help="servo position per rad of steering; the sign follows how the servo is mounted"
    )

    def validate(self) -> None:
        """Raise ``FieldError`` naming the field if the geometry or the servo mapping is inconsistent."""
        axle_sum_m = self.cg_to_front_m + self.cg_to_rear_m
        if abs(axle_sum_m - self.wheelbase_m) > _SUM_TOLERANCE_M:
            raise invalid(
                self,
                "wheelbase_m",
                f"must equal cg_to_front_m + cg_to_rear_m ({axle_sum_m}), got {self.wheelbase_m}",
            )
        if self.servo_gain_per_rad == 0.0:
            raise invalid(self, "servo_gain_per_rad", "must not be 0")
        for angle_rad in (-self.max_steer_rad, self.max_steer_rad):
            position = self.servo_offset + self.servo_gain_per_rad * angle_rad
            if not 0.0 <= position <= 1.0:
                raise invalid(
                    self,
                    "servo_gain_per_rad",
                    f"maps steer {angle_rad:+.3f} rad to servo position {position:.3f}, outside [0, 1]",
                )

    @property
    def max_turn_curvature_per_m(self) -> float:
        """Kinematic curvature at full lock, tan(max_steer) / wheelbase (1/m)."""
        return math.tan(self.max_steer_rad) / self.wheelbase_m
