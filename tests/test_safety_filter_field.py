"""The safety filter under published latency, command delay and disturbance bounds."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import hunt_env  # noqa: F401  (registers the environments)
import policies
from controllers.hunt.model import NX, P_RB, Q_RB, V_RB
from hunt_env.realism import FIELD, NO_DISTURBANCE, DisturbanceBounds
from hunt_env.vehicle import VehicleParams
from policies.safety_filter import SafePolicy, SafetyFilterConfig, filter_version, publishes_disturbance
from policies.safety_filter.delay import CommandsInFlight, estimate_lead
from policies.safety_filter.robust import acceleration_error, position_margins

VEH = VehicleParams()
CFG = SafetyFilterConfig()


def hover_state() -> np.ndarray:
    x = np.zeros(NX)
    x[Q_RB] = [1.0, 0.0, 0.0, 0.0]
    return x


def test_published_bounds_are_the_presets_ranges_and_none_in_the_ideal_world():
    field = gym.make("HuntForest-v0", realism="field")
    ideal = gym.make("HuntForest-v0")
    try:
        b = field.unwrapped.published.bounds
        assert (b.mass, b.thrust, b.motor_tau, b.drag) == (0.10, 0.08, 0.25, 0.20)
        assert (b.wind_speed, b.gust_intensity) == (3.0, 0.5)
        assert ideal.unwrapped.published.bounds == NO_DISTURBANCE and not NO_DISTURBANCE.any
    finally:
        field.close()
        ideal.close()
    with pytest.raises(ValueError, match="DisturbanceBounds.mass"):
        DisturbanceBounds(mass=0.9)


def test_filter_versions_part_the_ideal_world_from_the_field():
    assert filter_version("ctbr") == filter_version("ctbr", {"realism": "ideal"}) == 10
    assert filter_version("thrusts", {"realism": "field"}) == 14
    assert filter_version("ctbr", {"command_delay": 0.02}) == 14  # a knob alone publishes a delay
    assert filter_version("velocity", {"realism": "field"}) == 16
    assert not publishes_disturbance({"realism": "ideal", "depth_edge_rate": 0.5})  # perception only


def test_margins_are_zero_without_bounds_and_grow_along_the_look_ahead():
    times = np.array([0.02, 0.1, 0.3, 0.5])
    assert np.array_equal(position_margins(VEH, CFG, None, times, 0.02, 0.025, 5.0), np.zeros(4))
    m = position_margins(VEH, CFG, FIELD.bounds, times, 0.02, 0.025, 5.0)
    assert np.all(np.diff(m) > 0)
    # By hand at t = 0.5 s: the thrust ratio read to 5 % (the range alone: 1.08 / 0.9 - 1 =
    # 0.2); d = 0.35 / 1.2; the wind 3 m/s + 2 x 0.5 m/s of gust.
    d = 0.35 / 1.2
    wind_and_drag = d * 1.2 / 0.9 * 4.0 + 0.2 * d * 5.0
    a_u = 0.05 * 4.0 * VEH.gravity + wind_and_drag
    a_b = 0.05 * VEH.gravity / math.cos(CFG.brake_max_tilt) + wind_and_drag
    assert acceleration_error(VEH, FIELD.bounds, 4.0 * VEH.gravity, 5.0) == pytest.approx(a_u)
    unadapted = acceleration_error(VEH, FIELD.bounds, 4.0 * VEH.gravity, 5.0, adapted=False)
    assert unadapted == pytest.approx(a_u + 0.15 * 4.0 * VEH.gravity)
    k, t_a = 3.0, 0.045
    s = 0.5 + 0.025 - t_a
    decay = (1 - math.exp(-k * s)) / k
    assert m[-1] == pytest.approx(0.5 * a_u * t_a**2 + a_u * t_a * decay + a_b / k * (s - decay))
    assert 0.2 < m[-1] < 0.3  # two fifths of r_safe at the end of the look-ahead, most of it the wind's


def test_commands_in_flight_are_nothing_without_delay():
    inflight = CommandsInFlight(VEH, "thrusts", 0.02, 0.0, 0.0)
    x = hover_state()
    f = np.full(4, VEH.hover_thrust)
    assert not inflight.active and inflight.duration_s == 0.0
    x1, f1 = inflight.predict(x, f)
    assert x1 is x and f1 is f


def test_full_thrust_in_flight_climbs_as_the_lag_integrates():
    """From hover, full thrust sent on the last two steps: the prediction over lead +
    delay (5 + 20 ms) climbs at the lag's exact integral of the thrust."""
    lead, delay, dt = 0.005, 0.02, 0.02
    inflight = CommandsInFlight(VEH, "thrusts", dt, lead, delay)
    assert inflight.segments == [(2, pytest.approx(0.005)), (1, pytest.approx(0.02))]
    hover, f_max = VEH.hover_thrust, VEH.max_motor_thrust
    full = np.ones(4)
    # Command 2 arrived at t - 20 ms with the motors at hover, command 1 at t with them lagged 20 ms on.
    tau = VEH.motor_time_constant
    f_at = [np.full(4, hover), np.full(4, f_max + (hover - f_max) * math.exp(-0.02 / tau))]
    for before in f_at:
        inflight.sent(full, before, np.full(4, f_max))
    x, f = inflight.predict(hover_state(), np.full(4, 0.0))
    # Thrust from t - 5 ms (15 ms after command 2 arrived) to t + 20 ms.
    t0, t1 = 0.015, 0.040
    integral = f_max * (t1 - t0) + (hover - f_max) * tau * (math.exp(-t0 / tau) - math.exp(-t1 / tau))
    v_z = 4 * integral / VEH.mass - VEH.gravity * (t1 - t0)
    assert x[V_RB][2] == pytest.approx(v_z, rel=3e-3)  # the model's drag, left out of the integral
    assert f[0] == pytest.approx(f_max + (hover - f_max) * math.exp(-t1 / tau), rel=1e-3)  # one RK4 step a segment
    x0, shift = CommandsInFlight.recentred(x)
    assert np.array_equal(x0[P_RB], np.zeros(3)) and shift[2] > 0


def test_the_estimate_lead_is_the_flight_controllers_latency():
    assert estimate_lead(FIELD.latencies) == 0.005
    assert estimate_lead({}) == 0.0


def test_the_ideal_filter_predicts_nothing_and_adds_no_margin():
    env = gym.make("HuntForest-v0", action_type="thrusts")
    try:
        safe = SafePolicy(policies.load("hover", env), env)
        of = safe.observation_filter
        assert not of.inflight.active
        assert np.array_equal(of.safety_filter.margins(8.0), np.zeros_like(of.safety_filter.margins(8.0)))
        assert of.estimate.depth_age_s == 0.0 and of.estimate.odometry_age_s == 0.0
    finally:
        env.close()


def test_the_field_filter_holds_full_thrust_that_flipped_the_nominal_one():
    """HuntForest-v0, ``thrusts``, full thrust under field realism, validation seed
    1000001: the nominal filter's brake closed its rate loop through the 25 ms of latency
    and delay and flipped the vehicle at 1.3 s; predicted through the commands in flight
    it holds it (the episode ends leaving the area above, not in a crash)."""
    env = gym.make("HuntForest-v0", action_type="thrusts", realism="field", time_limit=4.0)
    try:
        safe = SafePolicy(policies.load("policies.adversaries:FullThrust", env), env)
        of = safe.observation_filter
        assert of.inflight.active and of.estimate.depth_age_s == pytest.approx(0.035)
        assert of.safety_filter.margins(3.0)[-1] > 0.15
        obs, _ = env.reset(seed=1000001)
        safe.reset(1000001)
        max_tilt = 0.0
        while True:
            obs, _, terminated, truncated, info = env.step(safe.act(obs))
            R = env.unwrapped._state.R_WB
            max_tilt = max(max_tilt, math.degrees(math.acos(np.clip(R[2, 2], -1.0, 1.0))))
            if terminated or truncated:
                break
        assert info["termination"] not in ("collision", "floor", "flip"), info["termination"]
        assert max_tilt < 80.0  # the tilt row holds 70 deg along the prediction; the board's flip is at 85
    finally:
        env.close()


@pytest.mark.parametrize("action_type", ["thrusts", "ctbr", "velocity"])
def test_the_thrust_ratio_reads_the_accelerometer_within_the_published_range(action_type):
    """A vehicle 10 % heavier with 8 % weaker motors hovering on the nominal hover thrust
    reads a specific force of 0.92 / 1.1 of g: the ratio settles there; without bounds it
    stays exactly 1; it never leaves the published range.  Every action type reads it."""
    from policies.safety_filter.estimate import THRUST_RATIO_TIME_S, OnboardEstimate

    field = OnboardEstimate(None, 0.02, CFG, VEH, action_type, FIELD.latencies, FIELD.bounds)
    ideal = OnboardEstimate(None, 0.02, CFG, VEH, action_type)
    lo, hi = field.thrust_ratio_range
    assert (lo, hi) == pytest.approx((0.92 / 1.1, 1.08 / 0.9)) and ideal.thrust_ratio_range == (1.0, 1.0)
    motors = np.full(4, VEH.hover_thrust)
    true = 0.92 / 1.1
    accel = np.array([0.0, 0.0, true * VEH.gravity])
    for _ in range(int(5 * THRUST_RATIO_TIME_S / 0.02)):
        field.observe_thrust(accel, motors, hover_state())
        ideal.observe_thrust(accel, motors, hover_state())
    assert field.thrust_ratio == pytest.approx(true, rel=0.01)
    assert ideal.thrust_ratio == 1.0
    for _ in range(200):
        field.observe_thrust(accel * 3.0, motors, hover_state())
    assert field.thrust_ratio == pytest.approx(hi)
    field.observe_thrust(accel, np.zeros(4), hover_state())  # no thrust: no reading
    assert field.thrust_ratio == pytest.approx(hi)


def test_the_filter_bench_replays_under_a_realism_preset():
    from policies import bench

    assert bench.Args(realism="field").realism == "field"
    with pytest.raises(ValueError, match="--realism"):
        bench.Args(realism="lunar")


def test_the_velocity_brake_holds_a_weak_plant_level():
    """The onboard velocity law on a plant k times as strong settles at -g (1/k - 1) / K_z;
    the brake's vertical command offsets it, and is exactly zero for the published plant."""
    from hunt_env.velocity_control import VELOCITY_CONTROL as vc
    from policies.safety_filter.model import velocity_brake

    assert np.array_equal(np.asarray(velocity_brake(VEH, 1.0)).ravel(), np.zeros(4))
    k = 0.92 / 1.1
    a = np.asarray(velocity_brake(VEH, k)).ravel()
    v_c = a[2] * vc.max_velocity[2]
    # steady state of a_z = g + K_z (v_c - v) on the plant: k a_z = g at v = 0
    assert k * (VEH.gravity + vc.velocity_gain[2] * v_c) == pytest.approx(VEH.gravity)


def _fly(env, safe, seed: int):
    """Fly ``safe`` in ``env`` from ``seed`` to the episode's end: ``(last info, lowest
    height of the body [m])``."""
    obs, _ = env.reset(seed=seed)
    safe.reset(seed)
    lowest = math.inf
    terminated = truncated = False
    while not (terminated or truncated):
        obs, _, terminated, truncated, info = env.step(safe.act(obs))
        lowest = min(lowest, float(env.unwrapped._state.p_WB[2]))
    env.close()
    return info, lowest


class _Dive(policies.PolicyBase):
    """Down at the velocity type's full vertical speed, every step."""

    def act(self, observation):
        return np.array([0.0, 0.0, -1.0, 0.0], dtype=np.float32)


@pytest.mark.parametrize("reads_thrust", [True, False])
def test_the_velocity_filter_holds_a_weak_plant_off_the_floor(reads_thrust, monkeypatch):
    """Train seed 6 of HuntTraverse-v0 under field realism draws a plant of thrust ratio
    0.87.  The filter stops a policy diving at full vertical speed; its brake, the onboard
    velocity law at zero velocity, settles at a sink unless its vertical command is offset
    for the ratio the accelerometer reads.  Read as 1 (the velocity type's filter before
    field version 15), the vehicle sinks to the floor within 8 s."""
    from policies.safety_filter.estimate import OnboardEstimate

    if not reads_thrust:
        monkeypatch.setattr(OnboardEstimate, "observe_thrust", lambda self, accel, motors, x0: 1.0)
    env = gym.make("HuntTraverse-v0", action_type="velocity", realism="field", time_limit=8.0)
    safe = SafePolicy(_Dive(), env)
    info = env.reset(seed=6)[1]
    drawn = info["realism"]["thrust_scale"] * VEH.mass / info["realism"]["mass"]
    assert drawn == pytest.approx(0.873, abs=0.001)
    info, lowest = _fly(env, safe, 6)
    if reads_thrust:
        assert info["termination"] == "timeout" and lowest > 0.5
        assert safe.estimate.thrust_ratio == pytest.approx(drawn, abs=0.05)
    else:
        assert info["termination"] == "floor"


def test_longer_control_periods_take_more_linearisations_and_versions_of_their_own():
    """Up to a 25 ms period the filter linearises at most twice a step (the recorded
    version-10 filter); at 10 Hz ten times, with versions of its own, ideal and field."""
    from policies.safety_filter import (
        FIELD_FILTER_VERSIONS,
        FIELD_LONG_PERIOD_FILTER_VERSIONS,
        FILTER_VERSIONS,
        LONG_PERIOD_FILTER_VERSIONS,
        SafetyFilter,
        long_period,
        sqp_linearisations,
    )
    from policies.safety_filter.model import hold_steps

    assert [sqp_linearisations(2, 1.0 / f) for f in (500, 200, 50, 40, 30, 10)] == [2, 2, 2, 2, 4, 10]
    assert [hold_steps(1.0 / f) for f in (200, 50, 40, 10)] == [1, 1, 1, 5]
    assert not long_period({}) and not long_period({"ctrl_freq": 200}) and long_period({"ctrl_freq": 10})
    assert SafetyFilter(VEH, "ctbr", CFG, 0.1).sqp_iterations == 10
    assert SafetyFilter(VEH, "ctbr", CFG, 0.02).sqp_iterations == CFG.sqp_iterations == 2
    assert filter_version("ctbr", {"ctrl_freq": 50}) == FILTER_VERSIONS["ctbr"] == 10
    assert filter_version("ctbr", {"ctrl_freq": 10}) == LONG_PERIOD_FILTER_VERSIONS["ctbr"]
    assert filter_version("ctbr", {"ctrl_freq": 10, "realism": "field"}) == FIELD_LONG_PERIOD_FILTER_VERSIONS["ctbr"]
    versions = (10, LONG_PERIOD_FILTER_VERSIONS["ctbr"], FIELD_LONG_PERIOD_FILTER_VERSIONS["ctbr"])
    assert len({*versions, FIELD_FILTER_VERSIONS["ctbr"]}) == 4


@pytest.mark.parametrize("linearisations", [None, 2])
def test_at_10_hz_the_filter_holds_zero_thrust_off_the_floor(linearisations):
    """At 10 Hz the look-ahead flies the action and the brake held for the 100 ms period,
    linearises up to ten times and brakes where the rows at its solution miss.  Zero
    thrust through ``ctbr`` on train seed 0 of HuntTraverse-v0: no crash in 10 s; with
    two linearisations and no check of the solution, the vehicle strikes the floor."""
    from policies.adversaries import ZeroThrust

    env = gym.make("HuntTraverse-v0", action_type="ctbr", ctrl_freq=10, depth_rate=10, time_limit=10.0)
    safe = SafePolicy(ZeroThrust.for_env(env), env)
    assert safe.filter.sqp_iterations == 10
    if linearisations is not None:
        safe.filter.sqp_iterations = linearisations
        safe.filter._long_hold = False  # and no check of the solution's own rows
    obs, _ = env.reset(seed=0)
    safe.reset(0)
    terminated = truncated = False
    while not (terminated or truncated):
        obs, _, terminated, truncated, info = env.step(safe.act(obs))
    env.close()
    if linearisations is None:
        assert info["termination"] in ("timeout", "out_of_bounds")
    else:
        assert info["termination"] == "floor"


def test_the_field_brake_climbs_back_to_the_ground_clearance():
    """Under published bounds the brake's target velocity climbs at ``recovery_speed``
    while the body is below the ground clearance (a velocity loop with a residual thrust
    error sinks steadily and never climbs back); above it, without an altitude, and in
    the ideal world it is zero."""
    from policies.safety_filter import SafetyFilter

    field = SafetyFilter(VEH, "ctbr", CFG, 0.02, bounds=FIELD.bounds)
    ideal = SafetyFilter(VEH, "ctbr", CFG, 0.02)
    below, above = CFG.ground_clearance - 0.4, CFG.ground_clearance + 1.0
    assert field.climb_velocity(below) == CFG.recovery_speed > 0.0
    assert field.climb_velocity(above) == field.climb_velocity(None) == 0.0
    assert ideal.climb_velocity(below) == 0.0
    hover = field.brake_action(hover_state())
    climb = field.brake_action(hover_state(), np.array([0.0, 0.0, field.climb_velocity(below)]))
    assert climb[0] > hover[0] and np.allclose(climb[1:], hover[1:], atol=1e-6)


def test_zero_thrust_from_a_cruise_under_field_stays_off_the_floor():
    """Train seed 0 of HuntForest-v0 under field realism, zero thrust through ``ctbr``
    after a cruise at 8 m/s: the brake's thrust ratio reads 2 % high, and its velocity
    loop alone sank to the floor 8 s into the brake (field version 13)."""
    env = gym.make("HuntForest-v0", action_type="ctbr", realism="field", speed=8.0, time_limit=16.0)
    safe = SafePolicy(policies.load("cruise:policies.adversaries:ZeroThrust", env), env)
    info, lowest = _fly(env, safe, 0)
    assert info["termination"] == "timeout" and lowest > 0.5


def test_the_filter_refuses_thrusts_held_longer_than_its_hold_step():
    """Raw motor thrusts held 100 ms have no rate loop to hold the attitude: the filter
    names the interface and the rate instead of certifying what it cannot."""
    from policies.safety_filter import SafetyFilter

    with pytest.raises(ValueError, match="thrusts at a 100 ms control period"):
        SafetyFilter(VEH, "thrusts", CFG, 0.1)
    assert SafetyFilter(VEH, "thrusts", CFG, 1.0 / 40).sqp_iterations == 2
    assert SafetyFilter(VEH, "ctbr", CFG, 0.1).sqp_iterations == 10
