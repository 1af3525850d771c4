"""The constants a11, a12, a0 of the sliding-mode gain (eq. 5.2), derived from a vehicle's parameters.

The switching gain of eq. 5.2 (``avapp.pipeline.lateral.sliding_gain``) is::

    gamma = a11 |beta| + a12 |r| / v + a0 |beta| |r| + gamma0 / 2

and its first three terms must bound the equivalent steering: the steering
angle that holds the yaw rate, so that the switching term can always supply
it. The study defines the constants "using the car geometric and physic true
parameters"; here they come from the vehicle profile (docs/sliding-gains.md
has the derivation and the numbers):

- a11, a12 from the linear single-track model's yaw-moment balance
  ``lf Cf alpha_f = lr Cr alpha_r`` with ``alpha_f = delta - beta - lf r / v``
  and ``alpha_r = -beta + lr r / v``::

      delta_eq = beta (lf Cf - lr Cr) / (lf Cf) + (r / v) (lf^2 Cf + lr^2 Cr) / (lf Cf)

  so ``a11 = |lf Cf - lr Cr| / (lf Cf)`` (1) and ``a12 = (lf^2 Cf + lr^2 Cr)
  / (lf Cf)`` (m; the wheelbase for a neutral-steer car: the kinematic term).
- a0 (s) as the smallest coefficient for which the bound covers the
  steering of the simulator's nonlinear steady states (magic-formula tyres,
  combined slip, load transfer: ``avapp.sim.vehicle_model``) over the
  operating envelope: speeds from the controller's ``min_speed_mps`` to the
  profile's ``top_speed_mps``, centripetal acceleration ``v r`` up to the
  watchdog's ``max_lateral_accel_mps2`` (the steering cap it enforces) and
  the steering up to ``max_steer_rad``.

A design-time tool: the profiles (``avapp.profiles``) hold the rounded
numbers, the car never imports this module, and
``python -m avapp.pipeline.sliding_gains [--vehicle NAME]`` re-derives them
after a vehicle's parameters change.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from avapp.errors import ConfigError
from avapp.sim.vehicle_model import VehicleModel, peak_slip, vehicle_model
from avapp.vehicle import VehicleParams

# Printed and stored precision of the derived constants (decimals).
GAIN_DECIMALS = 3
# The envelope's grid: speeds from min to top, and per speed this many equal
# steps of lateral acceleration up to the cap (continuation from low to high).
SPEED_SAMPLES = 15
ACCEL_SAMPLES = 20
# Newton on the steady state: residuals are forces over the weight (and the
# yaw moment over weight x wheelbase); 1e-12 is far below any figure printed.
_NEWTON_TOLERANCE = 1e-12
_NEWTON_MAX_ITERATIONS = 40
_JACOBIAN_STEP = 1e-7


@dataclass(frozen=True, slots=True)
class Envelope:
    """The operating states a0 must cover.

    ``min_speed_mps`` .. ``top_speed_mps`` (m/s): the speed range;
    ``max_lateral_accel_mps2`` (m/s^2): the cap on the centripetal
    acceleration ``v r``; ``accel_source``: where that cap comes from (printed).
    The steering limit is the vehicle's ``max_steer_rad``.
    """

    min_speed_mps: float
    top_speed_mps: float
    max_lateral_accel_mps2: float
    accel_source: str = "watchdog.max_lateral_accel_mps2"

    def __post_init__(self) -> None:
        if not 0.0 < self.min_speed_mps <= self.top_speed_mps:
            raise ConfigError(
                f"envelope speeds must satisfy 0 < min ({self.min_speed_mps}) <= top ({self.top_speed_mps}) m/s"
            )
        if not self.max_lateral_accel_mps2 > 0.0:
            raise ConfigError(f"envelope lateral acceleration must be > 0, got {self.max_lateral_accel_mps2}")


@dataclass(frozen=True, slots=True)
class SteadyState:
    """A steady turn to the left of the simulated car.

    ``speed_mps``: |velocity| at the CG (the state's ``speed_mps``);
    ``lateral_accel_mps2``: centripetal acceleration ``v r``; ``sideslip_rad``:
    beta = atan(vy / vx); ``yaw_rate_radps``: r; ``steer_rad``: the front
    wheel angle that holds the turn; ``wheel_speed_mps``: the rear tread
    speed (the traction that balances drag and the front's drag component).
    """

    speed_mps: float
    lateral_accel_mps2: float
    sideslip_rad: float
    yaw_rate_radps: float
    steer_rad: float
    wheel_speed_mps: float


@dataclass(frozen=True, slots=True)
class SlidingGains:
    """The derived constants and what the derivation saw.

    ``a11`` (1), ``a12`` (m), ``a0`` (s): unrounded. ``states``: the
    nonlinear steady states sampled; ``unreached``: grid points with no steady
    state within the steering limit (or past a tyre's peak);
    ``sideslip_sign_speed_mps``: the speed at which the linear model's
    steady-state sideslip changes sign (above it the |beta| term loses the
    slack that covers the tyres' nonlinearity here).
    """

    vehicle: str
    envelope: Envelope
    a11: float
    a12: float
    a0: float
    states: tuple[SteadyState, ...]
    unreached: int
    sideslip_sign_speed_mps: float

    @property
    def rounded(self) -> tuple[float, float, float]:
        """(a11, a12, a0) to ``GAIN_DECIMALS``: a11, a12 to the nearest, a0 up (it must still cover)."""
        scale = 10**GAIN_DECIMALS
        a0 = math.ceil(self.a0 * scale - 1e-9) / scale if math.isfinite(self.a0) else math.inf
        return round(self.a11, GAIN_DECIMALS), round(self.a12, GAIN_DECIMALS), a0


def linear_gains(params: VehicleParams) -> tuple[float, float]:
    """(a11 [1], a12 [m]) from the linear yaw-moment balance (module docstring)."""
    lf, lr = params.cg_to_front_m, params.cg_to_rear_m
    cf, cr = params.cornering_stiffness_front_n_per_rad, params.cornering_stiffness_rear_n_per_rad
    moment_front = lf * cf
    return abs(moment_front - lr * cr) / moment_front, (lf * lf * cf + lr * lr * cr) / moment_front


def sideslip_sign_speed_mps(params: VehicleParams) -> float:
    """The speed (m/s) at which the linear steady-state sideslip ``lr / R - m v^2 lf / (L Cr R)`` is 0."""
    return math.sqrt(
        params.wheelbase_m
        * params.cornering_stiffness_rear_n_per_rad
        * params.cg_to_rear_m
        / (params.mass_kg * params.cg_to_front_m)
    )


def gain_bound_rad(a11: float, a12: float, a0: float, state: SteadyState) -> float:
    """The gain terms of eq. 5.2 without gamma0 / 2 at a state (rad)."""
    beta = abs(state.sideslip_rad)
    r = abs(state.yaw_rate_radps)
    return a11 * beta + a12 * r / state.speed_mps + a0 * beta * r


def _residual(model: VehicleModel, speed_mps: float, accel_mps2: float, x: Sequence[float]) -> tuple[float, ...]:
    """Force and moment balance of a steady turn (the world's substep with zero accelerations).

    ``x`` = (beta, delta, wheel speed). The loads are those of the steady
    acceleration (ax, ay) = (-r vy, r vx), the value the suspension lag settles to.
    """
    beta, delta, wheel_mps = x
    vx = speed_mps * math.cos(beta)
    vy = speed_mps * math.sin(beta)
    r = accel_mps2 / speed_mps
    loads = model.loads(-r * vy, r * vx)
    cos_d, sin_d = math.cos(delta), math.sin(delta)
    fx_rear, _, fy_front, fy_rear, fx_front = model.tires(vx, vy, r, cos_d, sin_d, wheel_mps, loads)
    front_y = fx_front * sin_d + fy_front * cos_d
    force_x = fx_rear + model.resistance(vx, loads[1]) + fx_front * cos_d - fy_front * sin_d
    force_y = front_y + fy_rear
    mass_kg = model.params.mass_kg
    weight_n = model.weight_n
    return (
        (force_x + mass_kg * r * vy) / weight_n,
        (force_y - mass_kg * r * vx) / weight_n,
        (model.lf * front_y - model.lr * fy_rear) / (weight_n * model.params.wheelbase_m),
    )


def _solve3(jac: list[list[float]], rhs: Sequence[float]) -> tuple[float, float, float] | None:
    """Cramer's rule for a 3 x 3 system; None when singular."""

    def det(m: list[list[float]]) -> float:
        return (
            m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
        )

    d = det(jac)
    if not math.isfinite(d) or abs(d) < 1e-300:
        return None
    out = []
    for j in range(3):
        m = [[rhs[i] if k == j else jac[i][k] for k in range(3)] for i in range(3)]
        out.append(det(m) / d)
    return out[0], out[1], out[2]


def _linear_guess(params: VehicleParams, speed_mps: float, accel_mps2: float) -> tuple[float, float, float]:
    """The linear single-track steady state: beta, delta (Ackermann plus understeer) and the wheel speed."""
    r = accel_mps2 / speed_mps
    rear_force_n = params.mass_kg * accel_mps2 * params.cg_to_front_m / params.wheelbase_m
    beta = params.cg_to_rear_m * r / speed_mps - rear_force_n / params.cornering_stiffness_rear_n_per_rad
    delta = params.wheelbase_m * r / speed_mps + params.understeer_gradient_rad_per_mps2 * accel_mps2
    return beta, delta, speed_mps


def steady_state(
    params: VehicleParams,
    speed_mps: float,
    lateral_accel_mps2: float,
    guess: SteadyState | None = None,
) -> SteadyState | None:
    """The simulator's steady left turn at this speed (m/s) and centripetal acceleration (m/s^2).

    Newton on (beta, delta, wheel speed) for the three balances (longitudinal
    and lateral force, yaw moment), from ``guess`` or the linear steady
    state. The motor is assumed to give the traction the turn needs (the
    wheel speed is solved for). None when Newton does not converge (past the
    tyres' limit) or the solution has an axle past its force peak (the
    unstable branch).
    """
    model = vehicle_model(params)
    x = (
        [guess.sideslip_rad, guess.steer_rad, guess.wheel_speed_mps]
        if guess is not None
        else list(_linear_guess(params, speed_mps, lateral_accel_mps2))
    )
    steps = (_JACOBIAN_STEP, _JACOBIAN_STEP, _JACOBIAN_STEP * max(1.0, speed_mps))
    for _ in range(_NEWTON_MAX_ITERATIONS):
        f = _residual(model, speed_mps, lateral_accel_mps2, x)
        if max(abs(v) for v in f) < _NEWTON_TOLERANCE:
            return _checked(model, speed_mps, lateral_accel_mps2, x)
        jac = [[0.0] * 3 for _ in range(3)]
        for j in range(3):
            xp = list(x)
            xp[j] += steps[j]
            fp = _residual(model, speed_mps, lateral_accel_mps2, xp)
            for i in range(3):
                jac[i][j] = (fp[i] - f[i]) / steps[j]
        dx = _solve3(jac, f)
        if dx is None:
            return None
        x = [x[i] - dx[i] for i in range(3)]
        if not all(math.isfinite(v) for v in x) or abs(x[0]) > 1.0 or abs(x[1]) > 1.5:
            return None
    return None


def _checked(model: VehicleModel, speed_mps: float, accel_mps2: float, x: Sequence[float]) -> SteadyState | None:
    """The state, or None when an axle's normalised slip is past the magic formula's peak."""
    beta, delta, wheel_mps = x
    vx = speed_mps * math.cos(beta)
    vy = speed_mps * math.sin(beta)
    r = accel_mps2 / speed_mps
    blend = model.v_blend_mps
    v_long_front = vx * math.cos(delta) + (vy + model.lf * r) * math.sin(delta)
    v_lat_front = -vx * math.sin(delta) + (vy + model.lf * r) * math.cos(delta)
    front = model.norm_front * abs(v_lat_front) / max(abs(v_long_front), blend)
    denom = max(abs(vx), blend)
    rear = math.hypot(model.norm_long * (wheel_mps - vx) / denom, model.norm_rear * (vy - model.lr * r) / denom)
    if max(front, rear) > peak_slip(model.c_shape, model.e_curv):
        return None
    return SteadyState(
        speed_mps=speed_mps,
        lateral_accel_mps2=accel_mps2,
        sideslip_rad=math.atan2(vy, vx),
        yaw_rate_radps=r,
        steer_rad=delta,
        wheel_speed_mps=wheel_mps,
    )


def envelope_states(params: VehicleParams, envelope: Envelope) -> tuple[tuple[SteadyState, ...], int]:
    """The steady states over the envelope's grid and the number of grid points not reached.

    At each of ``SPEED_SAMPLES`` speeds, ``ACCEL_SAMPLES`` equal steps of
    lateral acceleration up to ``min(cap, v^2 tan(max_steer) / L)`` (the
    kinematic reach of full lock), each solved from the previous one; the
    first step beyond the steering limit or the tyres ends that speed.
    """
    states: list[SteadyState] = []
    unreached = 0
    reach_per_m = math.tan(params.max_steer_rad) / params.wheelbase_m
    span = envelope.top_speed_mps - envelope.min_speed_mps
    for i in range(SPEED_SAMPLES):
        speed = envelope.min_speed_mps + span * i / (SPEED_SAMPLES - 1)
        top_accel = min(envelope.max_lateral_accel_mps2, speed * speed * reach_per_m)
        previous: SteadyState | None = None
        for k in range(1, ACCEL_SAMPLES + 1):
            state = steady_state(params, speed, top_accel * k / ACCEL_SAMPLES, previous)
            if state is None or abs(state.steer_rad) > params.max_steer_rad:
                unreached += ACCEL_SAMPLES - k + 1
                break
            states.append(state)
            previous = state
    return tuple(states), unreached


def required_a0(a11: float, a12: float, states: Sequence[SteadyState]) -> float:
    """The smallest a0 (s) with ``a11 |beta| + a12 |r| / v + a0 |beta| |r| >= |delta|`` at every state.

    0 when the linear terms already cover every state; inf when a state needs
    more with ``beta r = 0`` (no a0 can cover it).
    """
    need = 0.0
    for state in states:
        excess = abs(state.steer_rad) - gain_bound_rad(a11, a12, 0.0, state)
        if excess <= 0.0:
            continue
        product = abs(state.sideslip_rad) * abs(state.yaw_rate_radps)
        need = max(need, excess / product if product > 0.0 else math.inf)
    return need


def derive_gains(params: VehicleParams, envelope: Envelope) -> SlidingGains:
    """a11, a12 from the linear model and a0 over the envelope's nonlinear steady states."""
    a11, a12 = linear_gains(params)
    states, unreached = envelope_states(params, envelope)
    return SlidingGains(
        vehicle=params.name,
        envelope=envelope,
        a11=a11,
        a12=a12,
        a0=required_a0(a11, a12, states),
        states=states,
        unreached=unreached,
        sideslip_sign_speed_mps=sideslip_sign_speed_mps(params),
    )


def tightest_state(gains: SlidingGains, a11: float, a12: float, a0: float) -> tuple[SteadyState, float]:
    """The sampled state with the least relative margin ``bound / |delta| - 1`` and that margin."""
    best: tuple[SteadyState, float] | None = None
    for state in gains.states:
        steer = abs(state.steer_rad)
        if steer == 0.0:
            continue
        margin = gain_bound_rad(a11, a12, a0, state) / steer - 1.0
        if best is None or margin < best[1]:
            best = (state, margin)
    if best is None:
        raise ConfigError(f"vehicle {gains.vehicle!r}: no steady state in the envelope")
    return best


def format_report(params: VehicleParams, gains: SlidingGains, gamma0_rad: float, current: Sequence[float]) -> str:
    """The derivation's inputs and results as a small table (the CLI's output)."""
    env = gains.envelope
    lf, lr = params.cg_to_front_m, params.cg_to_rear_m
    cf, cr = params.cornering_stiffness_front_n_per_rad, params.cornering_stiffness_rear_n_per_rad
    a11, a12, a0 = gains.rounded
    state, margin = tightest_state(gains, a11, a12, a0)
    largest = max(gain_bound_rad(a11, a12, a0, s) for s in gains.states)
    rows = [
        f"vehicle {params.name}",
        "inputs",
        f"  lf, lr                        {lf:.4g}, {lr:.4g} m (wheelbase {params.wheelbase_m:.4g} m)",
        f"  Cf, Cr                        {cf:.6g}, {cr:.6g} N/rad",
        f"  lf Cf, lr Cr                  {lf * cf:.6g}, {lr * cr:.6g} N m/rad",
        f"  mass, mu, max steer           {params.mass_kg:.6g} kg, {params.tire_friction_coeff:.4g},"
        f" {params.max_steer_rad:.4g} rad",
        f"  envelope speed                {env.min_speed_mps:.4g} .. {env.top_speed_mps:.4g} m/s",
        f"  envelope v r                  <= {env.max_lateral_accel_mps2:.4g} m/s^2 ({env.accel_source})",
        "results",
        f"  a11 = |lf Cf - lr Cr| / lf Cf       {a11:.{GAIN_DECIMALS}f}    (config {current[0]:g})",
        f"  a12 = (lf^2 Cf + lr^2 Cr) / lf Cf   {a12:.{GAIN_DECIMALS}f} m  (config {current[1]:g})",
        f"  a0  = max excess / (|beta| |r|)     {a0:.{GAIN_DECIMALS}f} s  (config {current[2]:g})",
        f"  steady states                 {len(gains.states)} solved, {gains.unreached} beyond the steering"
        " limit or the tyres",
        f"  tightest state                v {state.speed_mps:.3g} m/s, v r {state.lateral_accel_mps2:.3g} m/s^2,"
        f" beta {state.sideslip_rad:+.4f} rad, r {state.yaw_rate_radps:.4f} rad/s,"
        f" delta {state.steer_rad:.4f} rad, bound {gain_bound_rad(a11, a12, a0, state):.4f} rad"
        f" ({margin:+.1%})",
        f"  largest bound                 {largest:.4f} rad (gamma0 / 2 = {0.5 * gamma0_rad:.4g} rad)",
        f"  sideslip changes sign at      {gains.sideslip_sign_speed_mps:.3g} m/s (linear steady state)",
    ]
    return "\n".join(rows)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m avapp.pipeline.sliding_gains",
        description="Derive the sliding-mode gain constants a11, a12, a0 (eq. 5.2) from a vehicle profile.",
    )
    parser.add_argument("--vehicle", action="append", metavar="NAME", help="profile to derive (default: all)")
    parser.add_argument("--config", metavar="PATH", help="a config file on top of the defaults")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="one config override")
    parser.add_argument("--top-speed", type=float, metavar="MPS", help="envelope top speed (default: the profile's)")
    parser.add_argument(
        "--lateral-accel",
        type=float,
        metavar="MPS2",
        help="envelope cap on v r (default: watchdog.max_lateral_accel_mps2)",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Print the derivation for each vehicle asked for; 2 on a configuration error."""
    args = _parser().parse_args(argv)
    # The configuration pulls in the whole application: only the CLI needs it.
    from avapp.config import load_config

    try:
        config = load_config(args.config, args.set)
        names = args.vehicle or sorted(config.vehicle)
        reports = []
        for name in names:
            params, control = config.vehicle_profile(name)
            cap = args.lateral_accel
            envelope = Envelope(
                min_speed_mps=control.sliding.min_speed_mps,
                top_speed_mps=args.top_speed if args.top_speed is not None else control.speed.top_speed_mps,
                max_lateral_accel_mps2=cap if cap is not None else config.watchdog.max_lateral_accel_mps2,
                accel_source="--lateral-accel" if cap is not None else "watchdog.max_lateral_accel_mps2",
            )
            gains = derive_gains(params, envelope)
            current = (control.sliding.a11, control.sliding.a12, control.sliding.a0)
            reports.append(format_report(params, gains, control.sliding.gamma0, current))
    except ConfigError as error:
        print(f"sliding_gains: {error}", file=sys.stderr)
        return 2
    print("\n\n".join(reports))
    return 0


if __name__ == "__main__":
    sys.exit(main())
