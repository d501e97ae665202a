"""Errors that come in bursts: a two-state Markov chain per error process.

A perception error (a missed detection, a false positive, a visual-odometry dropout)
is *on* or *off* each frame.  In place of an i.i.d. draw per frame with probability
``p``, :class:`BurstChain` stays on with probability ``1 - 1 / L`` (bursts of mean
length ``L`` frames, geometrically distributed) and turns on with probability
``p / (L (1 - p))``, so that its long-run share of frames on is ``p``.  That needs
``p <= L / (L + 1)``: a constant ``p`` above it is an error, a time-varying one (a
dropout that grows with the body rate) turns on at once and lengthens its bursts to
``p / (1 - p)`` frames, so that the share is ``p`` still (1: always on).
"""

from __future__ import annotations

import numpy as np

__all__ = ["BurstChain", "burst_transitions"]


def burst_transitions(rate: float, mean_burst: float) -> tuple[float, float]:
    """``(enter, stay)``: the per-frame probabilities of turning on when off and of
    staying on when on, for the long-run share ``rate`` [0, 1] with bursts of mean length
    ``mean_burst`` [frames], or longer where ``rate > L / (L + 1)`` needs it."""
    if rate >= 1.0:
        return 1.0, 1.0
    if rate * (mean_burst + 1.0) <= mean_burst:
        return rate / (mean_burst * (1.0 - rate)), 1.0 - 1.0 / mean_burst
    return 1.0, 1.0 - (1.0 - rate) / rate


class BurstChain:
    """One error process as a two-state Markov chain advanced once per frame.

    :param name: what the chain stands for (in error messages).
    :param rate: long-run share of frames in a burst [0, 1].
    :param mean_burst: mean burst length [frames], >= 1.
    :raises ValueError: ``rate`` and ``mean_burst`` that no chain can have (``rate >
        L / (L + 1)`` with ``rate < 1``), naming both.
    """

    def __init__(self, name: str, rate: float, mean_burst: float):
        if mean_burst < 1.0:
            raise ValueError(f"{name}: a mean burst length must be >= 1 frame, got {mean_burst!r}")
        if 0.0 < rate < 1.0 and rate > mean_burst / (mean_burst + 1.0):
            raise ValueError(
                f"{name}: a long-run rate of {rate!r} needs bursts of at least rate / (1 - rate) = "
                f"{rate / (1.0 - rate):.3g} frames on average, got {mean_burst!r}"
            )
        self.name, self.rate, self.mean_burst = name, float(rate), float(mean_burst)
        # a rate of 1 never leaves the burst, a rate of 0 never enters one
        self.enter, self.stay = burst_transitions(self.rate, self.mean_burst)
        self.on = False

    def reset(self, rng: np.random.Generator) -> bool:
        """Start a new episode in the chain's stationary distribution."""
        self.on = bool(rng.random() < self.rate)
        return self.on

    def step(self, rng: np.random.Generator, rate: float | None = None) -> bool:
        """Advance one frame; whether the error is on in it.  ``rate`` overrides the
        long-run share for this frame (an error whose likelihood changes with the
        conditions): the transitions of a chain of that share."""
        enter, stay = (self.enter, self.stay) if rate is None else burst_transitions(rate, self.mean_burst)
        self.on = bool(rng.random() < (stay if self.on else enter))
        return self.on
