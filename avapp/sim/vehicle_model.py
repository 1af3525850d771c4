"""Pure single-track (bicycle) vehicle physics for the simulator.

Functions of the form ``f(x, u, params)``: no state, no pymunk, no
randomness, so they are testable on their own; ``avapp.sim.world`` holds the
states and integrates them.

State (body frame ``base_link`` at the centre of gravity, REP 103):

==================  =======  ================================================
``vx_mps``          m/s      longitudinal velocity, + forward
``vy_mps``          m/s      lateral velocity, + left
``yaw_rate_radps``  rad/s    yaw rate, + counter-clockwise
``steer_angle_rad`` rad      front wheel angle, + left (servo state)
``wheel_speed_mps`` m/s      rear (driven) wheel tread speed, omega x R, with
                             the drive's inertia: the motor torque and the
                             tyre's longitudinal force act on it
==================  =======  ================================================

Tyres (``tire_forces``): one magic-formula curve per axle on the combined
slip, the "normalised slip" form of the friction ellipse. With the
theoretical slips ``kappa = (w - vx) / |v|`` (rear only: the front wheels
roll freely) and ``tan(alpha) = v_lat / |v_long|`` of each axle, the force
the initial stiffnesses would ask for, in units of the axle's friction,

    s_x = C_kappa kappa / (mu_x Fz),   s_y = C_alpha tan(alpha) / (mu_y Fz),
    lambda = hypot(s_x, s_y),

is mapped through ``g(lambda) = sin(C atan(B lambda - E (B lambda -
atan(B lambda))))`` with ``B = 1 / C`` (slope 1 at the origin, peak 1), and
each component keeps its share: ``Fx = C_kappa kappa g / lambda``, ``Fy =
-C_alpha tan(alpha) g / lambda``, so ``(Fx / mu_x Fz)^2 + (Fy / mu_y Fz)^2
= g^2 <= 1``. Driving or braking hard takes cornering force away, and the
linear range is the old linear tyre.

The normal loads follow the acceleration with the suspension's lag:
longitudinal transfer ``m a_x h / L`` between the axles, lateral transfer
``m a_y h / t`` split by the roll stiffness between the axles, and each
axle's two tyres lose friction with load (``tire_load_sensitivity``):
``mu_i = mu (1 + p (Fz_i - Fz0) / Fz0)``, so an axle that carries more of the
transfer grips less. Rolling resistance ``c_rr Fz`` at each axle and
aerodynamic drag ``rho Cd A v^2 / 2`` at the CG.

Slip at low speed: every slip is divided by ``max(|v_long|, v_blend)``.
Below ``v_blend`` the lateral velocity would decay faster than
``1 / LATERAL_TIME_CONSTANT_MIN_S`` (the eigenvalue ``(C_f + C_r) / (m vx)``
grows without bound as vx -> 0), which the rigid body's explicit step cannot
follow; ``v_blend = T_min (C_f + C_r) / m`` is ~0.32 m/s for the R2-G and
~0.56 m/s for the Model 3. A parked car with the wheels turned is not pushed.

Motor (``motor_current``): a brushless DC motor on a VESC as a DC-equivalent
machine with its electrical transient neglected (L / R is well under a
millisecond). The back-EMF is ``k w`` with ``k = battery_voltage_v /
no_load_speed_mps`` (V per m/s of tread, equal to the tread force per A).
DUTY applies ``d x V_batt`` to the winding: ``i = (d V_oc - k w) / (R_m + R_b
d^2)`` (the battery sags by ``R_b i_batt``, ``i_batt = d i``), then the
VESC's motor and battery current limits; below the VESC's minimum duty the
bridge is off and the motor coasts. CURRENT regulates the current (within
what the voltage can drive), BRAKE a current against the rotation that
fades to 0 at standstill (it never reverses), RPM a proportional speed
loop on the current. The wheel (``wheel_step``) is stepped implicitly
(linearised backward Euler): its time constant against the tyre is well
under a millisecond, far shorter than the step.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from enum import Enum

from avapp.vehicle import VehicleParams

GRAVITY_MPS2 = 9.81
AIR_DENSITY_KGPM3 = 1.2
# Shortest lateral time constant the integrator must resolve (see docstring).
LATERAL_TIME_CONSTANT_MIN_S = 0.006
# Rolling resistance fades in over this speed, so a parked car is not pushed.
ROLLING_RAMP_MPS = 0.05
# The VESC's l_min_duty: below it the bridge is off (the motor coasts).
VESC_MIN_DUTY = 0.005
# Brake current fades to 0 below this share of the no-load speed (no reversing).
BRAKE_FADE_SHARE = 0.005
# RPM mode: the full motor current at this share of the no-load speed in error.
RPM_FULL_CURRENT_SHARE = 0.05


class MotorMode(Enum):
    """VESC-like motor control modes; the meaning of the command value."""

    DUTY = "duty"  # duty cycle -1..1
    CURRENT = "current"  # motor current, A (negative = reverse torque)
    BRAKE = "brake"  # brake current, A (magnitude used)
    RPM = "rpm"  # electrical RPM target


@dataclass(frozen=True, slots=True)
class TireForces:
    """Axle forces, N, in each axle's wheel frame (front rotated by delta).

    ``dfx_rear_dw`` is the rear force's slope against the wheel speed,
    N per m/s (the secant at the current slip), for the implicit wheel step.
    ``fx_front_n`` is the front's rolling resistance.
    """

    fx_rear_n: float
    fy_front_n: float
    fy_rear_n: float
    fx_front_n: float = 0.0
    dfx_rear_dw: float = 0.0


@dataclass(frozen=True, slots=True)
class AxleLoads:
    """Normal loads (N) of the two axles and the lateral transfer (N) across each."""

    front_n: float
    rear_n: float
    transfer_front_n: float = 0.0
    transfer_rear_n: float = 0.0


@dataclass(frozen=True, slots=True)
class MotorOutput:
    """The motor's current (A, + drives forward), its slope against the wheel speed (A per m/s),
    the duty actually applied and the battery voltage (V) under that load."""

    current_a: float
    dcurrent_dw: float
    duty: float
    battery_voltage_v: float


def _clip(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


def low_speed_blend_mps(params: VehicleParams) -> float:
    """Speed below which slips are computed with ``v_blend`` (m/s)."""
    stiffness_n_per_rad = params.cornering_stiffness_front_n_per_rad + params.cornering_stiffness_rear_n_per_rad
    return LATERAL_TIME_CONSTANT_MIN_S * stiffness_n_per_rad / params.mass_kg


def axle_loads_n(params: VehicleParams) -> tuple[float, float]:
    """Static normal loads (front, rear) in N from the CG position."""
    weight_n = params.mass_kg * GRAVITY_MPS2
    front_n = weight_n * params.cg_to_rear_m / params.wheelbase_m
    return front_n, weight_n - front_n


def magic_formula(slip: float, shape_c: float, curvature_e: float) -> float:
    """The normalised magic formula: force / peak for a normalised slip >= 0, slope 1 at 0."""
    bx = slip / shape_c
    return math.sin(shape_c * math.atan(bx - curvature_e * (bx - math.atan(bx))))


def peak_slip(shape_c: float, curvature_e: float) -> float:
    """The normalised slip at which ``magic_formula`` peaks (bisection on its rising branch)."""
    target = math.tan(math.pi / (2.0 * shape_c))

    def argument(bx: float) -> float:
        return bx - curvature_e * (bx - math.atan(bx))

    low, high = 0.0, 1.0
    while argument(high) < target:
        high *= 2.0
    for _ in range(60):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if argument(mid) < target else (low, mid)
    return 0.5 * (low + high) * shape_c


def steer_step(steer_angle_rad: float, steer_cmd_rad: float, dt_s: float, params: VehicleParams) -> float:
    """Advance the steering servo by ``dt_s`` towards a target angle.

    First-order lag (``steer_time_constant_s``, exact discretization so any
    step is stable) towards the target clipped to +-max_steer, with the
    change limited to ``max_steer_rate_radps * dt_s``; no motion while the
    error is within the dead band. Non-finite targets count as 0 (straight).
    """
    if not math.isfinite(steer_cmd_rad):
        steer_cmd_rad = 0.0
    target_rad = _clip(steer_cmd_rad, params.max_steer_rad)
    error_rad = target_rad - steer_angle_rad
    if abs(error_rad) <= params.servo_deadband_rad:
        return steer_angle_rad
    lag_change_rad = error_rad * -math.expm1(-dt_s / params.steer_time_constant_s)
    change_rad = _clip(lag_change_rad, params.max_steer_rate_radps * dt_s)
    return _clip(steer_angle_rad + change_rad, params.max_steer_rad)


class VehicleModel:
    """The physics of one vehicle profile with its constants worked out once.

    Stateless: every method is a pure function of its arguments (the world
    calls them every substep, hence tuples and no per-call allocation of
    result objects). The module functions ``tire_forces``, ``motor_current``
    and ``loaded_axles`` are the same computations with named results.
    """

    __slots__ = (
        "brake_fade_mps",
        "brake_max_a",
        "c_shape",
        "crr",
        "drag_half",
        "e_curv",
        "erpm_per_mps",
        "front0_n",
        "i_max",
        "ib_max",
        "k",
        "lateral_per_ay",
        "lf",
        "lr",
        "norm_front",
        "norm_long",
        "norm_rear",
        "params",
        "r_b",
        "r_m",
        "rear0_n",
        "rpm_gain",
        "sens",
        "share_front",
        "shift_per_ax",
        "stiff_front",
        "stiff_long",
        "stiff_rear",
        "v_blend_mps",
        "v_oc",
        "weight_n",
        "wheel_mass_kg",
    )

    def __init__(self, params: VehicleParams) -> None:
        self.params = params
        self.front0_n, self.rear0_n = axle_loads_n(params)
        self.weight_n = self.front0_n + self.rear0_n
        self.v_blend_mps = low_speed_blend_mps(params)
        self.shift_per_ax = params.mass_kg * params.cg_height_m / params.wheelbase_m
        self.lateral_per_ay = params.mass_kg * params.cg_height_m / params.track_width_m
        self.share_front = params.roll_stiffness_front_share
        self.lf = params.cg_to_front_m
        self.lr = params.cg_to_rear_m
        self.c_shape = params.tire_shape_factor
        self.e_curv = params.tire_curvature_factor
        self.sens = params.tire_load_sensitivity
        self.stiff_front = params.cornering_stiffness_front_n_per_rad
        self.stiff_rear = params.cornering_stiffness_rear_n_per_rad
        self.stiff_long = params.longitudinal_stiffness_rear_n
        # Normalised demand per unit of slip: stiffness / (mu x static load).
        self.norm_front = self.stiff_front / (params.tire_friction_coeff * self.front0_n)
        self.norm_rear = self.stiff_rear / (params.tire_friction_coeff * self.rear0_n)
        self.norm_long = self.stiff_long / (params.tire_friction_long_coeff * self.rear0_n)
        self.crr = params.rolling_resistance_coeff
        self.drag_half = 0.5 * AIR_DENSITY_KGPM3 * params.drag_area_m2
        self.k = params.motor_force_n_per_a
        self.v_oc = params.battery_voltage_v
        self.r_m = params.motor_resistance_ohm
        self.r_b = params.battery_resistance_ohm
        self.i_max = params.max_motor_current_a
        self.ib_max = params.max_battery_current_a
        self.brake_max_a = min(params.max_brake_current_a, params.max_motor_current_a)
        self.brake_fade_mps = BRAKE_FADE_SHARE * params.no_load_speed_mps
        self.rpm_gain = params.max_motor_current_a / (RPM_FULL_CURRENT_SHARE * params.no_load_speed_mps)
        self.erpm_per_mps = params.erpm_per_mps
        self.wheel_mass_kg = params.drive_inertia_kgm2 / (params.wheel_radius_m * params.wheel_radius_m)

    def loads(self, ax_mps2: float, ay_mps2: float) -> tuple[float, float, float, float]:
        """(front, rear, lateral transfer front, rear), N, under the body acceleration (base_link)."""
        weight_n = self.weight_n
        front_n = self.front0_n - self.shift_per_ax * ax_mps2
        front_n = 0.0 if front_n < 0.0 else (weight_n if front_n > weight_n else front_n)
        lateral_n = self.lateral_per_ay * ay_mps2
        share = self.share_front
        return front_n, weight_n - front_n, share * lateral_n, (1.0 - share) * lateral_n

    def grip(self, load_n: float, transfer_n: float, static_load_n: float) -> float:
        """The axle's gripping load over its static load: ``sum(Fz_i (1 + p (Fz_i - Fz0) / Fz0)) / (2 Fz0)``.

        ``transfer_n`` moves load from one tyre to the other (the inner wheel
        lifts at ``load / 2``); ``Fz0`` is a tyre's static load.
        """
        half_n = 0.5 * load_n
        shift_n = transfer_n if transfer_n >= 0.0 else -transfer_n
        if shift_n > half_n:
            shift_n = half_n
        tyre0_n = 0.5 * static_load_n
        sens = self.sens
        outer_n = half_n + shift_n
        inner_n = half_n - shift_n
        outer_mu = 1.0 + sens * (outer_n - tyre0_n) / tyre0_n
        inner_mu = 1.0 + sens * (inner_n - tyre0_n) / tyre0_n
        total_n = outer_n * (outer_mu if outer_mu > 0.0 else 0.0) + inner_n * (inner_mu if inner_mu > 0.0 else 0.0)
        return total_n / static_load_n

    def ratio(self, demand: float) -> float:
        """``g(lambda) / lambda``: the share of the linear force the tyre delivers at a normalised slip."""
        if demand < 1e-9:
            return 1.0
        c = self.c_shape
        bx = demand / c
        return math.sin(c * math.atan(bx - self.e_curv * (bx - math.atan(bx)))) / demand

    def tires(
        self,
        vx_mps: float,
        vy_mps: float,
        yaw_rate_radps: float,
        cos_d: float,
        sin_d: float,
        wheel_speed_mps: float,
        loads: tuple[float, float, float, float],
    ) -> tuple[float, float, float, float, float]:
        """``(fx_rear, dfx_rear_dw, fy_front, fy_rear, fx_front)``: see ``tire_forces``."""
        front_n, rear_n, transfer_front_n, transfer_rear_n = loads
        v_blend = self.v_blend_mps
        vy_front = vy_mps + self.lf * yaw_rate_radps
        v_long_front = vx_mps * cos_d + vy_front * sin_d
        v_lat_front = -vx_mps * sin_d + vy_front * cos_d
        speed_front = v_long_front if v_long_front >= 0.0 else -v_long_front
        tan_front = v_lat_front / (speed_front if speed_front > v_blend else v_blend)
        grip_front = self.grip(front_n, transfer_front_n, self.front0_n)
        demand_front = self.norm_front * (tan_front if tan_front >= 0.0 else -tan_front)
        fy_front = -self.stiff_front * grip_front * tan_front * self.ratio(demand_front)
        roll_front = v_long_front / ROLLING_RAMP_MPS
        roll_front = 1.0 if roll_front > 1.0 else (-1.0 if roll_front < -1.0 else roll_front)
        fx_front = -self.crr * front_n * roll_front

        speed = vx_mps if vx_mps >= 0.0 else -vx_mps
        denom = speed if speed > v_blend else v_blend
        kappa = (wheel_speed_mps - vx_mps) / denom
        tan_rear = (vy_mps - self.lr * yaw_rate_radps) / denom
        grip_rear = self.grip(rear_n, transfer_rear_n, self.rear0_n)
        ratio_rear = self.ratio(math.hypot(self.norm_long * kappa, self.norm_rear * tan_rear))
        long_n = self.stiff_long * grip_rear * ratio_rear
        fy_rear = -self.stiff_rear * grip_rear * tan_rear * ratio_rear
        return long_n * kappa, long_n / denom, fy_front, fy_rear, fx_front

    def resistance(self, vx_mps: float, rear_n: float) -> float:
        """Rear rolling resistance and aerodynamic drag along the body x axis, N."""
        ramp = vx_mps / ROLLING_RAMP_MPS
        rolling_n = self.crr * rear_n * (1.0 if ramp > 1.0 else (-1.0 if ramp < -1.0 else ramp))
        return -rolling_n - self.drag_half * vx_mps * abs(vx_mps)

    def motor(self, mode: MotorMode, value: float, wheel_speed_mps: float) -> tuple[float, float, float, float]:
        """``(current_a, dcurrent_dw, duty, battery_voltage_v)``: see ``motor_current``."""
        if not math.isfinite(value):
            mode, value = MotorMode.DUTY, 0.0
        k = self.k
        v_oc = self.v_oc
        r_m = self.r_m
        r_b = self.r_b
        i_max = self.i_max
        emf_v = k * wheel_speed_mps
        if mode is MotorMode.DUTY:
            duty = max(-1.0, min(1.0, value))
            if abs(duty) < VESC_MIN_DUTY:
                return 0.0, 0.0, 0.0, v_oc
            resistance_ohm = r_m + r_b * duty * duty
            current_a = (duty * v_oc - emf_v) / resistance_ohm
            limit_a = min(i_max, self.ib_max / abs(duty))
            if abs(current_a) <= limit_a:
                return current_a, -k / resistance_ohm, duty, v_oc - r_b * duty * current_a
            current_a = math.copysign(limit_a, current_a)
            battery_v = v_oc - r_b * duty * current_a
            return current_a, 0.0, max(-1.0, min(1.0, (emf_v + r_m * current_a) / battery_v)), battery_v
        if mode is MotorMode.BRAKE:
            brake_a = min(abs(value), self.brake_max_a)
            fade_mps = self.brake_fade_mps
            if abs(wheel_speed_mps) >= fade_mps:
                current_a, slope = -math.copysign(brake_a, wheel_speed_mps), 0.0
            else:
                current_a, slope = -brake_a * wheel_speed_mps / fade_mps, -brake_a / fade_mps
        elif mode is MotorMode.CURRENT:
            current_a, slope = max(-i_max, min(i_max, value)), 0.0
        else:  # RPM: a proportional speed loop on the current
            current_a = self.rpm_gain * (value / self.erpm_per_mps - wheel_speed_mps)
            slope = -self.rpm_gain
            if abs(current_a) > i_max:
                current_a, slope = math.copysign(i_max, current_a), 0.0
        # What the battery can drive through the winding at full duty either way.
        high_a = (v_oc - emf_v) / (r_m + r_b)
        low_a = (-v_oc - emf_v) / (r_m + r_b)
        if current_a > high_a:
            current_a, slope = high_a, -k / (r_m + r_b)
        elif current_a < low_a:
            current_a, slope = low_a, -k / (r_m + r_b)
        # Battery current drawn: (emf i + r_m i^2) / V_oc <= ib_max.
        power_w = (emf_v + r_m * current_a) * current_a
        if power_w > self.ib_max * v_oc:
            root = math.sqrt(emf_v * emf_v + 4.0 * r_m * self.ib_max * v_oc)
            current_a = math.copysign((root - abs(emf_v)) / (2.0 * r_m), current_a)
            slope = 0.0
        duty_free = (emf_v + r_m * current_a) / v_oc
        battery_v = v_oc - r_b * duty_free * current_a
        return current_a, slope, max(-1.0, min(1.0, (emf_v + r_m * current_a) / battery_v)), battery_v

    def wheel(
        self, wheel_speed_mps: float, drive_n: float, ddrive_dw: float, tire_n: float, dtire_dw: float, dt_s: float
    ) -> float:
        """The driven wheel's tread speed after ``dt_s``: see ``wheel_step``."""
        mass_kg = self.wheel_mass_kg
        stiffness = (dtire_dw - ddrive_dw) / mass_kg
        return wheel_speed_mps + dt_s * (drive_n - tire_n) / mass_kg / (1.0 + dt_s * max(stiffness, 0.0))


@functools.lru_cache(maxsize=8)
def vehicle_model(params: VehicleParams) -> VehicleModel:
    """The ``VehicleModel`` of a profile (cached: profiles are frozen)."""
    return VehicleModel(params)


def loaded_axles(params: VehicleParams, ax_mps2: float, ay_mps2: float) -> AxleLoads:
    """Axle loads under the body acceleration ``(ax, ay)`` (m/s^2, base_link): load transfer, no lag.

    Braking (ax < 0) loads the front; the lateral transfer is split by
    ``roll_stiffness_front_share``. An axle never carries less than 0.
    """
    return AxleLoads(*vehicle_model(params).loads(ax_mps2, ay_mps2))


def grip_load_n(load_n: float, transfer_n: float, static_load_n: float, params: VehicleParams) -> float:
    """The load an axle grips with, N: its two tyres' loads weighted by their friction (load sensitivity)."""
    return vehicle_model(params).grip(load_n, transfer_n, static_load_n) * static_load_n


def motor_current(mode: MotorMode, value: float, wheel_speed_mps: float, params: VehicleParams) -> MotorOutput:
    """The motor current under one VESC command at a wheel speed (see module docstring).

    A non-finite value means DUTY 0.
    """
    return MotorOutput(*vehicle_model(params).motor(mode, value, wheel_speed_mps))


def wheel_step(
    wheel_speed_mps: float,
    drive_force_n: float,
    ddrive_dw: float,
    tire_force_n: float,
    dtire_dw: float,
    dt_s: float,
    params: VehicleParams,
) -> float:
    """Advance the driven wheel's tread speed by ``dt_s`` (linearised backward Euler).

    ``m_w dw/dt = F_drive(w) - F_tyre(w)`` with ``m_w = J / R^2``; the slopes
    (N per m/s) make the step stable for any ``dt_s``: the tyre against the
    drive's inertia has a time constant far below the physics step.
    """
    return vehicle_model(params).wheel(wheel_speed_mps, drive_force_n, ddrive_dw, tire_force_n, dtire_dw, dt_s)


def tire_forces(
    vx_mps: float,
    vy_mps: float,
    yaw_rate_radps: float,
    steer_angle_rad: float,
    wheel_speed_mps: float,
    params: VehicleParams,
    loads: AxleLoads | None = None,
) -> TireForces:
    """Axle forces for the body-frame velocity state (see module docstring).

    ``fy_front_n`` and ``fx_front_n`` (rolling resistance) act in the front
    wheel's frame (rotate by the steering angle to get body-frame
    components); ``fx_rear_n`` (traction) and ``fy_rear_n`` act along the
    body axes at the rear axle. ``loads`` None means the static loads.
    """
    model = vehicle_model(params)
    axle = (
        (model.front0_n, model.rear0_n, 0.0, 0.0)
        if loads is None
        else (
            loads.front_n,
            loads.rear_n,
            loads.transfer_front_n,
            loads.transfer_rear_n,
        )
    )
    fx_rear, dfx_dw, fy_front, fy_rear, fx_front = model.tires(
        vx_mps,
        vy_mps,
        yaw_rate_radps,
        math.cos(steer_angle_rad),
        math.sin(steer_angle_rad),
        wheel_speed_mps,
        axle,
    )
    return TireForces(fx_rear, fy_front, fy_rear, fx_front, dfx_dw)


def resistance_n(vx_mps: float, loads: AxleLoads, params: VehicleParams) -> float:
    """The rear axle's rolling resistance plus aerodynamic drag along the body x axis, N (against the motion)."""
    return vehicle_model(params).resistance(vx_mps, loads.rear_n)
