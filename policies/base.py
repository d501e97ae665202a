"""The one policy interface of the package (``docs/ARCHITECTURE.md``, the policies floor).

A policy is anything with::

    reset(seed: int | None = None) -> None
    act(observation: dict) -> np.ndarray                      # one Dict observation -> action (4,)
    predict(observation, state=None, episode_start=None, deterministic=True) -> (action, state)

``predict`` has stable-baselines3's shape, so code written for an SB3 model runs a policy
unchanged.  :class:`PolicyBase` derives ``predict`` from ``act``; :func:`as_policy`
gives the full interface to a third party's object that only has ``act``.

Optional attributes the evaluation reads when present (``eval.metrics``): ``mode`` (the
operating regime, an enum with ``.value`` or a string, e.g. ``"loiter"``/``"track"``),
``stats`` (counters such as ``nmpc_failed``, ``fallback_shift``, ``fallback_brake``,
``switches``) and, on a safety-filtered policy, ``filter_stats`` with ``steps``,
``interventions`` and ``mean_action_change`` (mean over steps of
``|a_filtered - a_proposed|_2``).  A wrapper exposes what it wraps as ``.policy``.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Policy", "PolicyBase", "PolicyAdapter", "as_policy", "unwrap_attr"]


@runtime_checkable
class Policy(Protocol):
    """Structural type of a policy: ``reset``, ``act`` and SB3's ``predict``."""

    def reset(self, seed: int | None = None) -> None: ...

    def act(self, observation: dict) -> np.ndarray: ...

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]: ...


def _is_batched(observation: dict) -> bool:
    return np.asarray(observation["attitude"]).ndim == 2


class PolicyBase:
    """Mixin: ``reset`` (no-op) and SB3's ``predict`` from ``act``.

    ``predict`` takes one Dict observation or a batch of one (leading axis of length 1)
    and returns the action with the same batching; ``episode_start`` true resets.
    """

    def reset(self, seed: int | None = None) -> None:
        """Forget the episode; ``seed`` seeds any randomness of the policy."""

    def act(self, observation: dict) -> np.ndarray:  # pragma: no cover - the interface
        raise NotImplementedError

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """stable-baselines3's ``predict``: ``(action, state)``.

        :param observation: a Dict observation, or a batch of one (arrays with a leading
            axis of length 1).
        :param state: recurrent state, returned unchanged.
        :param episode_start: if true (first entry for a batch), the policy is reset.
        :param deterministic: accepted for the interface.
        """
        if episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]):
            self.reset()
        batched = _is_batched(observation)
        if batched:
            n = np.asarray(observation["attitude"]).shape[0]
            if n != 1:
                raise ValueError(f"predict takes one observation or a batch of one, got a batch of {n}")
            observation = {k: np.asarray(v)[0] for k, v in observation.items()}
        action = np.asarray(self.act(observation))
        return (action[None, :] if batched else action), state


class PolicyAdapter(PolicyBase):
    """Gives a third party's object with only ``act`` (and maybe ``reset``) the full
    :class:`Policy` interface; other attributes (``mode``, ``stats``, ...) pass through.

    :param policy: the wrapped object.
    """

    def __init__(self, policy: Any):
        self.policy = policy

    def reset(self, seed: int | None = None) -> None:
        reset = getattr(self.policy, "reset", None)
        if reset is not None:
            reset(seed)

    def act(self, observation: dict) -> np.ndarray:
        return self.policy.act(observation)

    def __getattr__(self, name: str):
        # Only reached for attributes this class lacks: mode, stats, filter_stats, ...
        if name == "policy":
            raise AttributeError(name)
        return getattr(self.policy, name)


def as_policy(obj: Any, name: str = "policy") -> Policy:
    """``obj`` itself if it is a :class:`Policy`, else a :class:`PolicyAdapter` around it.

    :param obj: an object with at least ``act(observation)``.
    :param name: what to call it in the error message.
    :raises TypeError: if ``obj`` has no callable ``act``.
    """
    if not callable(getattr(obj, "act", None)):
        raise TypeError(f"{name} ({type(obj).__name__}) has no act(observation) method")
    if isinstance(obj, Policy):
        return obj
    return PolicyAdapter(obj)


def unwrap_attr(policy: Any, name: str, default: Any = None) -> Any:
    """``policy.name``, else the same attribute on ``policy.policy`` (wrappers), and so on."""
    seen = 0
    while policy is not None and seen < 8:
        try:
            return object.__getattribute__(policy, name)
        except AttributeError:
            pass
        try:
            policy = object.__getattribute__(policy, "policy")
        except AttributeError:
            return default
        seen += 1
    return default
