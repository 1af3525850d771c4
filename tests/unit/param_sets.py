"""Controller parameter sets the unit tests' hand calculations are written against.

Written out here rather than taken from ``avapp.profiles`` so that retuning a
profile does not move the expected numbers of these tests.
"""

from __future__ import annotations

from avapp.pipeline.lateral import PurePursuitParams, SlidingModeParams
from avapp.pipeline.longitudinal import SpeedParams

# A 1:10-like car's geometry, given to the controllers.
WHEELBASE_M = 0.26
MAX_STEER_RAD = 0.35

# The study's validation values, unfiltered heading rate, the study's feed-forward.
STUDY_SLIDING = SlidingModeParams(
    lookahead_m=2.0,
    a11=2.0,
    a12=0.2,
    a0=1.0,
    boundary_layer=0.4,
    gamma0=2.0,
    feedforward="study",
    min_speed_mps=0.5,
    heading_rate_filter_s=0.0,
)

PURSUIT = PurePursuitParams(lookahead_m=1.0, lookahead_gain_s=0.4)

SPEED = SpeedParams(
    gamma_p_per_s=2.5,
    top_speed_mps=5.0,
    max_accel_mps2=3.0,
    max_decel_mps2=5.0,
    kp_duty_per_mps=0.05,
    ki_duty_per_m=0.05,
    feedforward_duty_per_mps=0.1,
    max_duty=0.6,
    min_duty=-0.3,
    integral_limit_duty=0.2,
)
