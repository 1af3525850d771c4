"""Property tests at the edges where bad values enter: the safety gate and the config."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from avapp.config import load_config
from avapp.configload import validate_tree
from avapp.errors import ConfigError
from avapp.messages import ControlCommand, GateState, MotorTelemetry
from avapp.safety.gate import SafetyConfig, SafetyGate

MAX_STEER_RAD = 0.6
any_float = st.floats(allow_nan=True, allow_infinity=True)


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(
    ticks=st.lists(
        st.tuples(
            st.one_of(st.none(), st.tuples(any_float, any_float)),
            st.booleans(),
            st.one_of(st.none(), st.integers(0, 29)),
            any_float,
        ),
        min_size=1,
        max_size=40,
    )
)
def test_gate_output_is_always_finite_and_within_limits(
    ticks: list[tuple[tuple[float, float] | None, bool, int | None, float]],
) -> None:
    config = SafetyConfig()
    gate = SafetyGate(config, max_steer_rad=MAX_STEER_RAD, max_brake_current_a=20.0)
    for i, (command, state_fresh, fault, speed) in enumerate(ticks):
        t = 0.01 * i
        out = gate.judge(
            None if command is None else ControlCommand(t, command[0], command[1], 1.0, 0.0, 0.0, False, False, "x"),
            state_fresh=state_fresh,
            telemetry=None if fault is None else MotorTelemetry(t, 0.0, 0.0, 0.0, 11.0, 0, fault_code=fault),
            speed_mps=speed,
            now_s=t,
        )
        values = (out.steer_angle_rad, out.duty, out.brake_current_a)
        assert all(math.isfinite(v) for v in values)
        assert abs(out.steer_angle_rad) <= MAX_STEER_RAD
        assert abs(out.duty) <= config.max_duty
        assert 0.0 <= out.brake_current_a <= 20.0
        if out.gate_state is not GateState.ENGAGED:
            assert out.duty == 0.0 and out.brake_current_a > 0.0
        if fault:  # a motor fault stops the car for good
            assert (
                gate.judge(None, state_fresh=True, telemetry=None, speed_mps=0.0, now_s=t).gate_state
                is not GateState.ENGAGED
            )


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(
    ticks=st.lists(
        st.tuples(any_float, any_float, any_float, any_float, any_float, any_float, any_float),
        min_size=1,
        max_size=30,
    )
)
def test_nothing_the_watchdog_and_the_gate_are_fed_gets_out_of_limits(
    ticks: list[tuple[float, float, float, float, float, float, float]],
) -> None:
    """Random commands, speeds, poses and steering, NaN and infinities included, through the watchdog's verdict
    and the gate: the verdict is well formed and what goes to the devices is within the limits."""
    from avapp.profiles import R2G
    from avapp.safety.watchdog import CollisionWatchdog, WatchdogConfig

    wd = CollisionWatchdog(WatchdogConfig(), R2G, top_speed_mps=1.5, cone_map_xy=[(1.0, 0.0), (0.5, 0.4)])
    config = SafetyConfig()
    gate = SafetyGate(config, max_steer_rad=R2G.max_steer_rad, max_brake_current_a=20.0, watchdog=True)
    for i, (steer, duty, speed, x, y, yaw, steer_now) in enumerate(ticks):
        t = 0.01 * i
        pose = (x, y, yaw) if all(math.isfinite(v) and abs(v) < 1e6 for v in (x, y, yaw)) else None
        verdict = wd.judge(steer, duty, 0.0, speed, 0.0, pose, t, steer_now)
        assert verdict.duty_limit >= 0.0 and not math.isnan(verdict.duty_limit)
        assert 0.0 <= verdict.steer_limit_rad <= R2G.max_steer_rad
        if not math.isnan(verdict.steer_override_rad):
            assert abs(verdict.steer_override_rad) <= R2G.max_steer_rad
        out = gate.judge(
            ControlCommand(t, steer, duty, 1.0, 0.0, 0.0, False, False, "x"),
            state_fresh=True,
            telemetry=MotorTelemetry(t, 0.0, 0.0, 0.0, 11.0, 0),
            speed_mps=speed,
            now_s=t,
            verdict=verdict,
        )
        assert all(math.isfinite(v) for v in (out.steer_angle_rad, out.duty, out.brake_current_a))
        assert abs(out.steer_angle_rad) <= R2G.max_steer_rad
        assert abs(out.duty) <= min(config.max_duty, verdict.duty_limit) + 1e-12
        assert 0.0 <= out.brake_current_a <= 20.0


toml_value = st.one_of(
    st.integers(-10, 10).map(str),
    st.floats(-5, 5, allow_nan=False).map(repr),
    st.booleans().map(lambda b: "true" if b else "false"),
    st.text("abcxyz_", max_size=6).map(lambda s: f'"{s}"'),
)
config_key = st.sampled_from(
    [
        "app.vehicle",
        "app.controller",
        "sim.seed",
        "sim.physics_substep_s",
        "safety.max_duty",
        "safety.recover_after_s",
        "logging.level",
        "control.r2g.sliding.lookahead_m",
        "control.r2g.speed.max_duty",
        "vehicle.r2g.mass_kg",
        "vehicle.r2g.cg_to_front_m",
        "vehicle.r2g.wheelbase_m",
        "vehicle.model3.servo_gain_per_rad",
        "vehicle.r2g.name",
        "control.model3.pursuit.lookahead_gain_s",
        "control.r2g.speed.end_braking",
        "bogus.key",
        "sim.truth_perception.camera_fov_deg",
        "control.model3.sliding.feedforward",
    ]
)


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(overrides=st.lists(st.tuples(config_key, toml_value), max_size=4))
def test_config_either_loads_or_raises_one_line_config_error(overrides: list[tuple[str, str]]) -> None:
    texts = [f"{k}={v}" for k, v in overrides]
    try:
        config = load_config(None, texts)
    except ConfigError as error:
        message = str(error)
        assert "\n" not in message and message
        assert message.startswith("--set "), message  # no file: every error is an override's
        assert any(message.startswith(f"--set {text}") for text in texts), message
    else:
        validate_tree(config, key="", blame=lambda owner, key: "loaded")  # what loads is valid
