"""Pure single-track (bicycle) vehicle physics for the simulator.

Functions of the form ``f(x, u, dt, params)`` in the style of f1tenth_gym:
no state, no pymunk, no randomness, so they are testable on their own and
``avapp.sim.world`` only integrates the rigid body.

State (body frame ``base_link`` at the centre of gravity, REP 103):

==================  =======  ================================================
``vx_mps``          m/s      longitudinal velocity, + forward
``vy_mps``          m/s      lateral velocity, + left
``yaw_rate_radps``  rad/s    yaw rate, + counter-clockwise
``steer_angle_rad`` rad      front wheel angle, + left (actuator state)
``wheel_speed_mps`` m/s      rear wheel tread speed, + forward (actuator
                             state: the drive is stiff, so the car's load does
                             not slow the wheel; traction pulls the car)
==================  =======  ================================================

Inputs: steering command (rad) and a motor command ``(MotorMode, value)``.

Tyre model: linear in slip angle, each axle saturated at mu times its static
normal load (``m g l_r / L`` front, ``m g l_f / L`` rear). Slip angles are
measured in each wheel's frame,

    alpha_f = atan2(v_lat_f, max(|v_long_f|, v_blend)),
    alpha_r = atan2(vy - l_r r, max(|vx|, v_blend)),

where ``(v_long_f, v_lat_f)`` is the front axle velocity ``(vx, vy + l_f r)``
rotated by ``-delta``. Above ``v_blend`` this is exactly the textbook
``atan2(vy + l_f r, |vx|) - delta``; below it the slip fades to zero with the
velocity, so a parked car with the wheels turned is not pushed sideways.
The lateral force is ``Fy = -C alpha``: a left turn (delta > 0) gives
alpha_f < 0 and a leftward front force.

``v_blend`` comes from the parameters: below it the lateral velocity would
decay faster than ``1 / LATERAL_TIME_CONSTANT_MIN_S`` (the eigenvalue
``(C_f + C_r) / (m vx)`` grows without bound as vx -> 0), which an explicit
2-5 ms step cannot follow. ``v_blend = T_min (C_f + C_r) / m`` is ~0.32 m/s
for the R2-G and ~0.66 m/s for the Model 3.

Longitudinal: rear traction ``fx = clip(k (wheel_speed - vx), +-mu Fz_rear)``
with ``k = m / TRACTION_TIME_CONSTANT_S``: without saturation the car
follows the wheel speed with a 50 ms lag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from avapp.vehicle import VehicleParams

GRAVITY_MPS2 = 9.81
# Shortest lateral time constant the integrator must resolve (see docstring).
LATERAL_TIME_CONSTANT_MIN_S = 0.006
# Lag of the car's speed behind the wheel tread speed when traction holds.
TRACTION_TIME_CONSTANT_S = 0.05


class MotorMode(Enum):
    """VESC-like motor control modes; the meaning of the command value."""

    DUTY = "duty"  # duty cycle -1..1
    CURRENT = "current"  # motor current, A (negative = reverse torque)
    BRAKE = "brake"  # brake current, A (magnitude used)
    RPM = "rpm"  # electrical RPM target


@dataclass(frozen=True, slots=True)
class TireForces:
    """Axle forces, N, in each axle's wheel frame (front rotated by delta)."""

    fx_rear_n: float
    fy_front_n: float
    fy_rear_n: float


def _clip(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


def low_speed_blend_mps(params: VehicleParams) -> float:
    """Speed below which slip angles are computed with ``v_blend`` (m/s)."""
    stiffness_n_per_rad = params.cornering_stiffness_front_n_per_rad + params.cornering_stiffness_rear_n_per_rad
    return LATERAL_TIME_CONSTANT_MIN_S * stiffness_n_per_rad / params.mass_kg


def axle_loads_n(params: VehicleParams) -> tuple[float, float]:
    """Static normal loads (front, rear) in N from the CG position."""
    weight_n = params.mass_kg * GRAVITY_MPS2
    front_n = weight_n * params.cg_to_rear_m / params.wheelbase_m
    return front_n, weight_n - front_n


def steer_step(steer_angle_rad: float, steer_cmd_rad: float, dt_s: float, params: VehicleParams) -> float:
    """Advance the steering actuator by ``dt_s``.

    First-order lag (``steer_time_constant_s``, exact discretization so any
    step is stable) towards the command clipped to +-max_steer, with the
    change limited to ``max_steer_rate_radps * dt_s``. Non-finite commands
    count as 0 (straight).
    """
    if not math.isfinite(steer_cmd_rad):
        steer_cmd_rad = 0.0
    target_rad = _clip(steer_cmd_rad, params.max_steer_rad)
    lag_change_rad = (target_rad - steer_angle_rad) * -math.expm1(-dt_s / params.steer_time_constant_s)
    change_rad = _clip(lag_change_rad, params.max_steer_rate_radps * dt_s)
    return _clip(steer_angle_rad + change_rad, params.max_steer_rad)


def wheel_speed_step(
    wheel_speed_mps: float, mode: MotorMode, value: float, dt_s: float, params: VehicleParams
) -> float:
    """Advance the rear wheel tread speed (m/s) by ``dt_s`` under one motor command.

    - DUTY: first order (``motor_time_constant_s``) towards
      ``clip(duty, -1, 1) * no_load_speed_mps``.
    - CURRENT: ``dw/dt = motor_accel_mps2_per_a * I - drag_coeff_per_s * w``,
      limited to +-no_load_speed (back EMF).
    - BRAKE: decelerates towards 0 at ``max_brake_decel * |I| / max_brake_current``
      (current clipped to the maximum) plus drag; never crosses zero.
    - RPM: first order towards ``erpm / erpm_per_mps``, limited to +-no_load_speed.

    A non-finite value means DUTY 0.
    """
    if not math.isfinite(value):
        mode, value = MotorMode.DUTY, 0.0
    no_load_mps = params.no_load_speed_mps
    if mode is MotorMode.DUTY or mode is MotorMode.RPM:
        if mode is MotorMode.DUTY:
            target_mps = max(-1.0, min(1.0, value)) * no_load_mps
        else:
            target_mps = _clip(value / params.erpm_per_mps, no_load_mps)
        return wheel_speed_mps + (target_mps - wheel_speed_mps) * -math.expm1(-dt_s / params.motor_time_constant_s)
    if mode is MotorMode.CURRENT:
        accel_mps2 = params.motor_accel_mps2_per_a * value - params.drag_coeff_per_s * wheel_speed_mps
        return _clip(wheel_speed_mps + accel_mps2 * dt_s, no_load_mps)
    # BRAKE
    current_a = min(abs(value), params.max_brake_current_a)
    decel_mps2 = params.max_brake_decel_mps2 * current_a / params.max_brake_current_a + params.drag_coeff_per_s * abs(
        wheel_speed_mps
    )
    speed_mps = max(0.0, abs(wheel_speed_mps) - decel_mps2 * dt_s)
    return math.copysign(speed_mps, wheel_speed_mps)


def tire_forces(
    vx_mps: float,
    vy_mps: float,
    yaw_rate_radps: float,
    steer_angle_rad: float,
    wheel_speed_mps: float,
    params: VehicleParams,
) -> TireForces:
    """Axle forces for the body-frame velocity state (see module docstring).

    ``fy_front_n`` acts perpendicular to the front wheel (rotate by the
    steering angle to get body-frame components); ``fx_rear_n`` and
    ``fy_rear_n`` act along the body axes at the rear axle.
    """
    mu = params.tire_friction_coeff
    load_front_n, load_rear_n = axle_loads_n(params)
    v_blend_mps = low_speed_blend_mps(params)

    cos_d = math.cos(steer_angle_rad)
    sin_d = math.sin(steer_angle_rad)
    vy_front_mps = vy_mps + params.cg_to_front_m * yaw_rate_radps
    v_long_front_mps = vx_mps * cos_d + vy_front_mps * sin_d
    v_lat_front_mps = -vx_mps * sin_d + vy_front_mps * cos_d
    alpha_front_rad = math.atan2(v_lat_front_mps, max(abs(v_long_front_mps), v_blend_mps))
    fy_front_n = _clip(-params.cornering_stiffness_front_n_per_rad * alpha_front_rad, mu * load_front_n)

    vy_rear_mps = vy_mps - params.cg_to_rear_m * yaw_rate_radps
    alpha_rear_rad = math.atan2(vy_rear_mps, max(abs(vx_mps), v_blend_mps))
    fy_rear_n = _clip(-params.cornering_stiffness_rear_n_per_rad * alpha_rear_rad, mu * load_rear_n)

    traction_n_per_mps = params.mass_kg / TRACTION_TIME_CONSTANT_S
    fx_rear_n = _clip(traction_n_per_mps * (wheel_speed_mps - vx_mps), mu * load_rear_n)
    return TireForces(fx_rear_n=fx_rear_n, fy_front_n=fy_front_n, fy_rear_n=fy_rear_n)
