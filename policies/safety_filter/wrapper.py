"""The safety filter as a Gymnasium action wrapper, for the RL side.

Usage::

    env = FlattenHuntObservation(SafetyFilterWrapper(gym.make("HuntForest-v0")))
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from policies.safety_filter.config import SafetyFilterConfig
from policies.safety_filter.policy import FilterReadout, ObservationFilter

__all__ = ["SafetyFilterWrapper"]


class SafetyFilterWrapper(FilterReadout, gym.ActionWrapper):
    """The safety filter as a Gymnasium action wrapper around a ``Hunt*-v0`` env (Dict
    observation; put :class:`hunt_env.FlattenHuntObservation` outside it).

    ``info["safety_filter"]`` carries ``status``, ``change`` and the proposed action;
    ``filter_stats`` the episode's counters (as :class:`policies.safety_filter.SafePolicy`);
    ``safety_filter``, ``estimate`` and ``last_result`` as :class:`FilterReadout`.
    """

    def __init__(self, env: gym.Env, config: SafetyFilterConfig | None = None):
        super().__init__(env)
        self.config = config or SafetyFilterConfig()
        self.observation_filter = ObservationFilter(env.unwrapped.published, self.config)
        self._obs = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.observation_filter.reset()
        self._obs = obs
        return obs, info

    def action(self, action):
        if self._obs is None:
            raise RuntimeError("SafetyFilterWrapper: call reset() before step()")
        return self.observation_filter(self._obs, action).action

    def step(self, action):
        proposal = np.asarray(action, dtype=np.float32)
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        self._obs = obs
        r = self.last_result
        info = dict(info)
        info["safety_filter"] = {"status": r.status, "change": r.change, "proposal": proposal}
        return obs, reward, terminated, truncated, info
