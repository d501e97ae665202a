"""Long checks kept out of the default run: ``python -m pytest -m slow``."""

import numpy as np
import pytest

from hunt_env.bench import _rss_mb
from hunt_env.env import HuntEnv


@pytest.mark.slow
@pytest.mark.parametrize("task", ["HuntForest-v0", "HuntUrban-v0", "HuntCanopy-v0"])
def test_thousand_resets_do_not_grow_memory(task):
    env = HuntEnv(task)
    try:
        for s in range(100):
            env.reset(seed=s)
        rss = _rss_mb()
        for s in range(100, 1000):
            obs, _ = env.reset(seed=s)
        assert _rss_mb() - rss < 10.0
        assert np.all(np.isfinite(obs["depth"]))
    finally:
        env.close()


@pytest.mark.slow
def test_expert_flies_forest_episodes_without_collision():
    from controllers.hunt import HuntExpert

    env = HuntEnv("HuntForest-v0")
    expert = HuntExpert.for_env(env)
    try:
        for seed in range(5):
            obs, _ = env.reset(seed=seed)
            expert.reset(seed)
            while True:
                obs, _, term, trunc, info = env.step(expert.act(obs))
                assert not info["collision"]
                if term or trunc:
                    break
            assert info["is_success"], (seed, info["termination"])
    finally:
        env.close()
