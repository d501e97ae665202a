"""Environment contract: Gymnasium/SB3 checkers, determinism, no ground truth, errors."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hunt_env
from hunt_env.actions import hover_action
from hunt_env.contract import OBSERVATION_KEYS
from hunt_env.env import HuntEnv


@pytest.mark.parametrize("env_id", hunt_env.ENV_IDS)
def test_gymnasium_check_env(env_id):
    env = gym.make(env_id)
    try:
        check_env(env.unwrapped, skip_render_check=True)
        assert set(env.observation_space.spaces) == set(OBSERVATION_KEYS)
    finally:
        env.close()


def test_sb3_check_env_on_flattened_wrapper():
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = hunt_env.FlattenHuntObservation(gym.make("HuntForest-v0"))
    try:
        sb3_check_env(env, warn=True)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (26 + 12 * 16,) and obs.dtype == np.float32 and np.all(np.isfinite(obs))
    finally:
        env.close()


def _rollout(env, seed, n=40):
    rng = np.random.default_rng(123)
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for _ in range(n):
        a = hover_action(env.action_type, env.vehicle) + rng.uniform(-0.05, 0.05, 4).astype(np.float32)
        obs, r, term, trunc, info = env.step(a)
        out.append((obs, info, r))
        if term or trunc:
            break
    return out


def _assert_same_obs(a, b, atol=0.0):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=atol, rtol=0, err_msg=k)


def test_same_seed_same_observations_and_info():
    e1, e2 = HuntEnv("HuntForest-v0"), HuntEnv("HuntForest-v0")
    try:
        r1, r2 = _rollout(e1, seed=7), _rollout(e2, seed=7)
        assert len(r1) == len(r2)
        for s1, s2 in zip(r1, r2):
            _assert_same_obs(s1[0], s2[0])
            np.testing.assert_array_equal(s1[1]["p_W"], s2[1]["p_W"])
        # a different seed gives a different scene and different noise
        r3 = _rollout(e1, seed=8, n=2)
        assert not np.array_equal(r3[0][0]["depth"], r1[0][0]["depth"])
    finally:
        e1.close()
        e2.close()


def test_explicit_ideal_realism_is_the_default_episode():
    """``realism="ideal"`` is today's simulation: the same episode, observation for observation."""
    e1, e2 = HuntEnv("HuntPursuit-v0"), HuntEnv("HuntPursuit-v0", realism="ideal")
    try:
        r1, r2 = _rollout(e1, seed=5), _rollout(e2, seed=5)
        assert len(r1) == len(r2)
        for s1, s2 in zip(r1, r2):
            _assert_same_obs(s1[0], s2[0])
            np.testing.assert_array_equal(s1[1]["p_W"], s2[1]["p_W"])
            np.testing.assert_array_equal(s1[1]["motor_thrust"], s2[1]["motor_thrust"])
        assert r2[0][1]["realism"]["command_delay"] == 0.0 and r2[0][1]["realism"]["thrust_scale"] == 1.0
    finally:
        e1.close()
        e2.close()


def test_observations_carry_no_global_pose():
    """Move and turn the whole world: every observation stays the same."""
    e1 = HuntEnv("HuntForest-v0")
    e2 = HuntEnv("HuntForest-v0", world_offset=(37.0, -21.0, 0.9))
    try:
        r1, r2 = _rollout(e1, seed=3, n=30), _rollout(e2, seed=3, n=30)
        assert len(r1) == len(r2)
        moved = np.linalg.norm(r2[-1][1]["p_W"][:2] - r1[-1][1]["p_W"][:2])
        assert moved > 40.0  # the ground truth did move
        for s1, s2 in zip(r1, r2):
            o1, o2 = s1[0], s2[0]
            for k in o1:
                if k == "depth":
                    # the renderer is float32: tiny differences at silhouettes only
                    assert np.mean(np.abs(o1[k] - o2[k]) > 1e-2) < 0.01
                else:
                    np.testing.assert_allclose(o1[k], o2[k], atol=1e-5, err_msg=k)
    finally:
        e1.close()
        e2.close()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"density": -0.1}, "density"),
        ({"action_type": "attitude"}, "action_type"),
        ({"depth_resolution": (640, 480)}, "width"),
        ({"depth_resolution": (64, 8)}, "height"),
        ({"ctrl_freq": 200, "physics_freq": 300}, "integer multiple"),
        ({"ctrl_freq": 5}, "ctrl_freq"),
        ({"noise_scale": -1}, "noise_scale"),
        ({"camera_mount": "up"}, "camera_mount"),
        ({"render_mode": "ascii"}, "render_mode"),
        ({"miss_rate": 1.5}, "miss_rate"),
        ({"depth_rate": 100}, "depth_rate"),
        ({"speed": -1}, r"^speed must be in \[0.1, 20.0\] m/s, got -1$"),
        ({"altitude": 80.0}, r"^altitude must be in \[0.5, 50.0\] m, got 80.0$"),
        ({"time_limit": "long"}, r"^time_limit must be in \[1.0, 3600.0\] s, got 'long'$"),
        ({"action_type": "rpm"}, r"^action_type must be one of \('thrusts', 'ctbr', 'velocity'\), got 'rpm'$"),
    ],
)
def test_bad_configuration_names_the_keyword(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HuntEnv("HuntForest-v0", **kwargs)


def test_action_type_comes_from_the_action_module():
    from hunt_env.actions import ACTIONS

    for name in ("thrusts", "ctbr", "velocity"):
        env = HuntEnv("HuntForest-v0", action_type=name, depth=False)
        try:
            assert env.action_space == ACTIONS[name].space() and env.published.action_type == name
            env.reset(seed=0)
            for _ in range(25):  # the hover action of either type holds the vehicle up
                _, _, term, _, info = env.step(hover_action(name, env.vehicle))
            assert not term and abs(info["p_W"][2] - 2.0) < 0.1, info["p_W"]
        finally:
            env.close()


def test_each_registered_env_documents_its_task():
    from hunt_env.envs import ENV_CLASSES

    for env_id, cls in ENV_CLASSES.items():
        doc = cls.__doc__
        assert cls.env_id == env_id and f'gym.make("{env_id}")' in doc
        for section in ("Description", "Action Space", "Observation Space", "Rewards", "Starting State", "Episode End"):
            assert f"## {section}" in doc, (env_id, section)
        assert "0.3 min(|z - altitude|, 3)" in doc and "0.02 min(|a|^2 / g^2, 25)" in doc and "-10 on a crash" in doc
        assert "every success out-earns every timeout, and every timeout every crash" in doc
    pursuit = ENV_CLASSES["HuntPursuit-v0"].__doc__
    assert "+1 on acquisition" in pursuit and "1 (1 - 0.3 min(|e_xy| + |e_z|, 5))" in pursuit
    assert "timeout in [-2.4, 2], success in [7.6, 12]" in pursuit
    assert "Success: 15 s cumulated within 2 m of the standoff after acquisition. Limit 60 s." in pursuit
    canopy = ENV_CLASSES["HuntCanopy-v0"].__doc__
    assert "Success: 150 m travelled along +x. Limit 60 s." in canopy and "Hovering at (0, 0, 12 m)" in canopy
    assert "acquisition" not in canopy


def test_flattened_observation_layout_and_scales():
    env = hunt_env.FlattenHuntObservation(HuntEnv("HuntUrban-v0", depth=False))
    try:
        obs = {
            "attitude": np.array([1.0, 0.0, 0.0, 0.0], np.float32),
            "gyro": np.array([10.0, -5.0, 0.0], np.float32),
            "accel": np.array([0.0, 0.0, 9.81], np.float32),
            "altitude": np.array([12.0], np.float32),
            "velocity": np.array([5.0, 0.0, -1.0], np.float32),
            "velocity_valid": np.array([1.0], np.float32),
            "detection": np.array([1.0, 0.5, 160.0, 120.0, 32.0, 24.0, 10.0], np.float32),
            "command": np.array([12.0, 5.0, 10.0, 10.0], np.float32),
        }
        flat = env.observation(obs)
        expected = [
            1,
            0,
            0,
            0,
            1,
            -0.5,
            0,
            0,
            0,
            1,
            1.2,
            0.5,
            0,
            -0.1,
            1,
            1,
            0.5,
            0.5,
            0.5,
            0.1,
            0.1,
            0.5,
            1.2,
            0.5,
            1,
            1,
        ]
        assert flat.dtype == np.float32 and flat.shape == (26,)
        np.testing.assert_allclose(flat, expected, rtol=1e-6)
        assert "accel / 9.81" in type(env).__doc__ and "depth / 20" in type(env).__doc__
        # flat_field reads a field back in its own units, for a batch too.
        for key in ("attitude", "gyro", "altitude", "velocity", "command"):
            np.testing.assert_allclose(hunt_env.wrappers.flat_field(flat, key), obs[key], rtol=1e-6)
        np.testing.assert_allclose(hunt_env.wrappers.flat_field(np.stack([flat, flat]), "velocity")[1], obs["velocity"])
        with pytest.raises(ValueError, match="no field 'detection'"):
            hunt_env.wrappers.flat_field(flat, "detection")
    finally:
        env.close()


def test_bad_task_and_density_on_urban():
    with pytest.raises(ValueError, match="task"):
        HuntEnv("HuntMars-v0")
    with pytest.raises(ValueError, match="density"):
        HuntEnv("HuntUrban-v0", density=0.1)


def test_nan_action_names_the_index_and_clipping():
    env = HuntEnv("HuntForest-v0")
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError, match=r"action\[2\]"):
            env.step(np.array([0, 0, np.nan, 0], np.float32))
        with pytest.raises(ValueError, match="shape"):
            env.step(np.zeros(3, np.float32))
        _, _, _, _, info = env.step(np.full(4, 7.0, np.float32))  # clipped to full thrust
        assert np.all(info["motor_thrust"] <= env.vehicle.max_motor_thrust + 1e-9)
    finally:
        env.close()


def test_reset_reuses_bodies_and_client():
    env = HuntEnv("HuntForest-v0", depth=False)
    try:
        env.reset(seed=0)
        client = env.world.client
        counts = []
        for s in range(40):
            env.reset(seed=s)
            counts.append(env.world.n_pooled_bodies)
        assert env.world.client == client
        # the pool saturates: the last resets create (almost) no new bodies
        assert counts[-1] - counts[20] <= 0.05 * counts[-1]
    finally:
        env.close()


def _episode_bytes(env, seed, actions):
    """Every observation (as bytes), reward and end flag of ``actions`` from ``reset(seed)``."""
    obs, _ = env.reset(seed=seed)
    out = [{k: v.tobytes() for k, v in obs.items()}]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        out.append(({k: v.tobytes() for k, v in obs.items()}, r, term, trunc, info["termination"]))
        if term or trunc:
            break
    return out


def test_reset_after_other_episodes_replays_a_fresh_env_byte_for_byte():
    """Reused bodies, sleeping statics, the culling state and the scene generator carry
    nothing from one episode to the next: ``reset(seed)`` on a used environment flies the
    episode of a fresh one, byte for byte, twice in a row."""
    rng = np.random.default_rng(0)
    hover = hover_action("ctbr", HuntEnv("HuntForest-v0").vehicle)
    actions = [np.clip(hover + rng.normal(0.0, 0.05, 4), -1, 1).astype(np.float32) for _ in range(50)]
    used, fresh = HuntEnv("HuntForest-v0", action_type="ctbr"), HuntEnv("HuntForest-v0", action_type="ctbr")
    try:
        for other in (11, 12):  # other episodes first, a different forest each
            _episode_bytes(used, other, actions[:20])
        expected = _episode_bytes(fresh, 7, actions)
        assert len(expected) == 51  # the 50 steps fly
        assert _episode_bytes(used, 7, actions) == expected
        assert _episode_bytes(used, 7, actions) == expected
    finally:
        used.close()
        fresh.close()


def test_reused_obstacles_collide_and_stop_rays_like_fresh_ones():
    """Flying into the trees of a forest built from reused (and sleeping) bodies ends in the
    same collision, at the same step, as in a fresh environment; a ray down onto a trunk
    of the current forest hits that trunk."""
    forward = [np.array([1.0, 0.2, 0.0, 0.0], np.float32)] * 600
    used = HuntEnv("HuntTraverse-v0", action_type="velocity", depth=False)
    fresh = HuntEnv("HuntTraverse-v0", action_type="velocity", depth=False)
    try:
        _episode_bytes(used, 3, forward[:50])
        ep_used, ep_fresh = _episode_bytes(used, 4, forward), _episode_bytes(fresh, 4, forward)
        assert ep_used == ep_fresh and ep_used[-1][-1] == "collision"
        world = used.world
        trunks = [(b, o) for b, o in zip(world._active, used.scene.obstacles) if o.kind == "cylinder"]
        # from 1 m above each top to 1 m below it: trunks never overlap, nothing else is that high
        p_from = np.array([[o.position[0], o.position[1], o.size[1] + 1.0] for _, o in trunks])
        hits = world.first_hits(p_from, p_from - [0.0, 0.0, 2.0])
        assert hits.tolist() == [b for b, _ in trunks]
    finally:
        used.close()
        fresh.close()


def test_depth_off_drops_the_key_and_rgb_render():
    env = HuntEnv("HuntForest-v0", depth=False, render_mode="rgb_array")
    try:
        obs, _ = env.reset(seed=0)
        assert "depth" not in obs and set(obs) == set(OBSERVATION_KEYS) - {"depth"}
        img = env.render()
        assert img.shape == (240, 320, 3) and img.dtype == np.uint8 and img.std() > 5
    finally:
        env.close()


def test_egl_renderer_works_or_falls_back_with_a_warning():
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = HuntEnv("HuntForest-v0", renderer="egl", noise_scale=0.0)
    try:
        obs, _ = env.reset(seed=0)
        fell_back = any("EGL" in str(w.message) for w in caught)
        import pybullet as pb

        assert fell_back == (env.world._renderer == pb.ER_TINY_RENDERER)
        assert 0.2 < float((obs["depth"] > 0).mean()) <= 1.0
    finally:
        env.close()
    with pytest.raises(ValueError, match="renderer"):
        HuntEnv("HuntForest-v0", renderer="vulkan")
