"""Settings of the safety filter and the result of one filter step."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = [
    "FILTER_VERSION",
    "FILTER_VERSIONS",
    "FIELD_FILTER_VERSIONS",
    "LONG_PERIOD_FILTER_VERSIONS",
    "FIELD_LONG_PERIOD_FILTER_VERSIONS",
    "SQP_HOLD_S",
    "hold_steps",
    "sqp_linearisations",
    "long_period",
    "publishes_disturbance",
    "filter_version",
    "FORMULATIONS",
    "DEFAULT_WEIGHTS",
    "N_UNSEEN",
    "SafetyFilterConfig",
    "FilterResult",
]

#: Raised whenever a change to the filter changes what it admits: the board's records of
#: filtered episodes carry it, and a ``--resume`` flies those of another version again.
#: 2: the safe set of tilt, rates, anchored unseen space and seen-range speed; 3: ground
#: returns out of the seen range, the accelerometer between odometry frames, the
#: desaturated thrusts brake, the surface below a down-looking camera rising toward the body.
#: 4: for the velocity type, the held odometry velocity and every return in the seen range again.
#: 5: the nearest rows from a local map of every return within 3 m, forgotten by distance
#: flown (``memory_travel``) or when seen through, not the 4 nearest of each frame for 3 s;
#: the brake backs away from points inside ``r_safe`` (``recovery_speed``).
#: 6: the nearest rows at least ``nearest_spacing`` apart (one per trunk, not four voxels of
#: the nearest one while a second trunk closes in unrowed); no point rows on the ground
#: (ground-band returns) and the TTC points' point ahead and spread on; the braking-distance
#: terminal row (``terminal_deceleration``).  7: the braking distance beside ``psi_1``, not
#: instead of it (every terminal row held).  8: under a forward camera the obstacle points'
#: rows stand for vertical columns (``column_above``: a trunk goes on beyond the part the
#: camera saw).  9: a return the local map forgets becomes unseen space (the plane beside
#: or behind comes in to it), and under a down-looking camera the points' rows are columns
#: from the ground up to them (a crown's side is below the returns seen on its top).
#: 10: ``memory_travel`` is the distance from where a return was seen, not the path
#: flown since (a sway in place under the brake forgets nothing).
#: The history of every version: ``CHANGELOG.md``.
FILTER_VERSION = 10
#: The version of the filter each action type flies: a change that leaves an action
#: type's filter as it was leaves its version (version 4 changed the velocity type only,
#: versions 5-10 every type).
FILTER_VERSIONS = {"thrusts": 10, "ctbr": 10, "velocity": 10}
#: The version each action type flies where the environment publishes a latency, a
#: command delay or disturbance bounds (``realism="field"`` or any of those knobs): the
#: filter's changes there leave the ideal world's filter value for value.  11: the
#: look-ahead starts from the estimate rolled through the commands in flight, the depth
#: points and the odometry are brought to the estimate's time, and the distance rows
#: carry the margins of the published mass, thrust, drag and wind bounds.  12: the thrust
#: ratio from the accelerometer (``OnboardEstimate.observe_thrust``) in the model and the
#: brake's thrust.  13: each look-ahead block's value now carries its margin (inside the
#: margin's band a row asks for recovery at the barrier rate, as inside ``r_safe``; with
#: the margin only along the look-ahead the expert's field flight through the dense
#: forest was infeasible at most steps).
#: 14 (velocity only): its brake offsets the vertical command for the thrust ratio
#: (``model.velocity_brake``): the onboard controller's proportional law sank on a weak
#: plant under the zero-velocity brake until the vehicle struck the floor.
#: 15 (velocity only): the thrust ratio is read for the velocity type too (its motors are
#: the onboard controller's law on the observation, which the filter replays); read as 1,
#: the brake's vertical offset was zero and the vehicle still sank to the floor.
#: 14 (16 velocity): where no action is safe and the body is below the ground clearance
#: (and the look-ahead's end margin), the brake climbs at ``recovery_speed``: the thrust
#: ratio's residual error left the brake's velocity loop a steady sink, which no velocity
#: loop climbs back from (zero thrust from a cruise struck the floor 8 s into the brake).
FIELD_FILTER_VERSIONS = {"thrusts": 14, "ctbr": 14, "velocity": 16}
#: The versions at control periods long enough to take more than one hold step
#: (:func:`sqp_linearisations`; below 40 Hz).  11: the look-ahead flies the action and
#: the brake as the vehicle does, each held for the control period (the brake's command
#: computed at the start of each period, RK4 steps of :data:`SQP_HOLD_S` inside: one
#: RK4 step of 100 ms through the 30 ms motor lag is beyond RK4's stability); the filter
#: linearises up to ``sqp_iterations`` times per :data:`SQP_HOLD_S` of the hold and brakes
#: where the rows at its solution miss by more than ``sqp_tol`` (at 10 Hz, two
#: linearisations of a one-step prediction and a continuous brake let the stress
#: suite's adversaries and PPO flip and strike the floor through the filter).
LONG_PERIOD_FILTER_VERSIONS = {"thrusts": 11, "ctbr": 11, "velocity": 11}
#: The same where the environment publishes a latency, a delay or bounds.
FIELD_LONG_PERIOD_FILTER_VERSIONS = {"thrusts": 15, "ctbr": 15, "velocity": 17}
#: The hold [s] each ``sqp_iterations`` linearisations cover: an action held longer is
#: linearised proportionally more often (a rate held 100 ms turns five times as far as at
#: 20 ms, and the rows' error in the action grows with it).
SQP_HOLD_S = 0.02


def hold_steps(period_s: float) -> int:
    """Hold steps in one control period of ``period_s`` [s]: one per :data:`SQP_HOLD_S`
    (at least one).  The look-ahead takes this many RK4 steps over a period (one step of
    a 100 ms hold is beyond RK4's stability through a 30 ms motor lag)."""
    return max(1, round(float(period_s) / SQP_HOLD_S))


def sqp_linearisations(sqp_iterations: int, period_s: float) -> int:
    """The most linearisations a filter step takes: ``sqp_iterations`` per hold step of
    the control period ``period_s`` [s] (:func:`hold_steps`)."""
    return int(sqp_iterations) * hold_steps(period_s)


def publishes_disturbance(env_kwargs=None) -> bool:
    """Whether an environment of the keywords ``env_kwargs`` publishes a latency, a
    command delay or disturbance bounds (its ``realism`` preset and knobs)."""
    from hunt_env.realism import KNOBS, resolve

    kwargs = dict(env_kwargs or {})
    r = resolve(kwargs.get("realism", "ideal"), **{k: kwargs[k] for k in KNOBS if k in kwargs})
    return r.max_latency > 0.0 or r.command_delay > 0.0 or r.bounds.any


def long_period(env_kwargs=None) -> bool:
    """Whether an environment of the keywords ``env_kwargs`` controls at a period long
    enough to take more linearisations a step (:func:`sqp_linearisations`)."""
    from hunt_env.env import DEFAULT_CTRL_FREQ

    freq = float(dict(env_kwargs or {}).get("ctrl_freq", DEFAULT_CTRL_FREQ))
    return hold_steps(1.0 / freq) > 1


def filter_version(action_type: str, env_kwargs=None) -> int:
    """The filter version of the action type ``action_type`` in an environment of the
    keywords ``env_kwargs``: :data:`FIELD_FILTER_VERSIONS` where it publishes a latency,
    a delay or bounds (:func:`publishes_disturbance`), else :data:`FILTER_VERSIONS`; at a
    long control period (:func:`long_period`) :data:`FIELD_LONG_PERIOD_FILTER_VERSIONS`
    and :data:`LONG_PERIOD_FILTER_VERSIONS` instead."""
    if action_type not in FILTER_VERSIONS:
        raise ValueError(f"no safety filter version for action type {action_type!r}; known: {tuple(FILTER_VERSIONS)}")
    field, long = publishes_disturbance(env_kwargs), long_period(env_kwargs)
    versions = {
        (False, False): FILTER_VERSIONS,
        (True, False): FIELD_FILTER_VERSIONS,
        (False, True): LONG_PERIOD_FILTER_VERSIONS,
        (True, True): FIELD_LONG_PERIOD_FILTER_VERSIONS,
    }[field, long]
    return versions[action_type]


FORMULATIONS = ("lookahead", "instant")
#: QP cost weights per input.  A unit of normalised ctbr collective is 2 g of thrust, a
#: unit of rate 6 rad/s; unweighted, the QP buys safety with collective (climbs, dives).
DEFAULT_WEIGHTS = {"ctbr": (10.0, 1.0, 1.0, 1.0), "thrusts": (1.0, 1.0, 1.0, 1.0), "velocity": (1.0, 1.0, 1.0, 1.0)}
#: Virtual points (left, right, behind, ahead, above) standing for the space the camera has not seen.
N_UNSEEN = 5


@dataclass(frozen=True)
class SafetyFilterConfig:
    """Settings of the filter (SI units; defaults from the expert's NMPC where shared).

    :param n_obstacles: points of least time to collision per step (the NMPC's 10).
    :param n_nearest: nearest points added to them: K = ``n_obstacles + n_nearest`` rows.
        The TTC ranking alone fills all ten with one cluster (on a wall, the points
        above-ahead while climbing) and can drop the point straight ahead.
    :param nearest_spacing: the nearest rows are picked nearest first, each at least this
        far [m] from those already picked (0: the ``n_nearest`` nearest voxels): four rows
        on the voxels of one trunk leave a second trunk beside it without a row while the
        vehicle closes in on it.
    :param r_safe: safety radius [m] (the NMPC's 0.6 m: 0.19 m collision radius plus
        margin for depth noise and estimator drift).
    :param cbf_rate: barrier rate ``lam`` [1/s] (the NMPC's 3).
    :param formulation: ``lookahead`` (default) or ``instant``
        (:mod:`policies.safety_filter.model`).
    :param lookahead_s: look-ahead ``T`` [s]: one control period of the action, then
        the brake.
    :param lookahead_steps: RK4 steps of the brake phase.
    :param check_points: times along the look-ahead where the condition is checked.
    :param brake_k_v: horizontal velocity gain of the brake [1/s].
    :param brake_k_vz: vertical velocity gain of the brake [1/s].
    :param brake_k_att: attitude gain of the brake [1/s].
    :param recovery_speed: where no action is safe and obstacle points lie inside
        ``r_safe``, the brake flies this horizontal speed away from them [m/s]
        (:meth:`SafetyFilter.recovery_velocity`) instead of holding still: held by the
        odometry's velocity beside a trunk, the vehicle drifts with the odometry's
        bias into it.  0: hold.
    :param brake_max_tilt: tilt limit of the brake [rad].
    :param brake_max_rate: the brake's roll/pitch rate command saturates (smoothly) at
        this [rad/s]; below ``rate_max`` so that the brake keeps the rate row.
    :param tilt_max: the tilt row keeps ``z_B . e_z >= cos(tilt_max)`` along the
        look-ahead [rad] (the board counts a flip beyond 85 deg; the expert tilts steeply
        chasing the ATV on HuntPursuit-v0, which the bound leaves room for); ``None``: no
        tilt row.
    :param rate_max: the rate row keeps ``|omega_xy| <= rate_max`` along the look-ahead
        [rad/s] (roll and pitch; the ``ctbr`` action reaches 6 per axis); ``None``: no
        rate row.
    :param speed_max: the speed row keeps ``|v| <= speed_max`` along the look-ahead [m/s],
        and below it the speed the brake stops from within the range the camera sees
        (``seen_deceleration``); ``None``: no speed row.
    :param seen_deceleration: the speed row's bound is at most ``sqrt(2 a (range -
        r_safe))`` with this ``a`` [m/s^2] (half the brake's, for the reaction and a
        tree hidden behind a nearer one, seen only when passed) and ``range`` the
        ``seen_range_quantile`` of the latest depth frame; ``None``: ``speed_max`` only.
    :param seen_range_quantile: see ``seen_deceleration`` (0.25: a quarter of the
        frame is nearer than ``range``; the ground fills the lower part of the frame).
    :param seen_speed_min: the seen-range bound never goes below this [m/s].
    :param ground_band: a return less than this above the barometric ground [m] is the
        ground's (the ground row's business) and does not shorten the seen range
        (``OnboardEstimate._seen_range``); ``None``: every return counts.  0.5 m: the
        barometer's bias (0.2 m standard deviation) with margin.  Thrust and rate
        commands only (the velocity type keeps every return).
    :param terminal_rate: ``lam_T`` [1/s] of the terminal rows ``psi_1 = h' + lam_T h >= 0``
        at the end of the look-ahead, where the brake may still be moving: the approach
        speed left toward each point must be one the brake stops from
        (``lam_T (d^2 - r^2) / (2 d)``).  The ground's terminal row; the points' and the
        unseen space's too when ``terminal_deceleration`` is ``None``.
    :param terminal_deceleration: ``a_T`` [m/s^2]: the points and the unseen space also
        get the braking-distance terminal row ``h_T = d - r_safe - max(0, s)^2 / (2 a_T)``
        with ``s`` the approach speed left at the end of the look-ahead (below the brake's
        deceleration once tilted, leaving margin for the lag and the odometry), beside
        ``psi_1``; ``None``: ``psi_1`` only.  ``psi_1`` relaxes where it is negative now, and
        a fast approach from afar always starts with it negative: alone, each step admits a
        little more approach than the brake can take out.  The braking distance alone
        admits tumbling flight that ``psi_1`` rejects, so both are held.
    :param depth_stride: pixel stride of the point cloud.
    :param fov_half_angle: the horizontal velocity is kept in a cone of this half angle
        about the heading (the depth camera's is 43.5 deg), ``|v_left| <= tan(a) v_fwd +
        fov_speed`` and ``v_fwd >= -fov_speed``: the vehicle does not fly fast where its
        camera has not looked.  ``None`` (default): off.  Opt-in: for a policy that flies
        sideways and spins, the extra rows conflict with the obstacle rows and the
        linearisation fails.
    :param fov_speed: speed allowed outside the cone [m/s].
    :param ground_clearance: the ground is a barrier this far below the body [m], from the
        barometric altitude (``None``: no ground row).  The forward camera does not see
        the ground under the vehicle.  0.9 m: the 0.19 m collision radius, the brake's
        overshoot arresting a fall and the barometer's bias (0.2 m standard deviation,
        walking).
    :param memory_s: how long a remembered return (the local map the nearest rows come
        from) is kept after it was seen [s] (moved by ``-v dt`` meanwhile).  30 s: a vehicle held by
        the brake within the camera's near range of a trunk never sees it again, and a
        trunk forgotten after a few seconds lets the proposal fly into it.
    :param memory_travel: a remembered return is also forgotten once the body is this
        far from where it was when the return was seen [m]: the dead-reckoned offsets
        drift with the distance flown.  The distance, not the path: a vehicle the brake
        holds, swaying in place between two rows inside ``r_safe``, would otherwise forget
        the obstacles beside it.
    :param memory_radius: only points nearer than this are remembered [m].
    :param map_voxel: the remembered returns keep one point per cube of this edge [m].
    :param carve_margin: a remembered point is dropped when the frame sees a return this
        much beyond it at its pixel [m] (the depth noise, a trunk's curvature).
    :param unseen_distance: virtual points this far to the left, right and back of the
        body (horizontal, at the current heading) stand for the space the forward camera
        has not seen: unseen is treated as occupied, which bounds the speed toward it
        to what the brake stops within ``D - r_safe`` (and, ``unseen_anchored``, the
        distance flown into it).  ``None``: off (and no point ahead, no plane below).
    :param column_above: each obstacle point's row stands for the vertical column through
        it, from the barometric ground up to this far above the point [m] (the row's
        point is the column's nearest to the body, so ``h`` and ``h'`` are the column's):
        trunks and walls reach the ground and rise above the part the camera saw, and a
        vehicle diving or climbing beside one sees its remembered points recede while the
        bark nears.  For a forward camera
        only: :class:`policies.safety_filter.ObservationFilter` keeps points under a camera
        pitched down beyond its field of view (it sees crowns from above).  ``None``: points.
    :param column_base: with ``column_above``, a point less than this above the
        barometric ground is not extended upward [m] (grass and ground returns just
        outside ``ground_band``, bushes): as columns, they would wall in a vehicle above them.
    :param unseen_ahead_distance: a fourth virtual point this far ahead [m], present only
        while the horizontal heading is outside the depth camera's view (the vehicle
        pitched beyond the vertical field of view, the camera on the ground or the sky):
        then the space ahead is not seen either.
    :param unseen_above_distance: a virtual point this far above [m]: the forward camera
        does not see above its vertical field of view, and a trunk goes on above the part
        of it that was seen; it bounds the climb rate (about 3 m/s).
    :param unseen_below_distance: for a camera pitched down beyond its vertical field of
        view (above the canopy), the ground row stands this far below [m] (less where the
        barometer puts the ground nearer): its frame's lower edge never reaches straight
        down, where the treetops are.
    :param below_slope: under a down-looking camera, a return at horizontal offset
        ``s`` within reach below the body bounds the plane below at its depth less
        ``below_slope * s`` [m/m]: the surface under the body, never in view, may rise
        toward it (a crown of radius 3 m seen 2.1 m off its top is 0.86 m below it).
    :param unseen_anchored: the left, right, behind (and below) planes stay put on the
        ground as the vehicle moves toward them and come back to their distance only as
        the camera sees the space (``OnboardEstimate._advance_unseen``); ``False``: they
        ride with the body, which bounds the speed into unseen space but not the distance.
    :param canopy_layer: a down-looking mount sees a crown from above, never its side at
        body height: a depth point less than this below the body [m] is lifted to body
        height (a column up to the body), so that a crown is not approached sideways.
    :param view_margin: the heading counts as in view only this far inside the camera's
        field-of-view edges [rad].
    :param ttc_max: TTC horizon of the point selection [s]; points further in time rank
        by distance.
    :param weights: QP cost ``sum_i w_i (u_i - u_l,i)^2``; ``None``: 10 on the ctbr
        collective (a unit is 2 g), 1 elsewhere.
    :param sqp_iterations: linearisations per step (per :data:`SQP_HOLD_S` of the control
        period: :func:`sqp_linearisations`): a step larger than ``relinearise_change`` is
        re-linearised at the solution and solved again, until the rows linearised at the
        solution hold.
    :param relinearise_change: see ``sqp_iterations`` (normalised units).
    :param sqp_tol: at control periods longer than :data:`SQP_HOLD_S` allows one pair of
        linearisations, how far (in normalised action units) the rows linearised at the
        solution may miss before the filter brakes instead.
    :param change_tol: an action change above this (2-norm, normalised units) counts as
        an intervention.
    :param residual_tol: largest accepted constraint violation of a returned solution,
        in normalised action units (rows are unit-norm); worse is a solver failure.
    :param margin: the QP aims this far inside each row, so that OSQP's tolerance never
        lands a solution on the wrong side.
    :param eps: OSQP's absolute and relative tolerances.
    :param max_iter: OSQP's iteration limit; where OSQP stops short of it (the
        near-infeasible problems), DAQP solves the same problem exactly.
    :param codegen: compile the look-ahead rows to C with gcc (cached, as the NMPC's
        linearisation; much faster than CasADi's virtual machine); the first use of a
        new setting compiles once, which takes a while.
    """

    n_obstacles: int = 10
    n_nearest: int = 4
    nearest_spacing: float = 0.5
    r_safe: float = 0.6
    cbf_rate: float = 3.0
    formulation: str = "lookahead"
    lookahead_s: float = 0.5
    lookahead_steps: int = 8
    check_points: int = 8
    brake_k_v: float = 5.0
    brake_k_vz: float = 3.0
    brake_k_att: float = 12.0
    recovery_speed: float = 0.3
    brake_max_tilt: float = math.radians(35.0)
    brake_max_rate: float = 4.5
    tilt_max: float | None = math.radians(70.0)
    rate_max: float | None = 6.0
    speed_max: float | None = 12.0
    seen_deceleration: float | None = 3.0
    seen_range_quantile: float = 0.25
    seen_speed_min: float = 1.0
    ground_band: float | None = 0.5
    terminal_rate: float = 1.5
    terminal_deceleration: float | None = 4.0
    depth_stride: int = 1
    ttc_max: float = 2.0
    ground_clearance: float | None = 0.9
    memory_s: float = 30.0
    memory_travel: float = 3.0
    unseen_distance: float | None = 1.5
    unseen_ahead_distance: float = 3.0
    unseen_above_distance: float = 2.0
    column_above: float | None = 2.0
    column_base: float = 1.5
    unseen_below_distance: float = 1.5
    below_slope: float = 0.5
    unseen_anchored: bool = True
    canopy_layer: float = 1.5
    view_margin: float = math.radians(5.0)
    fov_half_angle: float | None = None
    fov_speed: float = 0.5
    memory_radius: float = 3.0
    map_voxel: float = 0.2
    carve_margin: float = 0.3
    weights: tuple[float, float, float, float] | None = None
    sqp_iterations: int = 2
    relinearise_change: float = 0.1
    sqp_tol: float = 0.01
    change_tol: float = 1e-6
    residual_tol: float = 1e-6
    margin: float = 1e-5
    eps: float = 1e-6
    max_iter: int = 100
    codegen: bool = True

    def __post_init__(self):
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"SafetyFilterConfig.formulation must be one of {FORMULATIONS}, got {self.formulation!r}")
        if isinstance(self.n_nearest, bool) or int(self.n_nearest) != self.n_nearest or self.n_nearest < 0:
            raise ValueError(f"SafetyFilterConfig.n_nearest must be an integer >= 0, got {self.n_nearest!r}")
        if not (np.isfinite(self.nearest_spacing) and self.nearest_spacing >= 0):
            raise ValueError(f"SafetyFilterConfig.nearest_spacing must be >= 0 [m], got {self.nearest_spacing!r}")
        if self.weights is not None and (len(self.weights) != 4 or min(self.weights) <= 0):
            raise ValueError(f"SafetyFilterConfig.weights must be 4 positive numbers, got {self.weights!r}")
        for name in ("n_obstacles", "lookahead_steps", "sqp_iterations", "check_points"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"SafetyFilterConfig.{name} must be an integer >= 1, got {value!r}")
        for name in (
            "r_safe",
            "cbf_rate",
            "lookahead_s",
            "eps",
            "ttc_max",
            "memory_s",
            "memory_travel",
            "memory_radius",
            "map_voxel",
            "carve_margin",
            "brake_k_v",
            "brake_k_vz",
            "brake_k_att",
            "brake_max_rate",
            "terminal_rate",
            "canopy_layer",
            "sqp_tol",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"SafetyFilterConfig.{name} must be > 0, got {value!r}")
        if self.unseen_distance is not None and not (
            np.isfinite(self.unseen_distance) and self.unseen_distance > self.r_safe
        ):
            raise ValueError(
                f"SafetyFilterConfig.unseen_distance must exceed r_safe or be None, got {self.unseen_distance!r}"
            )
        for name in ("unseen_ahead_distance", "unseen_above_distance", "unseen_below_distance"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > self.r_safe):
                raise ValueError(f"SafetyFilterConfig.{name} must exceed r_safe, got {value!r}")
        if self.column_above is not None and not (np.isfinite(self.column_above) and self.column_above >= 0):
            raise ValueError(f"SafetyFilterConfig.column_above must be >= 0 [m] or None, got {self.column_above!r}")
        if not np.isfinite(self.column_base):
            raise ValueError(f"SafetyFilterConfig.column_base must be finite [m], got {self.column_base!r}")
        if not (np.isfinite(self.below_slope) and self.below_slope >= 0):
            raise ValueError(f"SafetyFilterConfig.below_slope must be >= 0, got {self.below_slope!r}")
        if not 0 <= self.view_margin < math.pi / 4:
            raise ValueError(f"SafetyFilterConfig.view_margin must be in [0, pi/4) rad, got {self.view_margin!r}")
        if self.ground_clearance is not None and not (
            np.isfinite(self.ground_clearance) and self.ground_clearance >= 0
        ):
            raise ValueError(f"SafetyFilterConfig.ground_clearance must be >= 0 or None, got {self.ground_clearance!r}")
        if self.tilt_max is not None and not self.brake_max_tilt < self.tilt_max < math.pi / 2:
            raise ValueError(
                f"SafetyFilterConfig.tilt_max must be in (brake_max_tilt, pi/2) rad or None, got {self.tilt_max!r}"
            )
        if self.rate_max is not None and not (np.isfinite(self.rate_max) and self.rate_max > self.brake_max_rate):
            raise ValueError(
                f"SafetyFilterConfig.rate_max must exceed brake_max_rate ({self.brake_max_rate}) or be None, "
                f"got {self.rate_max!r}"
            )
        for name in ("speed_max", "seen_deceleration", "terminal_deceleration"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value > 0):
                raise ValueError(f"SafetyFilterConfig.{name} must be > 0 or None, got {value!r}")
        if not 0.0 <= self.seen_range_quantile <= 1.0:
            raise ValueError(
                f"SafetyFilterConfig.seen_range_quantile must be in [0, 1], got {self.seen_range_quantile!r}"
            )
        if self.ground_band is not None and not (np.isfinite(self.ground_band) and self.ground_band >= 0):
            raise ValueError(f"SafetyFilterConfig.ground_band must be >= 0 or None, got {self.ground_band!r}")
        if not (np.isfinite(self.seen_speed_min) and self.seen_speed_min > 0):
            raise ValueError(f"SafetyFilterConfig.seen_speed_min must be > 0, got {self.seen_speed_min!r}")
        if not 0 < self.brake_max_tilt < math.pi / 2:
            raise ValueError(f"SafetyFilterConfig.brake_max_tilt must be in (0, pi/2) rad, got {self.brake_max_tilt!r}")
        for name in ("change_tol", "residual_tol", "margin", "recovery_speed"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"SafetyFilterConfig.{name} must be >= 0, got {getattr(self, name)!r}")

    @property
    def n_unseen(self) -> int:
        """Virtual points standing for the space the forward camera does not see."""
        return 0 if self.unseen_distance is None else N_UNSEEN

    @property
    def n_rows(self) -> int:
        """K, the point rows of the QP: TTC points, nearest points, unseen-space points."""
        return int(self.n_obstacles) + int(self.n_nearest) + self.n_unseen


class FilterResult(NamedTuple):
    """One filter step.

    :param action: the action to apply (4,), float32, in ``[-1, 1]``.
    :param status: ``pass`` (proposal already safe, returned unchanged), ``filtered``
        (QP solution), ``infeasible`` (brake) or ``solver_failed`` (brake).
    :param change: ``|action - proposal|_2`` in normalised units.
    :param residual: smallest ``G_k u - b_k`` over the active rows at the returned
        action (>= 0 means every constraint holds; ``inf`` without active rows).
    :param solve_ms: time in the QP (OSQP, DAQP where it stops short) [ms] (0 when no QP was needed).
    """

    action: np.ndarray
    status: str
    change: float
    residual: float
    solve_ms: float
