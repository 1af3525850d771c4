"""The shipped profiles: every number that differs from one car to another, in one place.

A profile is a vehicle (``VehicleParams``: geometry, tyres, motor, servo)
and its control tuning (``ControlProfile``: the sliding-mode and pure
pursuit tunables and the speed loop), under one name: ``r2g`` (the study's
1:10 R2-G touring car) and ``model3`` (the Tesla Model 3 the study drove in
CARLA). ``avapp.config`` builds its defaults from ``PROFILES`` and
``CONTROL_PROFILES``, and ``config.toml`` is rendered from them; the classes
hold the units, ranges and help texts and the few defaults that mean the
same on any car.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from avapp.configload import Settings, section
from avapp.pipeline.lateral import PurePursuitParams, SlidingModeParams
from avapp.pipeline.longitudinal import SpeedParams
from avapp.vehicle import VehicleParams


@dataclass(frozen=True, kw_only=True)
class ControlProfile(Settings):
    """The controller tuning of one vehicle profile: ``[control.<profile>.*]``."""

    sliding: SlidingModeParams = field(metadata=section("sliding mode, eq. 5.2-5.3 (--controller sliding)"))
    pursuit: PurePursuitParams = field(metadata=section("pure pursuit, the baseline (--controller pursuit)"))
    speed: SpeedParams = field(metadata=section("desired speed, eq. 5.4, and the speed PID"))


# --- vehicles ----------------------------------------------------------------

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
    max_steer_rad=0.6109,  # 35 deg at the wheels
    max_steer_rate_radps=6.0,
    steer_time_constant_s=0.05,
    no_load_speed_mps=8.0,  # 3S pack
    motor_time_constant_s=0.15,
    erpm_per_mps=1909.86,  # 2 pole pairs x 3.2 gear x 60 / (2 pi x 0.032 m)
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
    erpm_per_mps=774.522,  # 3 pole pairs x 9.03 gear x 60 / (2 pi x 0.334 m)
    motor_accel_mps2_per_a=0.01,
    max_brake_decel_mps2=8.0,
    max_brake_current_a=400.0,
    drag_coeff_per_s=0.02,
    servo_offset=0.5,
    servo_gain_per_rad=0.6,
)

# --- control -----------------------------------------------------------------

# The study's validation values (CARLA, Model 3): L = 2.0 m, a11 = 2,
# a12 = 0.2, a0 = 1, Phi = 0.4 rad, gamma0 = 2; gamma_p = 2.5 1/s gives
# 2.5 x L = 5 m/s, the study's top speed.
MODEL3_CONTROL = ControlProfile(
    sliding=SlidingModeParams(
        lookahead_m=2.0,
        a11=2.0,
        a12=0.2,
        a0=1.0,
        boundary_layer=0.4,
        gamma0=2.0,
        min_speed_mps=0.5,
        heading_rate_filter_s=0.05,
    ),
    pursuit=PurePursuitParams(lookahead_m=4.0),
    speed=SpeedParams(
        gamma_p_per_s=2.5,
        top_speed_mps=5.0,
        max_accel_mps2=2.0,
        max_decel_mps2=3.0,
        kp_duty_per_mps=0.05,
        ki_duty_per_m=0.02,
        feedforward_duty_per_mps=1.0 / MODEL3.no_load_speed_mps,
        max_duty=0.6,
        min_duty=-0.3,
        integral_limit_duty=0.2,
    ),
)

# r2g: lengths scaled by the wheelbase ratio (0.257 / 2.875 ~ 1/11) but kept
# above a few servo-resolution steps; dimensionless gains kept except the
# boundary layer: with Phi = 0.4 rad the 1:10 car's heading loop is too fast
# for its 6 rad/s servo and a 70 ms control stall starts a steering limit
# cycle (tests/sim/test_disturbance.py); Phi = 0.8 rad halves the loop gain.
R2G_CONTROL = ControlProfile(
    sliding=SlidingModeParams(
        lookahead_m=0.25,
        a11=2.0,
        a12=0.2,
        a0=1.0,
        boundary_layer=0.8,
        gamma0=2.0,
        min_speed_mps=0.2,
        heading_rate_filter_s=0.05,
    ),
    pursuit=PurePursuitParams(lookahead_m=0.4),
    speed=SpeedParams(
        gamma_p_per_s=6.0,
        top_speed_mps=1.5,
        max_accel_mps2=2.0,
        max_decel_mps2=3.0,
        kp_duty_per_mps=0.1,
        ki_duty_per_m=0.1,
        feedforward_duty_per_mps=1.0 / R2G.no_load_speed_mps,
        max_duty=0.6,
        min_duty=-0.3,
        integral_limit_duty=0.2,
    ),
)

PROFILES: dict[str, VehicleParams] = {"r2g": R2G, "model3": MODEL3}
# The study's values first, then the 1:10 car's scaled from them.
CONTROL_PROFILES: dict[str, ControlProfile] = {"model3": MODEL3_CONTROL, "r2g": R2G_CONTROL}

# The comment on each profile's section in config.toml.
SECTION_NOTES: dict[str, str] = {
    "vehicle.r2g": "R2-G 1:10 touring car, rear drive, VESC + Maxon EC-4pole 30",
    "vehicle.model3": "Tesla Model 3, the study's CARLA car",
    "control.model3.sliding": "the study's validation values",
    "control.r2g.sliding": "lengths scaled to the 1:10 car; boundary_layer doubled: at 0.4 a short control stall"
    " starts a limit cycle (servo rate limit)",
}
