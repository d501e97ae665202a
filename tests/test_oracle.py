"""``controllers.hunt.oracle``: the privileged teacher ``hunt_oracle``."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from conftest import mannequin_at, open_scene

import hunt_env
import policies
from controllers.hunt.oracle import ORACLE_NMPC, HuntOracle, HuntOracleConfig
from hunt_env.scenes.base import Obstacle

#: The vehicle's collision radius [m] (the NMPC's ``r_safe`` is this plus a margin).
COLLISION_RADIUS = 0.19


def _fly(env, policy, seed, options=None):
    obs, info = env.reset(seed=seed, options=options)
    policy.reset(seed)
    trace = [info]
    while True:
        obs, _, term, trunc, info = env.step(policy.act(obs))
        trace.append(info)
        if term or trunc:
            return trace


def test_config_checks_itself_and_names_the_field():
    assert HuntOracleConfig().nmpc is ORACLE_NMPC
    assert ORACLE_NMPC.n_obstacles == 18 and ORACLE_NMPC.r_safe == 0.45 and ORACLE_NMPC.cbf_rate == 5.0
    assert ORACLE_NMPC.q_position == (20.0, 20.0, 200.0)
    for kw, match in (
        ({"heading": "free_space"}, "HuntOracleConfig.heading"),
        ({"target_cue": "never"}, "HuntOracleConfig.target_cue"),
        ({"column_points": 0}, "HuntOracleConfig.column_points"),
        ({"corridor_m": -1.0}, "HuntOracleConfig.corridor_m"),
        ({"heading_candidates": 2.5}, "HuntOracleConfig.heading_candidates"),
        ({"max_heading_offset": 2.0}, "HuntOracleConfig.max_heading_offset"),
        ({"nmpc": "fast"}, "HuntOracleConfig.nmpc"),
    ):
        with pytest.raises(ValueError, match=match):
            HuntOracleConfig(**kw)
    with pytest.raises(ValueError, match="track_tilt_limit needs nmpc.tilt_limit"):
        HuntOracleConfig(nmpc=ORACLE_NMPC.__class__(tilt_limit=None))


def test_spec_with_a_json_config():
    env = gym.make("HuntTraverse-v0", time_limit=1.0, depth=False)
    try:
        oracle = policies.load('hunt_oracle:{"target_cue": "always", "nmpc": {"slow_solve_s": 0.01}}', env)
        assert isinstance(oracle, HuntOracle) and oracle.config.target_cue == "always"
        assert oracle.nmpc.config.slow_solve_s == 0.01 and oracle.nmpc.K == 18  # the rest: ORACLE_NMPC's
        assert "hunt_oracle" in policies.known_specs() and "hunt_oracle:<json>" in policies.known_specs()
        for spec, match in (
            ("hunt_oracle:{x", "not a JSON object"),
            ('hunt_oracle:{"speedy": 1}', r"unknown HuntOracleConfig field\(s\) \['speedy'\]"),
            ('hunt_oracle:{"nmpc": {"tilt": 1}}', r"unknown NmpcConfig field\(s\) \['tilt'\]"),
        ):
            with pytest.raises(ValueError, match=match):
                policies.load(spec, env)
    finally:
        env.close()


@pytest.mark.parametrize("action_type", ["thrusts", "ctbr", "velocity"])
def test_passes_a_trunk_on_its_path(action_type):
    """A 0.3 m trunk straight ahead on the loiter line: flown past at 4 m/s without
    touching it, at the loiter altitude, on every action type."""
    trunk = Obstacle("cylinder", (10.0, 0.05, 8.0), (0.3, 16.0))
    env = gym.make("HuntTraverse-v0", speed=4.0, time_limit=6.0, depth=False, action_type=action_type)
    try:
        oracle = policies.load("hunt_oracle", env)
        trace = _fly(env, oracle, 0, {"scene": open_scene(obstacles=(trunk,))})
        assert trace[-1]["termination"] == "timeout"
        clearance = min(i["nearest_obstacle"] for i in trace)
        assert clearance > COLLISION_RADIUS + 0.1
        assert trace[-1]["p_W"][0] > 14.0  # past the trunk
        assert all(abs(i["p_W"][2] - 2.0) < 0.5 for i in trace)
        assert oracle.stats["nmpc_failed"] == 0 and oracle.stats["privileged_reads"] == oracle.stats["steps"]
    finally:
        env.close()


def test_finds_and_holds_a_mannequin_it_sees():
    """A mannequin 14 m ahead, 20 deg to the side in the open: seen, tracked, held at the
    standoff for the task's hold time (success), with ``target_cue="visible"``."""
    bearing = math.radians(20.0)
    target = mannequin_at((14.0 * math.cos(bearing), 14.0 * math.sin(bearing), 0.9))
    env = gym.make("HuntForest-v0", time_limit=15.0, depth=False)
    try:
        oracle = policies.load("hunt_oracle", env)
        trace = _fly(env, oracle, 0, {"scene": open_scene(target=target)})
        assert trace[-1]["is_success"] and trace[-1]["termination"] == "success"
        assert oracle.mode.value == "track" and oracle.stats["switches"] == 1
        d = trace[-1]["p_W"] - trace[-1]["target_p_W"]
        assert math.hypot(d[0], d[1]) == pytest.approx(3.0, abs=1.0)  # the standoff d_xy
        assert d[2] == pytest.approx(1.1, abs=1.0)  # d_z
    finally:
        env.close()


def test_traverse_at_2_m_s_without_a_collision():
    """HuntTraverse-v0 at 2 m/s, its first 10 s from a validation seed: no crash, the
    commanded progress along the take-off heading."""
    env = gym.make("HuntTraverse-v0", speed=2.0, time_limit=10.0, depth=False)
    try:
        oracle = policies.load("hunt_oracle", env)
        trace = _fly(env, oracle, 1_000_000)
        assert trace[-1]["termination"] == "timeout" and not any(i["collision"] for i in trace)
        assert min(i["nearest_obstacle"] for i in trace) > COLLISION_RADIUS
        # 10 s at 2 m/s with a 1 s ramp at 2 m/s^2, less the swerves around the trunks
        assert trace[-1]["p_W"][0] - trace[0]["p_W"][0] > 15.0
    finally:
        env.close()


@pytest.mark.slow
def test_traverse_at_2_m_s_to_success():
    env = gym.make("HuntTraverse-v0", speed=2.0, depth=False)
    try:
        trace = _fly(env, policies.load("hunt_oracle", env), 1_000_000)
        assert trace[-1]["is_success"]
    finally:
        env.close()


def test_the_oracle_plans_from_the_truth():
    """Its NMPC's first node is the true state in the take-off frame (no estimate)."""
    env = gym.make("HuntTraverse-v0", time_limit=1.0, depth=False, action_type="ctbr")
    try:
        oracle = policies.load("hunt_oracle", env)
        obs, _ = env.reset(seed=1_000_002)
        oracle.reset()
        for _ in range(10):
            obs, _, _, _, info = env.step(oracle.act(obs))
        oracle.act(obs)
        start, yaw = info["start_p_W"], info["start_yaw"]
        c, s = math.cos(yaw), math.sin(yaw)
        d = info["p_W"] - np.array([start[0], start[1], 0.0])
        p_R = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
        np.testing.assert_allclose(oracle.predicted_states[0, 0:3], p_R, atol=1e-9)
    finally:
        env.close()


@pytest.mark.parametrize("env_id", hunt_env.ENV_IDS)
def test_flies_every_task(env_id):
    """Its first second on every task (boxes in the cities, spheres in the canopy): finite
    actions in range, every solve answered."""
    env = gym.make(env_id, time_limit=1.0, depth=False, action_type="ctbr")
    try:
        oracle = policies.load("hunt_oracle", env)
        obs, _ = env.reset(seed=1_000_004)
        oracle.reset()
        for _ in range(50):
            a = oracle.act(obs)
            assert a.shape == (4,) and np.all(np.abs(a) <= 1.0)
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
        assert info["termination"] in (None, "timeout") and oracle.stats["nmpc_failed"] == 0
        assert len(oracle.last_obstacles) <= oracle.nmpc.K
    finally:
        env.close()
