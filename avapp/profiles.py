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

# R2-G 1:10 touring car kit with the front drive disconnected (rear drive),
# the study's prototype (seed method: Maxon EC-4pole 30 24 V motor on a VESC,
# 3S 2000 mAh LiPo). Sources, value by value:
# - Geometry from the kit: wheelbase 257 mm, track 170 mm, body 430 x 190 mm;
#   the LiPos and the Jetson put the CG slightly behind mid-wheelbase and
#   about 35 mm above the floor (measured on the chassis drawing: the 6 mm
#   plate, the packs on it, the Jetson above; an estimate).
# - Yaw inertia: a 0.43 x 0.19 m box of 2 kg has 0.037 kg m^2; mass is
#   concentrated near the centre, so 0.03.
# - Tyres: cornering stiffness from f1tenth_gym's identified 1:10 car,
#   C_S = 4.718 (front) and 5.4562 (rear) per unit of mu x load with
#   mu = 1.0489; with our static loads (9.3 N front, 10.3 N rear) that is
#   ~46 and ~59 N/rad per axle. Longitudinal slip stiffness 10x the rear load
#   (Pacejka, Tire and Vehicle Dynamics, 3rd ed., ch. 1: 10-20x for rubber
#   tyres). Magic formula shape C = 1.4 (sliding force 0.81 of the peak) and
#   E = -2, about the most negative E whose curve never rises above its
#   initial slope (by 1e-5 at most): the peak comes at 1.8x the slip where
#   the initial stiffness would reach mu x load (0.36 rad at the front), and
#   at f1tenth's clip point (0.21 rad) the curve gives 0.86 of the linear
#   fit. Load
#   sensitivity -0.1 (Pacejka's p_Dy2, typical -0.05..-0.2), equal roll
#   stiffness front and rear (same springs), 20 ms suspension lag (assumed).
# - Rolling resistance 0.03 (rubber RC tyres on a hard floor, assumed);
#   drag area 0.5 x 0.19 m x 0.12 m.
# - Motor: Maxon EC-4pole 30, 24 V winding: terminal resistance 0.102 ohm,
#   torque constant 13.6 mNm/A (speed constant 704 rpm/V), rotor inertia
#   33.3 g cm^2 (maxon catalogue data for the 200 W, 24 V motor; check
#   against the datasheet of the motor fitted). On a 3S pack (11.1 V
#   nominal) it runs 7800 rpm unloaded; with a 3.2:1 reduction and 32 mm
#   wheel radius that is 8.2 m/s, written 8.0. Tread force 1.36 N/A.
#   Drive inertia: rotor x 3.2^2 = 3.4e-5 kg m^2, two rear wheels (40 g at
#   ~27 mm gyration radius) 5.8e-5, gears ~0.8e-5: 1.0e-4 kg m^2.
# - VESC limits: motor and battery current 60 A, the firmware's defaults
#   (mcconf_default.h: MCCONF_L_CURRENT_MAX, MCCONF_L_IN_CURRENT_MAX); brake
#   current 20 A. LiPo: 3 x 10 mOhm cells plus wiring, 0.04 ohm.
# - Servo: the VESC's servo output sends a 50 Hz PWM frame
#   (SERVO_OUT_RATE_HZ, vesc-protocol.md section 4); digital RC servos list a
#   dead band of 1 us of pulse width (e.g. Savox SC-1258TG), 1 us = 0.001
#   position = 1.5 mrad at the wheels here, so +-0.8 mrad. No dead time of
#   its own beyond the frame (the frame adds 10 ms on average; the 50 ms lag
#   and the slew limit carry the servo's response; no sourced figure for a
#   further delay: servo_delay_s is there for a servo that has one).
R2G = VehicleParams(
    name="r2g",
    wheelbase_m=0.257,
    cg_to_front_m=0.135,
    cg_to_rear_m=0.122,
    cg_height_m=0.035,
    track_width_m=0.17,
    body_length_m=0.43,
    body_width_m=0.19,
    mass_kg=2.0,
    yaw_inertia_kgm2=0.03,
    roll_stiffness_front_share=0.5,
    load_transfer_time_constant_s=0.02,
    cornering_stiffness_front_n_per_rad=46.0,
    cornering_stiffness_rear_n_per_rad=59.0,
    longitudinal_stiffness_rear_n=100.0,
    tire_friction_coeff=1.0,
    tire_friction_long_coeff=1.0,
    tire_shape_factor=1.4,
    tire_curvature_factor=-2.0,
    tire_load_sensitivity=-0.1,
    rolling_resistance_coeff=0.03,
    drag_area_m2=0.011,
    max_steer_rad=0.6109,  # 35 deg at the wheels
    max_steer_rate_radps=6.0,
    steer_time_constant_s=0.05,
    servo_update_hz=50.0,
    servo_delay_s=0.0,
    servo_deadband_rad=0.0008,
    no_load_speed_mps=8.0,  # 3S pack
    erpm_per_mps=1909.86,  # 2 pole pairs x 3.2 gear x 60 / (2 pi x 0.032 m)
    wheel_radius_m=0.032,
    drive_inertia_kgm2=1.0e-4,
    battery_voltage_v=11.1,
    battery_resistance_ohm=0.04,
    motor_resistance_ohm=0.102,
    max_motor_current_a=60.0,
    max_battery_current_a=60.0,
    max_brake_current_a=20.0,
    servo_offset=0.5,
    servo_gain_per_rad=0.65,
)

# Tesla Model 3 RWD, the study's CARLA car. Sources, value by value:
# - Geometry: wheelbase 2.875 m, 4.69 x 1.85 m, track 1.58 m (Tesla's
#   published dimensions); ~1850 kg with driver, 47/53 front/rear; yaw
#   inertia ~3000 kg m^2 (0.18 m L^2, the usual sedan ratio); CG 0.46 m high
#   (the floor battery puts it below a typical sedan's 0.5-0.55 m; estimate).
# - Tyres: cornering coefficients 0.14 /deg front and 0.19 /deg rear of the
#   axle load (Gillespie, Fundamentals of Vehicle Dynamics, ch. 10: 0.15-0.2
#   /deg for passenger tyres; the front's lower effective value carries the
#   steering-system compliance, ch. 6): 68.4 and 104.7 kN/rad. That gives an
#   understeer gradient of 1.9 deg/g in the linear range (Gillespie ch. 6:
#   production cars 1-4 deg/g), more at the limit through the front-biased
#   roll stiffness (60 %, Milliken, Race Car Vehicle Dynamics: 55-65 % on
#   road cars) and the load sensitivity -0.15. Longitudinal slip stiffness
#   15x the rear load; peak friction 0.9 lateral, 1.0 longitudinal on dry
#   asphalt; shape C = 1.4, E = -1. Suspension lag 0.1 s.
# - Rolling resistance 0.009 (low-rolling-resistance tyres, Gillespie ch. 4:
#   0.007-0.012); drag: Cd 0.23 (Tesla) x 2.22 m^2 frontal area.
# - Drive: 3 pole pairs, 9.03:1 reduction, 0.334 m tyre radius; 350 V pack
#   (Standard Range, 96 cells in series), 0.08 ohm; motor and inverter as a
#   DC-equivalent machine: 1000 A, 8.75 N/A at the tread (8.75 kN, the rear
#   tyres' limit), 600 A from the pack (210 kW, Tesla's 208 kW peak),
#   0.02 ohm (10 % copper loss at peak power). The no-load speed sets the
#   duty scale (5 m/s at duty 0.125), well above the study's 5 m/s. Drive
#   inertia: rotor ~0.037 kg m^2 x 9.03^2 + two rear wheels ~1 kg m^2 each.
#   The brake current acts on the driven axle (regenerative braking); the
#   friction brakes are not modelled.
# - Steering: the study's car is driven by CARLA's control at 100 Hz; no
#   dead band or delay.
MODEL3 = VehicleParams(
    name="model3",
    wheelbase_m=2.875,
    cg_to_front_m=1.524,
    cg_to_rear_m=1.351,
    cg_height_m=0.46,
    track_width_m=1.58,
    body_length_m=4.69,
    body_width_m=1.85,
    mass_kg=1850.0,
    yaw_inertia_kgm2=3000.0,
    roll_stiffness_front_share=0.6,
    load_transfer_time_constant_s=0.1,
    cornering_stiffness_front_n_per_rad=68_400.0,
    cornering_stiffness_rear_n_per_rad=104_700.0,
    longitudinal_stiffness_rear_n=144_000.0,
    tire_friction_coeff=0.9,
    tire_friction_long_coeff=1.0,
    tire_shape_factor=1.4,
    tire_curvature_factor=-1.0,
    tire_load_sensitivity=-0.15,
    rolling_resistance_coeff=0.009,
    drag_area_m2=0.51,
    max_steer_rad=0.6,
    max_steer_rate_radps=1.0,
    steer_time_constant_s=0.1,
    servo_update_hz=100.0,
    servo_delay_s=0.0,
    servo_deadband_rad=0.0,
    no_load_speed_mps=40.0,
    erpm_per_mps=774.522,  # 3 pole pairs x 9.03 gear x 60 / (2 pi x 0.334 m)
    wheel_radius_m=0.334,
    drive_inertia_kgm2=5.0,
    battery_voltage_v=350.0,
    battery_resistance_ohm=0.08,
    motor_resistance_ohm=0.02,
    max_motor_current_a=1000.0,
    max_battery_current_a=600.0,
    max_brake_current_a=800.0,
    servo_offset=0.5,
    servo_gain_per_rad=0.6,
)

# --- control -----------------------------------------------------------------

# The study's validation values (CARLA, Model 3): L = 2.0 m, Phi = 0.4 rad,
# gamma0 = 2; gamma_p = 2.5 1/s gives 2.5 x L = 5 m/s, the study's top speed.
# a11, a12, a0 are derived from the vehicle's parameters, as the study
# defines them (`python -m avapp.pipeline.sliding_gains`,
# docs/sliding-gains.md), in place of its a11 = 2, a12 = 0.2, a0 = 1.
MODEL3_CONTROL = ControlProfile(
    sliding=SlidingModeParams(
        lookahead_m=2.0,
        a11=0.357,  # derived from MODEL3 (sliding_gains)
        a12=3.357,
        a0=0.0,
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
# above a few servo-resolution steps (a11, a12, a0 are derived from R2G, as
# for the Model 3); dimensionless gains kept except the boundary layer: with
# Phi = 0.4 rad the 1:10 car's heading loop is too fast for its 6 rad/s servo
# and a 70 ms control stall starts a steering limit cycle
# (tests/sim/test_disturbance.py); Phi = 0.8 rad halves the loop gain.
R2G_CONTROL = ControlProfile(
    sliding=SlidingModeParams(
        lookahead_m=0.25,
        a11=0.159,  # derived from R2G (sliding_gains)
        a12=0.276,
        a0=0.0,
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
    "control.model3.sliding": "the study's validation values; a11, a12, a0 derived from the vehicle",
    "control.r2g.sliding": "lengths scaled to the 1:10 car; boundary_layer doubled: at 0.4 a short control stall"
    " starts a limit cycle (servo rate limit)",
}
