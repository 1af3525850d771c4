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
    cg_height_m: float = setting(unit="m", min=0.0, help="centre of gravity above the floor (load transfer)")
    track_width_m: float = setting(unit="m", above=0.0, help="between the left and right wheel centres")
    body_length_m: float = setting(unit="m", above=0.0, help="collision box length")
    body_width_m: float = setting(unit="m", above=0.0, help="collision box width")
    mass_kg: float = setting(unit="kg", above=0.0, help="total mass")
    yaw_inertia_kgm2: float = setting(unit="kg m^2", above=0.0, help="about the vertical axis through the CG")
    roll_stiffness_front_share: float = setting(
        unit="1", min=0.0, max=1.0, help="front axle's share of the lateral load transfer (roll stiffness)"
    )
    load_transfer_time_constant_s: float = setting(
        unit="s", above=0.0, help="lag of the load transfer behind the acceleration (suspension)"
    )
    cornering_stiffness_front_n_per_rad: float = setting(unit="N/rad", above=0.0, help="front axle, static load")
    cornering_stiffness_rear_n_per_rad: float = setting(unit="N/rad", above=0.0, help="rear axle, static load")
    longitudinal_stiffness_rear_n: float = setting(
        unit="N", above=0.0, help="rear axle, static load: force per unit slip ratio"
    )
    tire_friction_coeff: float = setting(unit="1", above=0.0, help="tyre-floor friction, lateral (peak)")
    tire_friction_long_coeff: float = setting(
        unit="1", above=0.0, help="tyre-floor friction, longitudinal (peak; the ellipse's other axis)"
    )
    tire_shape_factor: float = setting(
        unit="1", above=0.0, below=2.0, help="magic formula C: the sliding force is sin(C pi / 2) of the peak"
    )
    tire_curvature_factor: float = setting(unit="1", max=1.0, help="magic formula E: shape around the peak")
    tire_load_sensitivity: float = setting(
        unit="1", min=-1.0, max=0.0, help="relative change of friction per relative change of tyre load"
    )
    rolling_resistance_coeff: float = setting(unit="1", min=0.0, help="rolling resistance per N of load")
    drag_area_m2: float = setting(unit="m^2", min=0.0, help="aerodynamic drag coefficient x frontal area")
    max_steer_rad: float = setting(unit="rad", above=0.0, below=math.pi / 2, help="steering limit at the wheels")
    max_steer_rate_radps: float = setting(unit="rad/s", above=0.0, help="servo slew limit")
    steer_time_constant_s: float = setting(unit="s", above=0.0, help="servo lag")
    servo_update_hz: float = setting(
        unit="Hz", above=0.0, help="servo command frames per second: the position changes only at a frame"
    )
    servo_delay_s: float = setting(unit="s", min=0.0, help="from a frame to the servo acting on it")
    servo_deadband_rad: float = setting(
        unit="rad", min=0.0, help="the servo does not move while its error is within +- this"
    )
    no_load_speed_mps: float = setting(
        unit="m/s", above=0.0, help="tread speed at duty 1.0 with no load (fixes the motor's back-EMF constant)"
    )
    erpm_per_mps: float = setting(
        unit="ERPM/(m/s)",
        above=0.0,
        help="electrical RPM per m/s of tread: pole pairs x gear x 60 / (2 pi x wheel radius)",
    )
    wheel_radius_m: float = setting(unit="m", above=0.0, help="rolling radius of the tyres")
    drive_inertia_kgm2: float = setting(
        unit="kg m^2", above=0.0, help="driven wheels, differential and motor rotor, about the rear axle"
    )
    battery_voltage_v: float = setting(unit="V", above=0.0, help="open-circuit battery voltage")
    battery_resistance_ohm: float = setting(unit="ohm", min=0.0, help="battery and wiring internal resistance")
    motor_resistance_ohm: float = setting(unit="ohm", above=0.0, help="motor winding, terminal to terminal")
    max_motor_current_a: float = setting(unit="A", above=0.0, help="motor (phase) current limit")
    max_battery_current_a: float = setting(unit="A", above=0.0, help="battery current limit, drawn and regenerated")
    max_brake_current_a: float = setting(unit="A", above=0.0, help="largest brake current")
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
    def axle_grip_n(self) -> tuple[float, float]:
        """Front and rear axle friction limits (N): mu times the static axle load, the controller's tyre limit."""
        mu_g = self.tire_friction_coeff * 9.81
        return (
            mu_g * self.mass_kg * self.cg_to_rear_m / self.wheelbase_m,
            mu_g * self.mass_kg * self.cg_to_front_m / self.wheelbase_m,
        )

    @property
    def max_turn_curvature_per_m(self) -> float:
        """Kinematic curvature at full lock, tan(max_steer) / wheelbase (1/m)."""
        return math.tan(self.max_steer_rad) / self.wheelbase_m

    @property
    def motor_force_n_per_a(self) -> float:
        """Tread force per A of motor current, N/A; equal to the back-EMF per m/s of tread, V s/m.

        The back-EMF at ``no_load_speed_mps`` is the battery voltage (a motor's
        torque constant equals its back-EMF constant in SI units).
        """
        return self.battery_voltage_v / self.no_load_speed_mps

    @property
    def understeer_gradient_rad_per_mps2(self) -> float:
        """Linear-range understeer gradient K = m / L (lr / C_f - lf / C_r), rad per m/s^2 of lateral acceleration.

        Steady cornering needs ``delta = L / R + K a_y``: K > 0 understeers.
        """
        return (
            self.mass_kg
            / self.wheelbase_m
            * (
                self.cg_to_rear_m / self.cornering_stiffness_front_n_per_rad
                - self.cg_to_front_m / self.cornering_stiffness_rear_n_per_rad
            )
        )
