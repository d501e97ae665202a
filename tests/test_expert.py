"""The HUNT expert in closed loop and under faults."""

import math
from dataclasses import replace

import numpy as np
import pytest

from controllers.hunt import HuntExpert, HuntExpertConfig
from controllers.hunt.expert import EXPERT_NMPC
from controllers.hunt.nmpc import NmpcCbf, NmpcConfig, NmpcStatus
from controllers.hunt.references import path_standoff
from controllers.hunt.switching import Mode
from hunt_env.env import HuntEnv


@pytest.fixture(scope="module")
def forest():
    env = HuntEnv("HuntForest-v0")
    yield env
    env.close()


def _fly(env, expert, seconds, seed=0):
    obs, info = env.reset(seed=seed)
    expert.reset(seed)
    infos = []
    for _ in range(int(seconds * env.ctrl_freq)):
        a = expert.act(obs)
        assert a.shape == (4,) and np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1)
        obs, _, term, trunc, info = env.step(a)
        infos.append(info)
        if term or trunc:
            break
    return infos


def test_short_forest_flight_without_collision(forest):
    expert = HuntExpert.for_env(forest)
    infos = _fly(forest, expert, 6.0)
    assert not any(i["collision"] for i in infos)
    assert infos[-1]["termination"] in (None, "success")
    late = infos[len(infos) // 2 :]
    speed = np.mean([np.linalg.norm(i["v_W"][:2]) for i in late])
    assert 1.3 < speed < 3.0, speed  # commanded 2 m/s (tracking may slow it near the target)
    loiter = [i for i in infos if i["t"] <= 3.0]  # before any acquisition
    assert np.all([abs(i["p_W"][2] - 2.0) < 0.6 for i in loiter])
    assert max(i["p_W"][2] for i in infos) < 4.0
    assert min(i["nearest_obstacle"] for i in infos) > forest.vehicle.collision_radius
    assert expert.timings_ms["total"] > 0 and expert.predicted_states.shape == (11, 13)


def test_built_from_published_parameters_only(forest):
    expert = HuntExpert(forest.unwrapped.published)
    assert expert.vehicle is forest.vehicle and expert.camera is forest.camera
    with pytest.raises(ValueError, match="tau_up"):
        HuntExpertConfig(tau_up=5.0, tau_down=2.0)
    with pytest.raises(ValueError, match="heading"):
        HuntExpertConfig(heading="north")


def test_nan_observations_are_dropouts(forest):
    expert = HuntExpert.for_env(forest)
    obs, _ = forest.reset(seed=1)
    expert.reset(1)
    for k in range(30):
        bad = {key: v.copy() for key, v in obs.items()}
        if k % 3 == 0:
            for key in ("velocity", "altitude", "accel", "detection"):
                bad[key][:] = np.nan
            bad["depth"][:5] = np.nan
        a = expert.act(bad)
        assert np.all(np.isfinite(a))
        obs, *_ = forest.step(a)


def test_failed_qp_falls_back_to_shifted_plan_then_brakes(forest):
    from conftest import open_scene

    expert = HuntExpert.for_env(forest)
    obs, _ = forest.reset(seed=2, options={"scene": open_scene()})  # no target: no mode switch
    expert.reset(2)
    for _ in range(10):
        obs, *_ = forest.step(expert.act(obs))
    good = expert.nmpc.solve

    def failing(*args, **kw):
        return replace(good(*args, **kw), status=NmpcStatus.FAILED)

    expert.nmpc.solve = failing
    for _ in range(40):
        a = expert.act(obs)
        assert np.all(np.isfinite(a))
        obs, _, term, *_ = forest.step(a)
        assert not term
    n_shift = int(round(expert.config.max_fallback_s * forest.ctrl_freq))
    assert expert.stats["nmpc_failed"] == 40
    assert expert.stats["fallback_shift"] == n_shift
    assert expert.stats["fallback_brake"] == 40 - n_shift


def test_two_agreeing_false_positives_do_not_switch(forest):
    expert = HuntExpert.for_env(forest)
    obs, _ = forest.reset(seed=3)
    expert.reset(3)
    det = np.array([1, 0.3, 160, 140, 20, 20, 6.0], np.float32)
    for k in range(20):
        o = dict(obs)
        o["detection"] = (
            det + np.array([0, 0, k % 2, 0, 0, 0, 0], np.float32) if k in (5, 6) else np.zeros(7, np.float32)
        )
        expert.act(o)
    assert expert.mode is Mode.LOITER and expert.stats["switches"] == 0


@pytest.mark.parametrize("tau", [0.0, 1.0])
def test_a_short_false_positive_burst_bends_the_loiter_heading_by_a_fraction(forest, tau):
    """The heading bias toward a detection is low-passed: a box held over seconds bends
    the heading fully, a 4-frame burst (7 control steps) by a fraction."""
    expert = HuntExpert.for_env(forest, detection_bias_tau=tau)
    obs, _ = forest.reset(seed=3)
    expert.reset(3)
    expert.act(obs)
    est = expert.loiter
    seen = dict(obs, detection=np.array([1, 0.4, 60, 120, 20, 20, 8.0], np.float32))
    unseen = dict(obs, detection=np.zeros(7, np.float32))
    full = float(expert._loiter_heading(seen, est)) if tau == 0 else None
    expert.reset(3)
    expert.act(obs)
    burst = [expert._loiter_heading(seen, est) for _ in range(7)]
    after = [expert._loiter_heading(unseen, est) for _ in range(200)]
    held = [expert._loiter_heading(seen, est) for _ in range(300)]
    steady = held[-1]
    assert abs(steady) > np.radians(3.0)  # the box is ~25 deg left: a few degrees of bias
    if tau == 0:
        assert burst[0] == pytest.approx(full) and after[0] == pytest.approx(0.0, abs=1e-12)
    else:
        # first order: 1 - (1 - dt / tau)^7 of the bias after 7 steps (steady: 99.8 % of it)
        assert abs(burst[-1]) == pytest.approx(abs(steady) * (1 - (1 - 0.02 / tau) ** 7), rel=5e-3)
        assert abs(burst[-1]) < 0.15 * abs(steady)
        assert abs(after[-1]) < 0.02 * abs(burst[-1])  # the bias decays once the box is gone
        assert abs(held[200]) > 0.98 * abs(steady)  # and builds up fully while it is held


def test_detection_bias_tau_is_checked():
    with pytest.raises(ValueError, match="detection_bias_tau"):
        HuntExpertConfig(detection_bias_tau=-1.0)


def test_predict_has_the_sb3_shape(forest):
    expert = HuntExpert.for_env(forest)
    obs, _ = forest.reset(seed=0)
    batch = {k: v[None] for k, v in obs.items()}
    action, state = expert.predict(batch, None, np.array([True]), deterministic=True)
    assert action.shape == (1, 4) and state is None


def test_ctbr_actions_fly():
    env = HuntEnv("HuntForest-v0", action_type="ctbr")
    try:
        infos = _fly(env, HuntExpert.for_env(env), 3.0, seed=4)
        assert not any(i["collision"] for i in infos)
        assert abs(infos[-1]["p_W"][2] - 2.0) < 0.8
        assert np.linalg.norm(infos[-1]["v_W"][:2]) > 1.0
    finally:
        env.close()


def test_reset_returns_to_a_fresh_expert(forest):
    reused = HuntExpert.for_env(forest)
    _fly(forest, reused, 2.0, seed=5)
    a = _fly(forest, reused, 2.0, seed=6)
    b = _fly(forest, HuntExpert.for_env(forest), 2.0, seed=6)
    np.testing.assert_array_equal(a[-1]["p_W"], b[-1]["p_W"])


def test_actions_map_the_plan_through_hunt_env_actions(forest):
    from hunt_env.actions import ACTIONS

    expert = HuntExpert.for_env(forest)
    obs, _ = forest.reset(seed=7)
    expert.reset(7)
    a = expert.act(obs)
    res, veh = expert._last_result, forest.vehicle
    np.testing.assert_array_equal(a, ACTIONS["thrusts"].from_command(veh, res.u0).astype(np.float32))
    expert.published.action_type = "ctbr"
    try:
        ctbr = expert._to_action(res.u0, expert._clean(obs))
    finally:
        expert.published.action_type = "thrusts"
    collective, omega_B = ACTIONS["ctbr"].to_command(veh, ctbr.astype(float))
    assert collective == pytest.approx(float(np.sum(res.u0)), rel=1e-6)
    np.testing.assert_allclose(omega_B, res.states[1, 10:13], rtol=1e-6, atol=1e-6)
    # Brake fallback without a usable observation: the hover thrust.
    hover = expert._to_action(None, {})
    np.testing.assert_allclose(ACTIONS["thrusts"].to_command(veh, hover.astype(float)), veh.hover_thrust, rtol=1e-6)


def test_cascade_rejects_an_unknown_action_type(forest):
    from controllers.cascade import CascadeController

    with pytest.raises(ValueError, match="action_type"):
        CascadeController(forest.vehicle, "rpm")


def test_cascade_commands_velocity_through_the_onboard_controller():
    import gymnasium as gym

    from controllers.cascade import CascadeController
    from tests.conftest import open_scene

    env = gym.make("HuntForest-v0", action_type="velocity", depth=False)
    cascade = CascadeController.for_env(env)
    obs, _ = env.reset(seed=0, options={"scene": open_scene(altitude=2.0)})
    cascade.reset()
    for _ in range(250):
        obs, _, terminated, _, info = env.step(cascade.act(obs))
        assert not terminated
    assert info["v_W"][0] == pytest.approx(2.0, abs=0.1) and abs(info["p_W"][2] - 2.0) < 0.4


def test_obstacle_selection_is_checked():
    from controllers.hunt.expert import OBSTACLE_SELECTIONS, HuntExpertConfig

    assert HuntExpertConfig().obstacle_selection == "paper" and OBSTACLE_SELECTIONS == ("paper", "spread")
    with pytest.raises(ValueError, match="HuntExpertConfig.obstacle_selection must be one of"):
        HuntExpertConfig(obstacle_selection="nearest")


def test_expert_defaults_and_the_papers_settings_one_step_away():
    cfg = HuntExpertConfig()
    assert cfg.standoff == "path" and HuntExpertConfig(standoff="radial").standoff == "radial"
    assert cfg.nmpc == EXPERT_NMPC and cfg.nmpc.tilt_limit == pytest.approx(math.pi / 4)
    assert cfg.nmpc.cbf_rate == 5.0 and NmpcConfig().tilt_limit is None and NmpcConfig().cbf_rate == 3.0
    assert cfg.track_tilt_limit == pytest.approx(math.radians(20.0))
    paper = HuntExpertConfig(standoff="radial", track_tilt_limit=None, nmpc=NmpcConfig())
    assert paper.nmpc.tilt_limit is None
    with pytest.raises(ValueError, match="standoff"):
        HuntExpertConfig(standoff="behind")
    with pytest.raises(ValueError, match="track_tilt_limit needs nmpc.tilt_limit"):
        HuntExpertConfig(nmpc=NmpcConfig())
    for bad in (0.0, 2.0, True):
        with pytest.raises(ValueError, match="track_tilt_limit"):
            HuntExpertConfig(track_tilt_limit=bad)


def test_the_nmpc_tilt_bound_follows_the_mode():
    from controllers.hunt.switching import Mode

    env = HuntEnv("HuntForest-v0", action_type="thrusts")
    try:
        expert = HuntExpert.for_env(env)
        obs, _ = env.reset(seed=0)
        expert.act(obs)
        assert expert.mode is Mode.LOITER and expert.nmpc.tilt_limit == pytest.approx(math.pi / 4)
        expert.mode = Mode.TRACK  # as after a switch
        expert.act(obs)
        assert expert.nmpc.tilt_limit == pytest.approx(math.radians(20.0))
    finally:
        env.close()
    with pytest.raises(ValueError, match="no tilt rows"):
        NmpcCbf(env.vehicle, NmpcConfig()).tilt_limit = 0.5
    with pytest.raises(ValueError, match="tilt_limit must be"):
        NmpcCbf(env.vehicle, EXPERT_NMPC).tilt_limit = 3.0


@pytest.mark.parametrize("ground", [True, False])
def test_target_velocity_is_horizontal_for_ground_targets(forest, ground):
    """A target seen to rise (the detections' latency while the vehicle climbs) and to
    drive at 2 m/s: over the ground only the drive is target motion."""
    expert = HuntExpert.for_env(forest, ground_targets=ground)
    forest.reset(seed=0)
    expert.reset(0)
    expert.mode, expert._confirmed = Mode.TRACK, expert.config.min_confirmations
    dt = expert.dt
    for k in range(400):
        t = k * dt
        expert.loiter.p_RB = np.array([0.0, 0.0, 2.0])
        expert.tracking.p_RB = -np.array([2.0 * t, 0.0, 1.0 * t])  # p_T = p_loiter - p_tracking
        expert._relative_velocity(detected=True)
    v_T = expert._v_target_R
    assert v_T[0] == pytest.approx(2.0, abs=0.01)
    assert v_T[2] == (0.0 if ground else pytest.approx(1.0, abs=0.01))


def test_delay_compensation_keeps_the_flight_steady_under_a_command_delay():
    """A 20 ms command delay with the camera streams late: planned from the estimate, the
    NMPC oscillates (RMS body rate 4.2 rad/s over the first 3 s, tilt peaks of 43 deg; on
    a validation seed it flipped); planned from the state its command will meet, it
    flies steadily (0.45 rad/s).  That is the paper's NMPC; the expert's own, with its
    attitude bound, oscillates less without the compensation (0.73 rad/s) and still
    flies steadier with it (0.41)."""
    kw = dict(command_delay=0.02, depth_latency=0.04, odometry_latency=0.03, detector_latency=0.05)
    rms = {}
    for paper in (True, False):
        for compensate in (True, False):
            env = HuntEnv("HuntForest-v0", **kw)
            try:
                assert env.unwrapped.published.command_delay == pytest.approx(0.02)
                nmpc = dict(nmpc=NmpcConfig(), track_tilt_limit=None) if paper else {}
                expert = HuntExpert.for_env(env, delay_compensation=compensate, **nmpc)
                assert (expert._delay is not None and expert._delay.active) == compensate
                infos = _fly(env, expert, 3.0, seed=0)
                assert len(infos) == 150 and not any(i["collision"] for i in infos)
                rms[paper, compensate] = float(np.sqrt(np.mean([np.sum(np.square(i["omega_B"])) for i in infos])))
            finally:
                env.close()
    assert rms[True, True] < 1.0 and rms[True, False] > 2.5 and rms[True, False] > 4 * rms[True, True], rms
    assert rms[False, True] < 0.6 and rms[False, False] > 1.5 * rms[False, True], rms


def test_the_target_path_starts_only_once_the_target_is_seen_to_move():
    """A still target's settling estimate keeps the radial standoff; a driving one gets
    its path: where it stood, then its positions 0.5 m apart."""
    env = HuntEnv("HuntPursuit-v0", action_type="thrusts", depth=False)
    try:
        expert = HuntExpert.for_env(env)
    finally:
        env.close()
    dt = expert.dt
    rng = np.random.default_rng(0)
    # Still: the estimate settles 3 m at 3.5 m/s in its first 2 s, scatters by 0.5 m, and
    # from 4 to 5.5 s drifts 3 m more at 2 m/s (a range estimate converging, as in Forest).
    for k in range(int(10.0 / dt)):
        t = k * dt
        speed = 3.5 if t < 2.0 else 2.0 if 4.0 <= t < 5.5 else 0.0
        expert._v_target_R = np.array([speed, 0.0, 0.0])
        x = min(3.5 * t, 3.0) + 2.0 * min(max(t - 4.0, 0.0), 1.5)
        p = np.array([x, 0.0]) + (rng.normal(0.0, 0.5, 2) if t >= 2.0 else 0.0)
        expert._extend_path(p, detected=True)
    assert len(expert._target_path) == 0
    # Driving east at 4 m/s from x = 3 m (where it stood 2 s after the confirmation).
    expert._v_target_R = np.array([4.0, 0.0, 0.0])
    for k in range(int(3.0 / dt)):
        expert._extend_path(np.array([3.0 + 4.0 * k * dt, 0.0]), detected=True)
    path = np.array(expert._target_path)
    assert np.allclose(path[0], [3.0, 0.0], atol=0.1)  # where it stood when its estimate settled
    assert len(path) > 10 and np.all(np.diff(path[:, 0]) >= 0.5 - 1e-9)
    # The standoff sits 8 m behind the head along that path.
    head = np.array([3.0 + 4.0 * (int(3.0 / dt) - 1) * dt, 0.0])
    off = path_standoff(np.vstack([path, head]), 8.0, np.array([0.0, 1.0]))
    assert np.allclose(off, [-8.0, 0.0])


def test_an_unconfirmed_track_out_of_view_is_dropped():
    """While loitering, a track whose predicted target is behind the vehicle is forgotten
    (a false positive flown past must not gate the real target's detections)."""
    env = HuntEnv("HuntForest-v0", action_type="thrusts")
    try:
        obs, _ = env.reset(seed=0)
        for drop in (True, False):
            expert = HuntExpert.for_env(env, drop_unseen=drop)
            expert.act(obs)
            expert.tracking._acquire(np.array([5.0, 0.0, 0.0]), 0.01 * np.eye(3))  # 5 m behind the body
            assert expert.tracking.has_target and not expert._in_view()
            expert.act(obs)
            assert expert.tracking.has_target is (not drop)
            expert.tracking._acquire(np.array([-10.0, 0.0, 0.0]), 0.01 * np.eye(3))  # 10 m ahead
            assert expert._in_view()
    finally:
        env.close()


def test_a_target_crossing_the_line_of_sight_slowly_counts_as_moving():
    """1.5 m/s is under the speed test (2.5 m/s) but across the line of sight a range error
    cannot make it: the path starts; the same speed along the line of sight does not."""
    env = HuntEnv("HuntPursuit-v0", action_type="thrusts", depth=False)
    try:
        for across, starts in ((True, True), (False, False)):
            expert = HuntExpert.for_env(env)
            expert.tracking.p_RB = np.array([-10.0, 0.0, 9.0])  # the target 10 m ahead along x
            v = np.array([0.0, 1.5, 0.0]) if across else np.array([1.5, 0.0, 0.0])
            expert._v_target_R = v
            for k in range(int(6.0 / expert.dt)):
                expert._extend_path(v[:2] * k * expert.dt, detected=True)
            assert (len(expert._target_path) > 0) is starts
    finally:
        env.close()
