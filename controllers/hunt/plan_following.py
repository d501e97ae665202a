"""What the HUNT expert and the privileged teacher share around their NMPC: accepting a
solve, falling back on the previous plan, and stable-baselines3's ``predict``.

:class:`PlanFollowing` is a mixin.  Its host sets ``dt`` [s], ``config.max_fallback_s``,
``nmpc`` (an :class:`controllers.hunt.nmpc.NmpcCbf`), ``stats`` (with ``nmpc_slow``,
``nmpc_failed``, ``fallback_shift`` and ``fallback_brake``), ``_last_result``,
``_since_ok`` and ``last_status`` in its ``reset``, and defines ``act``.
"""

from __future__ import annotations

import numpy as np

from controllers.hunt.nmpc import NmpcResult, NmpcStatus

__all__ = ["PlanFollowing"]


class PlanFollowing:
    """The NMPC's first input while it solves; the shifted previous plan for
    ``config.max_fallback_s`` after a failure; then ``None`` (the host brakes)."""

    @property
    def predicted_states(self) -> np.ndarray | None:
        """The NMPC's last plan (N+1, 13) ``[p, v, q, omega]`` in the host's planning frame."""
        return None if self._last_result is None else self._last_result.states

    def _accept(self, res: NmpcResult | None) -> np.ndarray | None:
        """The motor thrusts (4,) [N] to fly: the first input of a usable NMPC result
        ``res`` (kept as the plan to fall back on), else :meth:`_fallback`'s."""
        if res is not None and res.status is not NmpcStatus.FAILED and np.all(np.isfinite(res.u0)):
            if res.status is NmpcStatus.SLOW:
                self.stats["nmpc_slow"] += 1
            self._last_result = res
            self._since_ok = 0.0
            self.last_status = res.status.value
            return res.u0
        self.stats["nmpc_failed"] += 1
        self._since_ok += self.dt
        self.last_status = "failed"
        return self._fallback()

    def _fallback(self) -> np.ndarray | None:
        """Motor thrusts (4,) [N] of the shifted previous plan while it lasts; ``None``
        after that: brake and hover."""
        res = self._last_result
        if res is not None and self._since_ok <= self.config.max_fallback_s:
            k = int(np.searchsorted(self.nmpc.node_times_s, self._since_ok, side="right") - 1)
            self.stats["fallback_shift"] += 1
            return res.inputs[min(k, len(res.inputs) - 1)]
        self.stats["fallback_brake"] += 1
        return None

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """stable-baselines3's ``predict``: a single Dict observation or a batch of one
        (leading axis 1) -> ``(action, state)``."""
        if episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]):
            self.reset()
        batched = np.asarray(observation["attitude"]).ndim == 2
        obs = {k: np.asarray(v)[0] for k, v in observation.items()} if batched else observation
        a = self.act(obs)
        return (a[None, :] if batched else a), state
