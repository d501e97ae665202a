"""CBF safety filter for any policy (paper: Collision Avoidance, as a filter).

Each step the filter admits the proposed action only if braking right after it keeps
the vehicle in the safe set: clearance from the obstacle points and from the space the
camera has not seen, the ground (barometric altitude), tilt, body rates and speed
(optionally the camera's field of view); otherwise it returns the nearest action that
does (OSQP, DAQP where OSQP stops short), or the brake when none does.  Leaving the task
area is not guarded (the vehicle does not know the map).  What it cannot guarantee:
disturbances and model error beyond the nominal model (the rows have no margin for
them other than ``r_safe``), obstacles never seen (inside the unseen-space bounds only
as far as those bound the speed), a wrong estimate (the visual-odometry velocity is held
when invalid).  The modules, in the order data flows through them:

=========================================  ===================================================
:mod:`~policies.safety_filter.estimate`    :class:`OnboardEstimate`: state and obstacle points
                                           from the observation alone
:mod:`~policies.safety_filter.model`       the CasADi brake, onboard rate loop and look-ahead
                                           barrier rows (why a look-ahead, what the brake is)
:mod:`~policies.safety_filter.qp`          :class:`SafetyFilter`: the QP on those rows (OSQP)
:mod:`~policies.safety_filter.policy`      :class:`SafePolicy`: any policy wearing the filter
:mod:`~policies.safety_filter.wrapper`     :class:`SafetyFilterWrapper`: the Gymnasium wrapper
:mod:`~policies.safety_filter.config`      :class:`SafetyFilterConfig`, :class:`FilterResult`
=========================================  ===================================================

Usage::

    env = gym.make("HuntForest-v0", action_type="ctbr")
    safe = SafePolicy(policies.load("dagger:checkpoints/dagger_all_ctbr/model.zip", env), env)
    safe.reset(0); a = safe.act(obs); safe.filter_stats, safe.last_change

    env = FlattenHuntObservation(SafetyFilterWrapper(gym.make("HuntForest-v0")))  # RL side

The filter's timings: ``python -m policies.bench`` (:func:`policies.bench.benchmark_filter`).
"""

from policies.safety_filter.config import (
    FIELD_FILTER_VERSIONS,
    FIELD_LONG_PERIOD_FILTER_VERSIONS,
    FILTER_VERSION,
    FILTER_VERSIONS,
    FORMULATIONS,
    LONG_PERIOD_FILTER_VERSIONS,
    FilterResult,
    SafetyFilterConfig,
    filter_version,
    long_period,
    publishes_disturbance,
    sqp_linearisations,
)
from policies.safety_filter.estimate import OnboardEstimate
from policies.safety_filter.model import brake_function, lookahead_function, onboard_rate_loop, packed_function
from policies.safety_filter.policy import SafePolicy
from policies.safety_filter.qp import SafetyFilter
from policies.safety_filter.wrapper import SafetyFilterWrapper

__all__ = [
    "FILTER_VERSION",
    "FILTER_VERSIONS",
    "FIELD_FILTER_VERSIONS",
    "publishes_disturbance",
    "filter_version",
    "long_period",
    "sqp_linearisations",
    "LONG_PERIOD_FILTER_VERSIONS",
    "FIELD_LONG_PERIOD_FILTER_VERSIONS",
    "FORMULATIONS",
    "SafetyFilterConfig",
    "FilterResult",
    "SafetyFilter",
    "OnboardEstimate",
    "SafePolicy",
    "SafetyFilterWrapper",
    "lookahead_function",
    "brake_function",
    "onboard_rate_loop",
    "packed_function",
]
