"""Any policy wearing the safety filter (:class:`SafePolicy`), and the observation-fed
filter it shares with the Gymnasium wrapper: the onboard estimate, the QP and the
episode's counters.

Usage::

    env = gym.make("HuntForest-v0", action_type="ctbr")
    safe = SafePolicy(policies.load("dagger:checkpoints/dagger_all_ctbr/model.zip", env), env)
    safe.reset(0); a = safe.act(obs); safe.filter_stats, safe.last_change
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from policies.base import PolicyBase, as_policy, unwrap_attr
from policies.safety_filter.config import FilterResult, SafetyFilterConfig
from policies.safety_filter.delay import CommandsInFlight, estimate_lead
from policies.safety_filter.estimate import OnboardEstimate
from policies.safety_filter.qp import SafetyFilter

__all__ = ["FILTER_STATUSES", "FilterStats", "ObservationFilter", "FilterReadout", "SafePolicy"]

#: The statuses of a :class:`FilterResult`, each counted per step in :class:`FilterStats`.
FILTER_STATUSES = ("pass", "filtered", "infeasible", "solver_failed")
#: Statuses that replace the proposal by the brake.
_BRAKE_STATUSES = ("infeasible", "solver_failed")


class FilterStats:
    """An episode's filter counters (``d``; keys in :class:`SafePolicy`).

    Besides the totals, ``d`` counts the steps of each :class:`FilterResult` status
    (:data:`FILTER_STATUSES`: ``pass``, ``filtered``, ``infeasible``, ``solver_failed``);
    they add up to ``steps``.  A status outside that tuple is counted under its own name.
    """

    def __init__(self):
        self.d = {
            "steps": 0,
            "interventions": 0,
            "intervention_rate": 0.0,
            "action_change_sum": 0.0,
            "mean_action_change": 0.0,
            "max_action_change": 0.0,
            **dict.fromkeys(FILTER_STATUSES, 0),
            "brakes": 0,
            "qp_solves": 0,
            "solve_ms_sum": 0.0,
        }

    def add(self, r: FilterResult, change_tol: float) -> None:
        """Count one filter step; a change above ``change_tol`` or a brake intervenes."""
        d = self.d
        d["steps"] += 1
        d["interventions"] += int(r.change > change_tol or r.status in _BRAKE_STATUSES)
        d["action_change_sum"] += r.change
        d["max_action_change"] = max(d["max_action_change"], r.change)
        d[r.status] = d.get(r.status, 0) + 1
        if r.status in _BRAKE_STATUSES:
            d["brakes"] += 1
        if r.solve_ms > 0:
            d["qp_solves"] += 1
            d["solve_ms_sum"] += r.solve_ms
        d["intervention_rate"] = d["interventions"] / d["steps"]
        d["mean_action_change"] = d["action_change_sum"] / d["steps"]


class ObservationFilter:
    """The filter fed from Dict observations: :class:`OnboardEstimate`, then
    :class:`SafetyFilter`, counted in :class:`FilterStats`.

    :param published: the environment's published parameters (vehicle, action type,
        camera, control rate).
    :param config: filter settings.
    """

    def __init__(self, published, config: SafetyFilterConfig):
        self.config = config
        period_s = 1.0 / published.ctrl_freq
        latencies = dict(getattr(published, "latencies", {}) or {})
        self.estimate = OnboardEstimate(
            published.camera,
            period_s,
            config,
            vehicle=published.vehicle,
            action_type=published.action_type,
            latencies=latencies,
            bounds=getattr(published, "bounds", None),
        )
        # The commands in flight between the estimate and the next command's arrival.
        self.inflight = CommandsInFlight(
            published.vehicle,
            published.action_type,
            period_s,
            estimate_lead(latencies),
            float(getattr(published, "command_delay", 0.0)),
            codegen=config.codegen,
        )
        # A down-looking camera sees crowns from above, not the trunks under them: its
        # columns end at the points (the estimate lifts the crowns' returns to body height).
        rows_config = dataclasses.replace(config, column_above=self.estimate.column_above())
        self.safety_filter = SafetyFilter(
            published.vehicle,
            published.action_type,
            rows_config,
            period_s,
            bounds=getattr(published, "bounds", None),
            inflight_s=self.inflight.duration_s,
        )
        self.reset()

    def reset(self) -> None:
        self.estimate.reset()
        self.inflight.reset()
        self.stats = FilterStats()
        self.last_result: FilterResult | None = None

    def __call__(self, observation: dict, proposal) -> FilterResult:
        """Filter ``proposal`` for ``observation`` (updates the estimate and the stats)."""
        x0, points, is_real, altitude = self.estimate.update(observation)
        est = self.estimate
        motors = est.motor_thrusts
        then = self.inflight.motors_at_estimate() if self.inflight.active else motors
        k = est.observe_thrust(observation.get("accel"), then, x0)
        if self.inflight.active:  # the state the command given now meets, about the body then
            x0, motors = self.inflight.predict(x0, motors, k, start_motors=then)
            x0, shift = CommandsInFlight.recentred(x0)
            points = points - shift
            altitude = None if altitude is None else altitude + float(shift[2])
        r = self.safety_filter.filter(
            proposal, x0, points, is_real, altitude, motors, speed_limit=est.speed_limit(), thrust_ratio=k
        )
        before = est.motor_thrusts.copy()
        command = self.estimate.applied(r.action, x0)
        self.inflight.sent(r.action, before, command)
        self.stats.add(r, self.config.change_tol)
        self.last_result = r
        return r


class FilterReadout:
    """What a filtered policy or environment exposes of its :attr:`observation_filter`:
    the :class:`SafetyFilter`, the :class:`OnboardEstimate`, the latest
    :class:`FilterResult` and the episode's ``filter_stats``."""

    observation_filter: ObservationFilter

    @property
    def safety_filter(self) -> SafetyFilter:
        return self.observation_filter.safety_filter

    @property
    def estimate(self) -> OnboardEstimate:
        return self.observation_filter.estimate

    @property
    def last_result(self) -> FilterResult | None:
        return self.observation_filter.last_result

    @property
    def filter_stats(self) -> dict[str, Any]:
        return dict(self.observation_filter.stats.d)


def _published_of(policy, env, published):
    if published is not None:
        return published
    if env is not None:
        return env.unwrapped.published
    pub = unwrap_attr(policy, "published")
    if pub is None:
        raise ValueError("SafePolicy needs env= (or published=) when the policy has no .published")
    return pub


class SafePolicy(FilterReadout, PolicyBase):
    """Any policy wearing the safety filter: ``act`` filters the wrapped policy's action.

    :param policy: the wrapped policy (anything with ``act``).
    :param env: the environment (its published parameters); optional when the policy
        has ``.published``.
    :param config: filter settings.
    :param published: published parameters instead of ``env``.

    ``filter_stats``: ``steps``, ``interventions``, ``intervention_rate``,
    ``mean_action_change`` (mean ``|a_filtered - a_proposed|_2``), ``max_action_change``,
    ``pass``, ``filtered``, ``infeasible``, ``solver_failed`` (steps of each status; they
    add up to ``steps``), ``brakes``, ``qp_solves``, ``solve_ms_sum``.
    ``last_change``, ``last_status``, ``last_result`` and ``last_proposal`` describe the
    latest step; ``filter`` (or ``safety_filter``) is the :class:`SafetyFilter`,
    ``estimate`` the :class:`OnboardEstimate`.
    """

    def __init__(self, policy, env=None, config: SafetyFilterConfig | None = None, published=None):
        self.policy = as_policy(policy)
        self.published = _published_of(policy, env, published)
        self.config = config or SafetyFilterConfig()
        self.observation_filter = ObservationFilter(self.published, self.config)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.policy.reset(seed)
        self.observation_filter.reset()
        self.last_change = 0.0
        self.last_status = "none"
        self.last_proposal = None

    @property
    def filter(self) -> SafetyFilter:
        """The :class:`SafetyFilter` (as ``safety_filter``)."""
        return self.observation_filter.safety_filter

    @property
    def mode(self):
        return getattr(self.policy, "mode", None)

    @property
    def stats(self):
        return getattr(self.policy, "stats", None)

    def filter_action(self, observation: dict, proposal) -> np.ndarray:
        """Filter ``proposal`` for ``observation`` (updates the estimate and the stats)."""
        r = self.observation_filter(observation, proposal)
        self.last_change = r.change
        self.last_status = r.status
        return r.action

    def act(self, observation: dict) -> np.ndarray:
        proposal = np.asarray(self.policy.act(observation), dtype=float)
        self.last_proposal = proposal
        return self.filter_action(observation, proposal)
