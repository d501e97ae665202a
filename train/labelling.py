"""Expert labels for distillation, gathered by a policy that flies in the one rollout loop.

:class:`Labelling` describes how one distillation episode is flown; called with the
environment (``eval.rollout.EpisodeSpec.policy_factory``) it builds a
:class:`LabellingPolicy`.  That policy holds the expert and, in a DAgger round, the
student.  Both *shadow* every step: each receives every observation (so the expert's
UKFs, mode switch and NMPC warm start, and a recurrent student's memory, stay
consistent) and the expert's action is the label.  Who acts:

* no student: the expert, its executed action perturbed by Gaussian noise of
  ``noise_std`` (DART: the data then shows the expert recovering from small errors;
  the label stays the clean action);
* a student with ``gate`` (expert-gated DAgger, as in Loquercio et al. 2021): the
  student, until its action strays more than ``gate`` (L2, normalised units) from the
  expert's; the expert then flies ``takeover_steps`` steps before the student resumes;
* a student without ``gate``: a coin with probability ``beta`` (its own seeded
  generator) picks the expert, otherwise the student.

Per step it records the :class:`hunt_env.FlattenHuntObservation` vector, the label,
whether the expert's action was executed, whether the expert was tracking and, for an expert with
``plan_velocity_action`` (the HUNT expert), the ``velocity`` label of its plan, so one
expert episode in a ``ctbr`` environment labels students of both action types;
``episode_data()`` hands them to the rollout loop, which returns them in the episode's
record under ``"episode_data"`` (with the loop's per-step ``rewards``).  The observation
after the last step, which no ``act`` sees, reaches it through ``observe_final`` (the
rollout loop calls it when the episode ends normally) and is kept flattened as
``final_obs``.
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
    :param beta: probability that the expert's action is the one executed at a step
        (a student without ``gate``).
    :param coin_seed: seed of the ``beta`` coin and of the DART noise.
    :param gate: expert-gated DAgger: the expert takes over when the student's action is
        farther than this from the label (L2 in normalised units); ``None``: the coin.
    :param takeover_steps: control steps the expert flies after a takeover.
    :param noise_std: standard deviation of the noise on the expert's executed action
        (normalised units; the label is clean).
    """

    expert: str
    student: str | None = None
    beta: float = 1.0
    coin_seed: int = 0
    gate: float | None = None
    takeover_steps: int = 25
    noise_std: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"Labelling.beta must be in [0, 1], got {self.beta!r}")
        if self.gate is not None and not self.gate > 0.0:
            raise ValueError(f"Labelling.gate must be > 0 or None, got {self.gate!r}")
        if self.takeover_steps < 1 or self.noise_std < 0.0:
            raise ValueError(
                f"Labelling needs takeover_steps >= 1 and noise_std >= 0, got {self.takeover_steps!r}, "
                f"{self.noise_std!r}"
            )

    @property
    def name(self) -> str:
        """What the episode record calls this policy."""
        noise = f"@noise={self.noise_std:.6g}" if self.noise_std else ""
        if self.student is None:
            return f"label:{self.expert}{noise}"
        rule = f"gate={self.gate:.6g}" if self.gate is not None else f"beta={self.beta:.6g}"
        return f"label:{self.expert}+{self.student}@{rule},coin={self.coin_seed}{noise}"

    def __call__(self, env) -> LabellingPolicy:
        import hunt_env
        import policies

        expert = policies.load(self.expert, env)
        student = policies.load(self.student, env) if self.student is not None else None
        return LabellingPolicy(expert, student, self, hunt_env.FlattenHuntObservation(env))


class LabellingPolicy(PolicyBase):
    """The expert labels every step; the expert or the student acts (module docstring).

    The expert is ``.policy``, so the rollout loop reads its ``mode`` and ``stats``.

    :param expert: the labelling policy.
    :param student: the policy that may act, or ``None``.
    :param labelling: who acts when (:class:`Labelling`'s ``beta``, ``gate``,
        ``takeover_steps``, ``noise_std``, ``coin_seed``: the generator is drawn afresh
        at every ``reset``).
    :param flatten: the observation flattener of the environment.
    """

    def __init__(self, expert, student, labelling: Labelling, flatten):
        self.policy = expert
        self.student = student
        self.labelling = labelling
        self.flatten = flatten
        self._start_episode()

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed)
        if self.student is not None:
            self.student.reset(seed)
        self._start_episode()

    def _start_episode(self) -> None:
        self._coin = np.random.default_rng(self.labelling.coin_seed)
        self._takeover_left = 0
        self._obs: list[np.ndarray] = []
        self._labels: list[np.ndarray] = []
        self._velocity_labels: list[np.ndarray] = []
        self._expert_acted: list[bool] = []
        self._tracking: list[bool] = []
        self._final_obs: np.ndarray | None = None

    def act(self, observation) -> np.ndarray:
        rule = self.labelling
        label = np.asarray(self.policy.act(observation), dtype=np.float32)  # every observation reaches the expert
        self._obs.append(self.flatten.observation(observation))
        self._labels.append(label)
        self._tracking.append(str(getattr(getattr(self.policy, "mode", None), "value", "")) == "track")
        plan_velocity = getattr(self.policy, "plan_velocity_action", None)
        if plan_velocity is not None:
            self._velocity_labels.append(np.asarray(plan_velocity(), np.float32))
        if self.student is None:
            use_expert, own = True, None
        else:
            own = np.asarray(self.student.act(observation), dtype=np.float32)  # its memory sees every step
            if rule.gate is None:
                use_expert = self._coin.random() < rule.beta
            else:
                if self._takeover_left == 0 and float(np.linalg.norm(own - label)) > rule.gate:
                    self._takeover_left = rule.takeover_steps
                use_expert = self._takeover_left > 0
                self._takeover_left = max(self._takeover_left - 1, 0)
        self._expert_acted.append(use_expert)
        if not use_expert:
            return own
        if rule.noise_std > 0.0:
            noisy = label + self._coin.normal(0.0, rule.noise_std, label.shape)
            return np.clip(noisy, -1.0, 1.0).astype(np.float32)
        return label

    def observe_final(self, observation) -> None:
        """Keep the observation after the last step (flattened, as ``final_obs``); the
        rollout loop calls it once the episode has ended.  Neither the expert nor the
        student sees it: there is no step left to act on."""
        self._final_obs = np.asarray(self.flatten.observation(observation), np.float32)

    def episode_data(self) -> dict[str, np.ndarray]:
        """The episode's rows: ``obs`` (N, D) float32, ``actions`` (the labels, N x 4)
        float32, ``expert_acted`` (N,) uint8, ``tracking`` (N,) uint8 (1 where the expert's
        ``mode`` was ``track`` after the step), from an expert with a plan
        ``velocity_actions`` (N, 4) float32 and, once :meth:`observe_final` has been
        called, ``final_obs`` (D,) float32, the flattened observation after the last step."""
        data = {
            "obs": np.asarray(self._obs, np.float32),
            "actions": np.asarray(self._labels, np.float32),
            "expert_acted": np.asarray(self._expert_acted, np.uint8),
            "tracking": np.asarray(self._tracking, np.uint8),
        }
        if self._velocity_labels:
            data["velocity_actions"] = np.asarray(self._velocity_labels, np.float32)
        if self._final_obs is not None:
            data["final_obs"] = self._final_obs
        return data
