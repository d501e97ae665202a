"""Expert labels for distillation, gathered by a policy that flies in the one rollout loop.

:class:`Labelling` describes how one distillation episode is flown; called with the
environment (``eval.rollout.EpisodeSpec.policy_factory``) it builds a
:class:`LabellingPolicy`.  That policy holds the expert and, in a DAgger round, the
student.  The expert *shadows* every step: it receives every observation (so its UKFs,
mode switch and NMPC warm start stay consistent) and its action is the label.  With
probability ``beta`` (a coin with its own seeded generator) the expert's action is
executed, otherwise the student's; without a student the expert flies every step.

Per step it records the :class:`hunt_env.FlattenHuntObservation` vector, the label and
whether the expert's action was executed; ``episode_data()`` hands them to the rollout
loop, which returns them in the episode's record under ``"episode_data"``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from policies.base import PolicyBase

__all__ = ["Labelling", "LabellingPolicy"]


@dataclass(frozen=True)
class Labelling:
    """How one distillation episode is flown and labelled (picklable: it travels to the
    rollout workers).

    :param expert: ``policies.load`` spec of the expert (the labels).
    :param student: ``policies.load`` spec of the student (``dagger:<zip>``), or
        ``None``: the expert flies every step.
    :param beta: probability that the expert's action is the one executed at a step.
    :param coin_seed: seed of the ``beta`` coin.
    """

    expert: str
    student: str | None = None
    beta: float = 1.0
    coin_seed: int = 0

    def __post_init__(self):
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"Labelling.beta must be in [0, 1], got {self.beta!r}")

    @property
    def name(self) -> str:
        """What the episode record calls this policy."""
        if self.student is None:
            return f"label:{self.expert}"
        return f"label:{self.expert}+{self.student}@beta={self.beta:.6g},coin={self.coin_seed}"

    def __call__(self, env) -> LabellingPolicy:
        import hunt_env
        import policies

        expert = policies.load(self.expert, env)
        student = policies.load(self.student, env) if self.student is not None else None
        return LabellingPolicy(expert, student, self.beta, self.coin_seed, hunt_env.FlattenHuntObservation(env))


class LabellingPolicy(PolicyBase):
    """The expert labels every step; the expert or the student acts (module docstring).

    The expert is ``.policy``, so the rollout loop reads its ``mode`` and ``stats``.

    :param expert: the labelling policy.
    :param student: the policy that acts when the coin says so, or ``None``.
    :param beta: probability that the expert's action is executed.
    :param coin_seed: seed of the coin, drawn afresh at every ``reset``.
    :param flatten: the observation flattener of the environment.
    """

    def __init__(self, expert, student, beta: float, coin_seed: int, flatten):
        self.policy = expert
        self.student = student
        self.beta = float(beta)
        self.coin_seed = int(coin_seed)
        self.flatten = flatten
        self._start_episode()

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed)
        if self.student is not None:
            self.student.reset(seed)
        self._start_episode()

    def _start_episode(self) -> None:
        self._coin = np.random.default_rng(self.coin_seed)
        self._obs: list[np.ndarray] = []
        self._labels: list[np.ndarray] = []
        self._expert_acted: list[bool] = []

    def act(self, observation) -> np.ndarray:
        label = np.asarray(self.policy.act(observation), dtype=np.float32)  # every observation reaches the expert
        self._obs.append(self.flatten.observation(observation))
        self._labels.append(label)
        use_expert = self.student is None or self._coin.random() < self.beta
        self._expert_acted.append(use_expert)
        return label if use_expert else np.asarray(self.student.act(observation), dtype=np.float32)

    def episode_data(self) -> dict[str, np.ndarray]:
        """The episode's rows: ``obs`` (N, D) float32, ``actions`` (the labels, N x 4)
        float32 and ``expert_acted`` (N,) uint8."""
        return {
            "obs": np.asarray(self._obs, np.float32),
            "actions": np.asarray(self._labels, np.float32),
            "expert_acted": np.asarray(self._expert_acted, np.uint8),
        }
