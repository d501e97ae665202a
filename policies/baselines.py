"""Baseline policies: ``hover`` (hold position from onboard observables) and ``random``.

Both are yardsticks for the leaderboard: ``hover`` never crashes in open space but never
makes progress (it shows what success costs), ``random`` shows what an untrained policy
does.  Build them with :func:`policies.load` (``"hover"``, ``"random"``) or directly with
``HoverPolicy.for_env(env)`` / ``RandomPolicy.for_env(env)``.
"""

from __future__ import annotations

import numpy as np

from policies.base import PolicyBase

__all__ = ["HoverPolicy", "RandomPolicy"]


class HoverPolicy(PolicyBase):
    """Hover in place at the commanded altitude, heading held at take-off.

    The cascade reference controller (``controllers.cascade``) with ``speed_scale=0``:
    velocity loop to zero, altitude loop to the ``command`` altitude, from the attitude,
    visual-odometry velocity, barometric altitude and gyro only.

    :param controller: a :class:`controllers.cascade.CascadeController`.
    """

    def __init__(self, controller):
        self.controller = controller

    @classmethod
    def for_env(cls, env) -> HoverPolicy:
        """Build from the environment's published parameters (either action type)."""
        from controllers.cascade import CascadeController

        return cls(CascadeController.for_env(env, speed_scale=0.0))

    def reset(self, seed: int | None = None) -> None:
        self.controller.reset(seed)

    def act(self, observation: dict) -> np.ndarray:
        return self.controller.act(observation)


class RandomPolicy(PolicyBase):
    """Uniform random actions in the action space, seeded by :meth:`reset`.

    :param low: lower action bound (4,).
    :param high: upper action bound (4,).
    :param seed: seed of the first episode; each ``reset(seed)`` re-seeds, so the same
        seed gives the same action sequence.
    """

    def __init__(self, low, high, seed: int | None = None):
        self.low = np.asarray(low, dtype=np.float32)
        self.high = np.asarray(high, dtype=np.float32)
        if self.low.shape != self.high.shape or not np.all(self.low <= self.high):
            raise ValueError(f"RandomPolicy needs low <= high of the same shape, got {self.low!r} and {self.high!r}")
        self.reset(seed)

    @classmethod
    def for_env(cls, env, seed: int | None = None) -> RandomPolicy:
        space = env.action_space
        return cls(space.low, space.high, seed)

    def reset(self, seed: int | None = None) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, observation: dict) -> np.ndarray:
        return self._rng.uniform(self.low, self.high).astype(np.float32)
