"""``hunt_env.privileged``: the privileged interface reads the simulator's truth, changes
nothing, and no onboard policy reaches it (only ``hunt_oracle`` does)."""

from __future__ import annotations

import math
import os

import gymnasium as gym
import numpy as np
import pytest
from conftest import mannequin_at, open_scene

import hunt_env  # noqa: F401  (registers the ids)
import policies
from eval.entries import discover_policies
from hunt_env import privileged
from hunt_env.actions import hover_action
from hunt_env.privileged import ObstacleGeometry, privileged_state
from hunt_env.scenes.base import Obstacle

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _hover(env):
    return hover_action(env.unwrapped.published.action_type, env.unwrapped.published.vehicle)


def test_privileged_state_is_the_simulator_truth():
    env = gym.make("HuntForest-v0", time_limit=2.0)
    try:
        obs, info = env.reset(seed=1_000_000)
        for _ in range(5):
            obs, _, _, _, info = env.step(_hover(env))
        truth = privileged_state(env)
        st = env.unwrapped.world.state()  # PyBullet's base pose and velocity
        np.testing.assert_array_equal(truth.p_WB, st.p_WB)
        np.testing.assert_array_equal(truth.v_WB, st.v_WB)
        np.testing.assert_array_equal(truth.q_WB, st.q_WB)
        np.testing.assert_array_equal(truth.omega_B, st.omega_B)
        np.testing.assert_array_equal(truth.p_WB, info["p_W"])
        np.testing.assert_array_equal(truth.a_WB, info["a_W"])
        assert truth.t == pytest.approx(info["t"]) == pytest.approx(5 * env.unwrapped.ctrl_dt)
        # the target, and the take-off frame, as info reports them for scoring
        np.testing.assert_array_equal(truth.p_WT, info["target_p_W"])
        np.testing.assert_array_equal(truth.v_WT, info["target_v_W"])
        assert truth.target_kind == "mannequin" and truth.target_half_extents == (0.2, 0.25, 0.9)
        np.testing.assert_array_equal(truth.start_p_W, info["start_p_W"])
        assert truth.start_yaw == info["start_yaw"] and truth.phase == info["phase"] == "search"
        # the whole map: every obstacle of the scene, the nearest as far as info's clearance
        scene = env.unwrapped.scene
        assert len(truth.obstacles) == len(scene.obstacles) > 200
        assert sorted(truth.obstacles.index.tolist()) == list(range(len(scene.obstacles)))
        assert all(scene.obstacles[i] is o for i, o in zip(truth.obstacles.index, truth.obstacles.obstacles))
        assert truth.obstacles.distance[0] == pytest.approx(info["nearest_obstacle"], abs=1e-12)
        assert np.all(np.diff(truth.obstacles.distance) >= 0)
        np.testing.assert_allclose(
            np.linalg.norm(truth.obstacles.nearest_W - truth.p_WB, axis=1), np.abs(truth.obstacles.distance)
        )
        # within a radius: exactly the obstacles whose surface is that close
        near = privileged_state(env, radius=10.0)
        assert len(near.obstacles) == int(np.sum(truth.obstacles.distance <= 10.0))
        assert np.all(near.obstacles.distance <= 10.0)
        with pytest.raises(ValueError, match="radius"):
            privileged_state(env, radius=-1.0)
        with pytest.raises(ValueError):  # read-only: the truth cannot be edited through it
            truth.p_WB[0] = 1.0
    finally:
        env.close()


def test_before_reset_it_says_so():
    env = gym.make("HuntTraverse-v0")
    try:
        with pytest.raises(RuntimeError, match="after reset"):
            privileged_state(env)
    finally:
        env.close()


def test_nearest_surface_points_of_each_kind():
    yaw = math.radians(90.0)
    scene = open_scene(
        obstacles=(
            Obstacle("cylinder", (10.0, 0.0, 5.0), (0.5, 10.0)),
            Obstacle("box", (0.0, 10.0, 2.0), (1.0, 3.0, 2.0), yaw),
            Obstacle("sphere", (0.0, -10.0, 1.0), (0.5,)),
        )
    )
    g = ObstacleGeometry(scene)
    q, d = g.nearest_points(np.array([7.0, 0.0, 2.0]))
    np.testing.assert_allclose(q[0], [9.5, 0.0, 2.0])  # the trunk's side
    assert d[0] == pytest.approx(2.5)
    # above the trunk's top: the rim of its top face
    q, d = g.nearest_points(np.array([10.0 - 0.5 - 3.0, 0.0, 14.0]))
    np.testing.assert_allclose(q[0], [9.5, 0.0, 10.0])
    assert d[0] == pytest.approx(5.0)
    # the box turned 90 deg: its local x (half 1 m) lies along W's y, local y (3 m) along -x
    q, d = g.nearest_points(np.array([5.0, 10.0, 2.0]))
    np.testing.assert_allclose(q[1], [3.0, 10.0, 2.0], atol=1e-12)
    assert d[1] == pytest.approx(2.0)
    q, d = g.nearest_points(np.array([0.0, 10.5, 2.0]))  # inside: out through the nearest face
    np.testing.assert_allclose(q[1], [0.0, 11.0, 2.0], atol=1e-12)
    assert d[1] == pytest.approx(-0.5)
    q, d = g.nearest_points(np.array([0.0, -10.0, 4.0]))
    np.testing.assert_allclose(q[2], [0.0, -10.0, 1.5])
    assert d[2] == pytest.approx(2.5)
    # footprints at 2 m grown by 0.5 m; a sphere below reaches it only where it is grown enough
    centres, r = g.footprints(2.0, 0.5)
    np.testing.assert_allclose(centres, [[10.0, 0.0], [0.0, 10.0], [0.0, -10.0]])
    assert r[0] == pytest.approx(1.0) and r[1] == pytest.approx(math.hypot(1.0, 3.0) + 0.5)
    assert np.isnan(r[2])  # the bush's top, grown, just touches 2 m
    assert g.footprints(1.5, 0.5)[1][2] == pytest.approx(math.sqrt(1.0 - 0.25))
    np.testing.assert_allclose(g.upright_span()[:2], [[0.0, 10.0], [0.0, 4.0]])
    assert np.all(np.isnan(g.upright_span()[2]))


def test_calling_it_changes_no_observation_or_draw():
    """Two episodes from one seed, one read every step: the same observations, rewards
    and info (nothing drawn, nothing moved)."""
    runs = []
    for read in (False, True):
        env = gym.make("HuntForest-v0", time_limit=1.0, action_type="ctbr")
        try:
            obs, _ = env.reset(seed=1_000_003)
            trace = [obs]
            for k in range(25):
                if read:
                    privileged_state(env, radius=8.0 if k % 2 else None)
                a = np.array([0.1 * math.sin(0.3 * k), 0.05, -0.05, 0.02], np.float32)
                obs, reward, term, trunc, info = env.step(a)
                trace.append((obs, reward, term, trunc, info["p_W"], info["nearest_obstacle"]))
            runs.append(trace)
        finally:
            env.close()
    for a, b in zip(*runs):
        a, b = (a, b) if isinstance(a, tuple) else ((a,), (b,))
        for x, y in zip(a, b):
            if isinstance(x, dict):
                for key in x:
                    np.testing.assert_array_equal(x[key], y[key], err_msg=key)
            else:
                np.testing.assert_array_equal(x, y)


def test_a_still_target_and_its_confidence():
    scene = open_scene(target=mannequin_at((8.0, 0.0, 0.9)))
    env = gym.make("HuntForest-v0", time_limit=2.0)
    try:
        env.reset(seed=0, options={"scene": scene})
        for _ in range(3):
            env.step(_hover(env))
        truth = privileged_state(env)
        np.testing.assert_array_equal(truth.p_WT, [8.0, 0.0, 0.9])
        np.testing.assert_array_equal(truth.v_WT, np.zeros(3))
        assert len(truth.obstacles) == 0
        # 8 m ahead in the open: in view at the detector's noise-free confidence
        # exp(-range / 20 m) at most, above the 0.4 that acquires it
        assert 0.4 < truth.target_confidence <= math.exp(-7.0 / 20.0)
        assert truth.phase == "track"
    finally:
        env.close()


# ---------------------------------------------------------------------------- the guard
class _Published:
    """The simulator seen from a flight computer: its published parameters, nothing else."""

    def __init__(self, env):
        self.published = env.unwrapped.published
        self.observation_space = env.observation_space
        self.action_space = env.action_space

    def __getattr__(self, name):
        raise AssertionError(f"an onboard policy read env.unwrapped.{name}, which is not published")


class _OnboardView(gym.Env):
    """What an onboard policy may see of an environment: its spaces and published
    parameters (a wrapper may wrap it; stepping it is the rollout's job, not the policy's)."""

    def __init__(self, env):
        self.observation_space = env.observation_space
        self.action_space = env.action_space
        self.metadata = env.metadata
        self._view = _Published(env)

    @property
    def unwrapped(self):
        return self._view

    def __getattr__(self, name):
        raise AssertionError(f"an onboard policy read env.{name}, which is not published")


def _onboard_entries():
    """Every onboard spec: the named policies (less the privileged ones) and each
    shipped checkpoint, with the environment keywords it flies with."""
    onboard = [name for name in policies.NAMED_POLICIES if name not in policies.registry.PRIVILEGED_SPECS]
    out = [(name, "HuntTraverse-v0", {}) for name in onboard]
    out.append(('hunt:{"standoff": "radial"}', "HuntForest-v0", {}))
    for e in discover_policies(os.path.join(HERE, "checkpoints")):
        if ":" in e.spec:
            out.append((e.spec, e.envs[0], dict(e.env_kwargs)))
    return out


@pytest.mark.parametrize("spec, env_id, kwargs", _onboard_entries(), ids=lambda v: str(v)[-40:])
def test_no_onboard_policy_reads_privileged_truth(spec, env_id, kwargs, monkeypatch):
    """Every onboard policy flies its first steps with ``privileged_state`` made to raise
    and built from an environment that shows it only its published parameters."""

    def forbidden(*args, **kw):
        raise AssertionError(f"{spec} called the privileged interface")

    monkeypatch.setattr(privileged, "privileged_state", forbidden)
    monkeypatch.setattr(privileged, "obstacle_geometry", forbidden)
    env = gym.make(env_id, time_limit=1.0, **kwargs)
    try:
        policy = policies.load(spec, _OnboardView(env))
        assert not getattr(policy, "privileged", False)
        obs, _ = env.reset(seed=1_000_001)
        policy.reset(1_000_001)
        for _ in range(5):
            obs, _, term, trunc, _ = env.step(policy.act(obs))
            assert not (term or trunc)
    finally:
        env.close()


def test_the_oracle_is_privileged_and_reads_it_every_step(monkeypatch):
    env = gym.make("HuntTraverse-v0", time_limit=1.0, action_type="ctbr")
    try:
        with pytest.raises(AssertionError, match="not published"):
            policies.load("hunt_oracle", _OnboardView(env)).act(env.reset(seed=1)[0])
        calls = []
        real = privileged.privileged_state

        def counted(e, *args, **kw):
            calls.append(e)
            return real(e, *args, **kw)

        monkeypatch.setattr(privileged, "privileged_state", counted)
        oracle = policies.load("hunt_oracle", env)
        assert oracle.privileged and "hunt_oracle" in policies.registry.PRIVILEGED_SPECS
        obs, _ = env.reset(seed=1_000_001)
        oracle.reset(1_000_001)
        for _ in range(4):
            obs, *_ = env.step(oracle.act(obs))
        assert len(calls) == 4 and all(c is env for c in calls)
        assert oracle.stats["privileged_reads"] == oracle.stats["steps"] == 4
    finally:
        env.close()
