"""Dead reckoning from wheel speed and steering, for when cones are out of sight.

Kinematic bicycle with the reference point at the REAR AXLE, where the
velocity is along the heading and the yaw rate is ``v tan(delta) / W``
(no sideslip there). To track the CG, offset by ``lr`` along the heading:
``x_cg = x_rear + lr cos(yaw)``, ``y_cg = y_rear + lr sin(yaw)``.
Metres, radians, seconds; yaw counter-clockwise, steering + left (REP 103).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from avapp.errors import ConfigError

# Below this |yaw change| (rad) over a step the arc formula loses precision
# (v/omega * small difference); the second-order chord is exact to rounding.
_STRAIGHT_DYAW_RAD = 1e-9


@dataclass(frozen=True, slots=True)
class Pose2D:
    """Planar pose: position (m) and yaw (rad, counter-clockwise)."""

    x_m: float
    y_m: float
    yaw_rad: float


def odometry_step(pose: Pose2D, speed_mps: float, steer_angle_rad: float, wheelbase_m: float, dt_s: float) -> Pose2D:
    """Exact integration of the kinematic bicycle over ``dt_s`` at constant inputs.

    ``omega = v tan(delta) / W``; with ``dyaw = omega dt``::

        x' = x + v/omega (sin(yaw + dyaw) - sin(yaw))
        y' = y - v/omega (cos(yaw + dyaw) - cos(yaw))

    and a straight line ``x' = x + v dt cos(yaw)`` when ``dyaw`` is ~0.
    The result does not depend on how a constant-input interval is split into
    steps. ``pose`` is the rear-axle pose; the yaw is not wrapped.
    """
    if wheelbase_m <= 0.0:
        raise ConfigError(f"wheelbase_m = {wheelbase_m!r} is out of range: must be > 0")
    omega = speed_mps * math.tan(steer_angle_rad) / wheelbase_m
    dyaw = omega * dt_s
    yaw = pose.yaw_rad
    if abs(dyaw) < _STRAIGHT_DYAW_RAD:
        # Chord at the mid heading: matches the arc to O(dyaw^2).
        mid = yaw + 0.5 * dyaw
        dist = speed_mps * dt_s
        return Pose2D(pose.x_m + dist * math.cos(mid), pose.y_m + dist * math.sin(mid), yaw + dyaw)
    radius = speed_mps / omega
    new_yaw = yaw + dyaw
    return Pose2D(
        pose.x_m + radius * (math.sin(new_yaw) - math.sin(yaw)),
        pose.y_m - radius * (math.cos(new_yaw) - math.cos(yaw)),
        new_yaw,
    )


def speed_from_erpm(erpm: float, erpm_per_mps: float) -> float:
    """Vehicle speed (m/s) from motor electrical RPM: ``v = erpm / erpm_per_mps``.

    ``erpm_per_mps`` folds pole pairs, gearing and wheel radius (erpm per m/s);
    it may be negative for a motor wired in reverse, never zero.
    """
    if erpm_per_mps == 0.0 or not math.isfinite(erpm_per_mps):
        raise ConfigError(f"erpm_per_mps = {erpm_per_mps!r} is out of range: must be finite and non-zero")
    return erpm / erpm_per_mps
