"""State estimation from the car's own sensors.

``OdometryEstimator``: dead reckoning from the motor controller's ERPM and
the steering angle sent to the servo (the car has no steering encoder), in
the ``odom`` frame, which starts at the pose the estimator is given. Cone
localization will correct its drift; until then it is what the car knows
with its cameras blind.
"""

from __future__ import annotations

import math

from avapp.messages import FRAME_ODOM, MotorTelemetry, VehicleState
from avapp.pipeline.odometry import Pose2D, odometry_step, speed_from_erpm
from avapp.vehicle import VehicleParams


class OdometryEstimator:
    """Kinematic-bicycle dead reckoning; publishes the CG state like any estimator.

    Between steps the inputs are held (zero-order hold), and the integration
    is exact for constant inputs, so the step rate only matters through how
    often the inputs change. The kinematic model has no sideslip at the rear
    axle: the CG's lateral velocity is ``lr * yaw_rate``.
    """

    def __init__(self, vehicle: VehicleParams, start_cg: Pose2D) -> None:
        self.vehicle = vehicle
        lr = vehicle.cg_to_rear_m
        self._rear = Pose2D(
            start_cg.x_m - lr * math.cos(start_cg.yaw_rad),
            start_cg.y_m - lr * math.sin(start_cg.yaw_rad),
            start_cg.yaw_rad,
        )
        self._speed_mps = 0.0
        self._steer_rad = 0.0
        self._last_s: float | None = None
        self._last_cmd_s: float | None = None

    def step(self, telemetry: MotorTelemetry | None, steer_angle_rad: float, now_s: float) -> VehicleState:
        """Integrate the held inputs up to ``now_s``, then take the new ones.

        ``telemetry`` None (stale) holds the last speed: the gate stops the
        car on stale telemetry anyway.
        """
        v = self.vehicle
        if self._last_s is not None and now_s > self._last_s:
            self._rear = odometry_step(
                self._rear, self._speed_mps, self._steer_rad, v.wheelbase_m, now_s - self._last_s
            )
        self._last_s = now_s
        if telemetry is not None:
            self._speed_mps = speed_from_erpm(telemetry.erpm, v.erpm_per_mps)
        if math.isfinite(steer_angle_rad) and self._last_cmd_s is not None:
            # The wheels follow the command through the servo's lag and slew
            # limit; integrating the command itself would turn early in every curve.
            dt_s = now_s - self._last_cmd_s
            target = max(-v.max_steer_rad, min(v.max_steer_rad, steer_angle_rad))
            change = (target - self._steer_rad) * -math.expm1(-dt_s / v.steer_time_constant_s)
            limit = v.max_steer_rate_radps * dt_s
            self._steer_rad += max(-limit, min(limit, change))
        self._last_cmd_s = now_s
        yaw_rate = self._speed_mps * math.tan(self._steer_rad) / v.wheelbase_m
        lr = v.cg_to_rear_m
        yaw = self._rear.yaw_rad
        return VehicleState(
            stamp_s=now_s,
            x_m=self._rear.x_m + lr * math.cos(yaw),
            y_m=self._rear.y_m + lr * math.sin(yaw),
            yaw_rad=yaw,
            vx_mps=self._speed_mps,
            vy_mps=lr * yaw_rate,
            yaw_rate_radps=yaw_rate,
            steer_angle_rad=self._steer_rad,
            frame_id=FRAME_ODOM,
        )
