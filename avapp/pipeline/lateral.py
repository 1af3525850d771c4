"""Lateral control: the study's sliding-mode law and classic pure pursuit.

Both controllers take a :class:`~avapp.messages.VehicleState` (pose at the
centre of gravity, velocities in base_link) and a :class:`Path` in the same
frame, and return a steering angle in rad, positive to the LEFT (REP 103).

Sliding mode (modified from Stotsky and Hu, 1999; method notes, section
"Control"). The pure law (5.1) is ``delta = -gamma * sign(psi - psi_d) + ff``;
the boundary layer ``Phi`` replaces ``sign`` by ``sat(. / Phi)`` (5.3)::

    gamma = v * (a11/v * |beta| + a12/v^2 * |dpsi/dt| + |beta| * a0 * |dpsi/dt| / |v|)
            + gamma0 / 2                                                     (5.2)
    delta = -gamma * sat((psi - psi_d) / Phi) + ff                           (5.3)

with ``ff = v * dpsi_d/dt`` as the study writes it ("study"), or the
dimensionally consistent kinematic-bicycle term
``ff = wheelbase * dpsi_d/dt / max(v, min_speed)`` ("kinematic"). The study's
term has units of rad/s * m/s, not rad: at 5 m/s on a 10 m radius it asks for
about 2.5 rad of steering where the bicycle needs 0.026 rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeAlias

from avapp.configload import Settings, require, setting
from avapp.errors import ConfigError
from avapp.messages import VehicleState
from avapp.pipeline.path import Path, Projection, wrap_angle

FEEDFORWARD_STUDY = "study"
FEEDFORWARD_KINEMATIC = "kinematic"
FEEDFORWARDS = (FEEDFORWARD_STUDY, FEEDFORWARD_KINEMATIC)

# Below this distance (m) the bearing to the look-ahead point is meaningless
# (the point has collapsed onto the car at the route end): use the path tangent.
_MIN_BEARING_DISTANCE_M = 1e-3


def sat(x: float) -> float:
    """Clip ``x`` to [-1, 1]."""
    return max(-1.0, min(1.0, x))


def _finite(x: float) -> bool:
    return math.isfinite(x)


@dataclass(frozen=True, slots=True, kw_only=True)
class SlidingModeParams(Settings):
    """Tunables of the sliding-mode law (5.2)-(5.3): ``[control.<profile>.sliding]``.

    The vehicle geometry (wheelbase, steering limit) is not here: the
    controller takes it from the vehicle profile. The profiles'
    values are in ``avapp.profiles``.
    """

    lookahead_m: float = setting(
        unit="m", above=0.0, help="L: arc length from the closest path point to the followed point"
    )
    a11: float = setting(unit="1", min=0.0, help="eq. 5.2 gain on |beta|")
    a12: float = setting(unit="m", min=0.0, help="eq. 5.2 gain on |r| / v")
    a0: float = setting(unit="s", min=0.0, help="eq. 5.2 gain on |beta| |r|")
    boundary_layer: float = setting(unit="rad", above=0.0, help="Phi: the heading error at which sat() saturates")
    gamma0: float = setting(unit="rad", min=0.0, help="base gain: gamma >= gamma0 / 2")
    feedforward: str = setting(
        FEEDFORWARD_KINEMATIC,
        choices=FEEDFORWARDS,
        help='"study" = v dpsi_d/dt as written; "kinematic" = wheelbase dpsi_d/dt / v',
    )
    min_speed_mps: float = setting(unit="m/s", above=0.0, help="guard on every division by v")
    heading_rate_filter_s: float = setting(
        unit="s", min=0.0, help="time constant of the low-pass on dpsi_d/dt, 0 = unfiltered"
    )


def _check_geometry(wheelbase_m: float, max_steer_rad: float) -> None:
    """The vehicle geometry a controller is given (the vehicle profile checks its own ranges)."""
    require(_finite(wheelbase_m) and wheelbase_m > 0, "wheelbase_m", wheelbase_m, "> 0")
    require(_finite(max_steer_rad) and 0 < max_steer_rad < math.pi / 2, "max_steer_rad", max_steer_rad, "in (0, pi/2)")


def sliding_gain(speed_mps: float, sideslip_rad: float, yaw_rate_radps: float, params: SlidingModeParams) -> float:
    """Switching gain gamma (rad), eq. 5.2, as written::

        gamma = v * (a11/v * |beta| + a12/v^2 * |r| + |beta| * a0 * |r| / |v|) + gamma0/2

    with ``v`` replaced by ``max(|v|, min_speed_mps)`` throughout. The guard is
    needed at v -> 0, where the ``a12 * |r| / v`` term (what remains of
    ``v * a12/v^2``) blows up; the other terms stay bounded. Using |v| keeps
    gamma >= gamma0/2 > 0 when reversing.
    """
    v = max(abs(speed_mps), params.min_speed_mps)
    b = abs(sideslip_rad)
    r = abs(yaw_rate_radps)
    return v * (params.a11 / v * b + params.a12 / (v * v) * r + b * params.a0 * r / v) + 0.5 * params.gamma0


def sliding_feedforward(
    desired_heading_rate_radps: float, speed_mps: float, params: SlidingModeParams, *, wheelbase_m: float
) -> float:
    """Feed-forward term of eq. 5.3 (rad): "study" ``v * dpsi_d/dt`` or
    "kinematic" ``wheelbase * dpsi_d/dt / max(v, min_speed)``."""
    if params.feedforward == FEEDFORWARD_STUDY:
        return speed_mps * desired_heading_rate_radps
    return wheelbase_m * desired_heading_rate_radps / max(speed_mps, params.min_speed_mps)


def sliding_mode_steer(
    heading_rad: float,
    desired_heading_rad: float,
    desired_heading_rate_radps: float,
    speed_mps: float,
    sideslip_rad: float,
    yaw_rate_radps: float,
    params: SlidingModeParams,
    *,
    wheelbase_m: float,
) -> float:
    """Unclipped steering angle (rad, + left), eq. 5.3 with the boundary layer::

        delta = -gamma * sat(wrap(psi - psi_d) / Phi) + ff

    ``wrap`` maps the heading error into (-pi, pi]; gamma is eq. 5.2 and ff
    is :func:`sliding_feedforward` (``wheelbase_m`` in m). The caller clips
    to the steering limit.
    """
    gamma = sliding_gain(speed_mps, sideslip_rad, yaw_rate_radps, params)
    error = wrap_angle(heading_rad - desired_heading_rad)
    return -gamma * sat(error / params.boundary_layer) + sliding_feedforward(
        desired_heading_rate_radps, speed_mps, params, wheelbase_m=wheelbase_m
    )


@dataclass(frozen=True, slots=True)
class LateralOutput:
    """One lateral control step.

    ``steer_angle_rad``: command clipped to +-max_steer (rad, + left);
    ``steer_unclipped_rad``: before the clip; ``saturated``: the clip is
    active (|unclipped| >= max_steer); ``desired_heading_rad``: bearing of the
    look-ahead point from the CG (rad, (-pi, pi]); ``lookahead_xy``: the
    look-ahead point (m); ``lookahead_s_m``: its arc length (m);
    ``projection``: closest point of the path to the CG.
    """

    steer_angle_rad: float
    steer_unclipped_rad: float
    saturated: bool
    desired_heading_rad: float
    lookahead_xy: tuple[float, float]
    lookahead_s_m: float
    projection: Projection


def _bearing(state: VehicleState, path: Path, point: tuple[float, float], s_m: float) -> float:
    dx = point[0] - state.x_m
    dy = point[1] - state.y_m
    if dx * dx + dy * dy < _MIN_BEARING_DISTANCE_M * _MIN_BEARING_DISTANCE_M:
        return path.heading_at(s_m)
    return math.atan2(dy, dx)


def _output(
    unclipped: float,
    max_steer_rad: float,
    *,
    desired_heading_rad: float,
    lookahead_xy: tuple[float, float],
    lookahead_s_m: float,
    projection: Projection,
) -> LateralOutput:
    """Clip the steering demand and package one step's result."""
    return LateralOutput(
        steer_angle_rad=max(-max_steer_rad, min(max_steer_rad, unclipped)),
        steer_unclipped_rad=unclipped,
        saturated=abs(unclipped) >= max_steer_rad,
        desired_heading_rad=desired_heading_rad,
        lookahead_xy=lookahead_xy,
        lookahead_s_m=lookahead_s_m,
        projection=projection,
    )


class SlidingModeController:
    """Sliding-mode path follower, eqs. 5.2-5.3.

    Each step: project the CG on the path (searching around the previous
    segment; the whole path on the first step and after :meth:`reset`),
    take the point at arc length ``s + L`` (clamped to the route end), aim
    ``psi_d = atan2`` from the CG towards it, and differentiate the
    unwrapped psi_d between steps, ``dpsi_d/dt = (psi_d[k] - psi_d[k-1]) /
    (t[k] - t[k-1])`` (0 on the first step and when dt <= 0), low-passed with
    ``y += (1 - exp(-dt/tau)) * (x - y)`` (a zero-dt step leaves the filter
    output unchanged; with tau = 0 the rate is then 0).

    ``wheelbase_m`` (m) enters the kinematic feed-forward; the output is
    clipped to +-``max_steer_rad`` (rad): both from the vehicle profile.

    State: hint segment index, last unwrapped psi_d (rad), last now_s (s),
    filtered dpsi_d/dt (rad/s).
    """

    def __init__(self, params: SlidingModeParams, *, wheelbase_m: float, max_steer_rad: float) -> None:
        _check_geometry(wheelbase_m, max_steer_rad)
        self.params = params
        self.wheelbase_m = wheelbase_m
        self.max_steer_rad = max_steer_rad
        self.reset()

    def reset(self) -> None:
        """Forget the hint and the heading-rate history."""
        self._hint: int | None = None
        self._last_psi_d: float | None = None
        self._last_now_s = 0.0
        self._rate_radps = 0.0

    @property
    def desired_heading_rate_radps(self) -> float:
        """Filtered dpsi_d/dt of the last step (rad/s)."""
        return self._rate_radps

    def _heading_rate(self, psi_d: float, now_s: float) -> float:
        last = self._last_psi_d
        if last is None:
            self._last_psi_d = psi_d
            self._last_now_s = now_s
            return 0.0
        dt = now_s - self._last_now_s
        if dt <= 0.0:
            if dt < 0.0:  # clock went back (replay restart): start differencing afresh
                self._last_psi_d = psi_d
                self._last_now_s = now_s
            # dt = 0: keep the old sample so the next difference spans both steps.
            if self.params.heading_rate_filter_s == 0.0:
                self._rate_radps = 0.0
            return self._rate_radps
        unwrapped = last + wrap_angle(psi_d - last)
        raw = (unwrapped - last) / dt
        tau = self.params.heading_rate_filter_s
        if tau > 0.0:
            self._rate_radps += (1.0 - math.exp(-dt / tau)) * (raw - self._rate_radps)
        else:
            self._rate_radps = raw
        self._last_psi_d = unwrapped
        self._last_now_s = now_s
        return self._rate_radps

    def step(self, state: VehicleState, path: Path, now_s: float) -> LateralOutput:
        """One control step at time ``now_s`` (s)."""
        p = self.params
        proj = path.project(state.x_m, state.y_m, hint_index=self._hint)
        self._hint = proj.index
        s_la = min(proj.s_m + p.lookahead_m, path.length_m)
        la = path.point_at(s_la)
        psi_d = _bearing(state, path, la, s_la)
        rate = self._heading_rate(psi_d, now_s)
        unclipped = sliding_mode_steer(
            state.yaw_rad,
            psi_d,
            rate,
            state.speed_mps,
            state.sideslip_rad,
            state.yaw_rate_radps,
            p,
            wheelbase_m=self.wheelbase_m,
        )
        return _output(
            unclipped,
            self.max_steer_rad,
            desired_heading_rad=psi_d,
            lookahead_xy=la,
            lookahead_s_m=s_la,
            projection=proj,
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class PurePursuitParams(Settings):
    """Tunables of pure pursuit: ``[control.<profile>.pursuit]``, ``Ld = max(lookahead_m, gain * |v|)``.

    The vehicle geometry is the controller's, from the vehicle profile.
    """

    lookahead_m: float = setting(unit="m", above=0.0, help="minimum look-ahead distance")
    lookahead_gain_s: float = setting(
        0.0, unit="s", min=0.0, help="look-ahead growth with speed, Ld = max(lookahead_m, gain x |v|); 0 = fixed"
    )


def pure_pursuit_steer(alpha_rad: float, lookahead_m: float, wheelbase_m: float) -> float:
    """Classic pure pursuit (rad, + left): ``delta = atan(2 W sin(alpha) / Ld)``.

    ``alpha``: bearing of the look-ahead point in the body frame (rad, + left);
    ``2 sin(alpha) / Ld`` is the curvature of the circle tangent to the
    heading through the look-ahead point at distance Ld.
    """
    return math.atan(2.0 * wheelbase_m * math.sin(alpha_rad) / lookahead_m)


class PurePursuitController:
    """Pure pursuit from the centre of gravity.

    The look-ahead point is at arc length ``s + Ld`` (clamped to the route
    end), ``Ld = max(lookahead_m, gain * |v|)``; alpha is its bearing from the
    CG relative to the heading, and ``delta = atan(2 W sin(alpha) / Ld)``.

    Choice: the geometry is taken at the CG, where the state is, not at the
    rear axle (where pure pursuit is exact) because that needs lr, which the
    state does not carry. For a kinematic bicycle the CG path curvature is
    ``sin(beta) / lr`` rather than ``tan(delta) / W``; for small steering
    the difference is second order. The Ld in the formula is the nominal
    look-ahead, not the measured chord, so the gain does not grow as the
    look-ahead point collapses onto the route end. ``wheelbase_m`` (m, the
    W above) and ``max_steer_rad`` (rad, the output clip) come from the
    vehicle profile.
    """

    def __init__(self, params: PurePursuitParams, *, wheelbase_m: float, max_steer_rad: float) -> None:
        _check_geometry(wheelbase_m, max_steer_rad)
        self.params = params
        self.wheelbase_m = wheelbase_m
        self.max_steer_rad = max_steer_rad
        self.reset()

    def reset(self) -> None:
        """Forget the projection hint."""
        self._hint: int | None = None

    def step(self, state: VehicleState, path: Path, now_s: float) -> LateralOutput:
        """One control step (``now_s`` is unused: pure pursuit is memoryless)."""
        del now_s
        p = self.params
        proj = path.project(state.x_m, state.y_m, hint_index=self._hint)
        self._hint = proj.index
        ld = max(p.lookahead_m, p.lookahead_gain_s * abs(state.speed_mps))
        s_la = min(proj.s_m + ld, path.length_m)
        la = path.point_at(s_la)
        bearing = _bearing(state, path, la, s_la)
        unclipped = pure_pursuit_steer(wrap_angle(bearing - state.yaw_rad), ld, self.wheelbase_m)
        return _output(
            unclipped,
            self.max_steer_rad,
            desired_heading_rad=bearing,
            lookahead_xy=la,
            lookahead_s_m=s_la,
            projection=proj,
        )


LateralController: TypeAlias = SlidingModeController | PurePursuitController

LATERAL_CONTROLLERS = ("sliding", "pursuit")


def make_lateral_controller(
    name: str,
    sliding: SlidingModeParams,
    pursuit: PurePursuitParams,
    *,
    wheelbase_m: float,
    max_steer_rad: float,
) -> LateralController:
    """Build the lateral controller named ``name`` ("sliding" or "pursuit") for a car of this geometry."""
    if name == "sliding":
        return SlidingModeController(sliding, wheelbase_m=wheelbase_m, max_steer_rad=max_steer_rad)
    if name == "pursuit":
        return PurePursuitController(pursuit, wheelbase_m=wheelbase_m, max_steer_rad=max_steer_rad)
    raise ConfigError(f"lateral controller = {name!r} is unknown: must be one of {LATERAL_CONTROLLERS}")
