"""Shared fixtures: small hand-made scenes and clean environments."""

from __future__ import annotations

import pytest

import hunt_env  # registers the ids; FlattenHuntObservation below
from hunt_env.env import HuntEnv
from hunt_env.scenes.base import Obstacle, Scene, Target, TargetPath


def open_scene(altitude=2.0, obstacles=(), target=None):
    """An empty field with optional obstacles, take-off at (0, 0, altitude), heading +x."""
    return Scene(tuple(obstacles), (-50.0, 150.0, -50.0, 50.0), (0.0, 0.0, altitude), 0.0, target)


def wall(x, half_width=10.0, height=10.0):
    return Obstacle("box", (x + 0.25, 0.0, height / 2), (0.25, half_width, height / 2))


def mannequin_at(p):
    return Target("mannequin", TargetPath.stationary(p))


@pytest.fixture(scope="session")
def tiny_expert_dataset(tmp_path_factory):
    """Two 2 s HuntForest-v0 expert episodes of ``train.distill --method collect`` (ctbr
    data with velocity labels): the students' and fine-tuning tests' training data."""
    import os

    from train import distill

    out = str(tmp_path_factory.mktemp("expert_data"))
    distill.main(
        ["--method", "collect", "--env", "HuntForest-v0", "--episodes", "2", "--workers", "0", "--out", out,
         "--name", "t", "--env-kwargs", '{"time_limit": 2.0}', "--no-progress"]
    )  # fmt: skip
    return os.path.join(out, "t_data.npz")


@pytest.fixture
def clean_env():
    envs = []

    def make(task="HuntForest-v0", **kw):
        kw.setdefault("noise_scale", 0.0)
        env = HuntEnv(task=task, **kw)
        envs.append(env)
        return env

    yield make
    for e in envs:
        e.close()


__all__ = ["open_scene", "wall", "mannequin_at", "Obstacle", "Scene", "Target", "TargetPath"]


def assert_sb3_agrees(ours, sb3_model, env, seed: int, steps: int, also=(), atol: float = 1e-6) -> int:
    """Fly ``ours`` (a ``policies.load`` policy) closed loop from ``env.reset(seed)`` and
    assert at every step that SB3's ``predict(flat_obs, state, episode_start,
    deterministic=True)`` on ``sb3_model`` (and ``act`` of every policy in ``also``) gives
    its action within ``atol``.  Returns the steps flown (fewer when the episode ends)."""
    import numpy as np

    flat = hunt_env.FlattenHuntObservation(env)
    obs, _ = env.reset(seed=seed)
    ours.reset()
    state, start = None, np.array([True])
    for k in range(steps):
        a = ours.act(obs)
        b, state = sb3_model.predict(flat.observation(obs)[None], state=state, episode_start=start, deterministic=True)
        start = np.array([False])
        np.testing.assert_allclose(a, b[0], atol=atol)
        for other in also:
            np.testing.assert_allclose(a, other.act(obs), atol=atol)
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            return k + 1
    return steps


def tiny_ppo_argv(env: str, action_type: str, time_limit: float, batch_size: int = 64, n_epochs: int = 1,
                  checkpoint_freq: int = 64, n_envs: int | None = 1) -> list[str]:  # fmt: skip
    """``train.ppo`` options of a run that finishes in seconds: 64-step rollouts, short
    episodes, no progress bar or TensorBoard (``n_envs=None`` leaves the option out)."""
    import json

    argv = [
        "--env", env, "--action-type", action_type, "--env-kwargs", json.dumps({"time_limit": time_limit}),
        "--n-steps", "64", "--batch-size", str(batch_size), "--n-epochs", str(n_epochs),
        "--checkpoint-freq", str(checkpoint_freq), "--curve-bin", "64", "--no-progress-bar", "--no-tensorboard",
    ]  # fmt: skip
    return argv + (["--n-envs", str(n_envs)] if n_envs is not None else [])
