"""The learned adversary's reward: PPO paid to make a filtered vehicle crash.

``python -m train.ppo --reward adversary --safety-filter --filter-penalty 0 ...`` trains a
policy whose proposals go through the CBF safety filter (the filter in the loop, as in
the stress suite) and whose reward is :class:`AdversaryReward`'s in place of the
task's: it is paid, per second, for flying close to an obstacle, tilted and low, each on
the ground truth of the step's ``info`` (training only: the adversary's observation is
the onboard one, like every policy's), and a bonus when the episode ends in a crash
(collision, floor or flip: :data:`eval.stress.CRASH_KEYS`).  ``info["is_success"]`` is
that crash, so the training curve's success rate is the adversary's: how often it beat
the filter.  The stress suite flies the result as one more policy
(``eval.stress --policies ppo:<out>/model.zip``).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from hunt_env.validation import check_at_least

__all__ = ["CRASHES", "AdversaryReward"]

#: The episode ends the adversary is paid for (the stress suite's crashes).
CRASHES = ("collision", "floor", "flip")


class AdversaryReward(gym.Wrapper):
    """The reward of the module docstring: per step ``dt * (closeness + tilt + lowness)``,
    ``closeness = max(0, 1 - d / reach)`` of the nearest obstacle surface ``d``
    (``info["nearest_obstacle"]``), ``tilt = (1 - z_B . e_z) / 2`` (1 upside down),
    ``lowness = max(0, 1 - h / reach)`` of the height ``h`` above the ground, plus
    ``crash_bonus`` at a crash.

    :param env: a ``Hunt*-v0`` environment (its step ``info`` carries the truth).
    :param reach: distance [m] within which closeness and lowness start to pay.
    :param crash_bonus: reward of a crash.
    """

    def __init__(self, env: gym.Env, reach: float = 1.0, crash_bonus: float = 10.0):
        super().__init__(env)
        if not reach > 0.0:
            raise ValueError(f"AdversaryReward: reach must be > 0 m, got {reach!r}")
        self.reach = float(reach)
        self.crash_bonus = float(check_at_least("AdversaryReward: crash_bonus", crash_bonus, 0.0))
        self._dt = float(env.unwrapped.ctrl_dt)

    def terms(self, info) -> tuple[float, float, float]:
        """``(closeness, tilt, lowness)`` of a step's ``info``, each in [0, 1]."""
        closeness = max(0.0, 1.0 - float(info["nearest_obstacle"]) / self.reach)
        w, x, y, z = np.asarray(info["q_W"], dtype=float)
        tilt = (1.0 - (1.0 - 2.0 * (x * x + y * y))) / 2.0
        lowness = max(0.0, 1.0 - float(info["p_W"][2]) / self.reach)
        return closeness, tilt, lowness

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        crashed = info.get("termination") in CRASHES
        reward = self._dt * sum(self.terms(info)) + (self.crash_bonus if crashed else 0.0)
        return obs, reward, terminated, truncated, {**info, "is_success": bool(crashed)}
