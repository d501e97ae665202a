"""Depth edge artefacts of :mod:`hunt_env.realism`: what stereo and time-of-flight
cameras return at a depth discontinuity.

A pixel whose clean depth differs from a 4-neighbour's by more than ``jump`` of the
nearer of the two, and by more than ``RAMP_RATIO`` times its step to the neighbour on its
other side (a slanted surface steps evenly), is an edge pixel (a missing return counts as
the far plane).  Each
edge pixel is, with probability ``rate``, an artefact: half of them no return (the
matcher gives up), half a *flying pixel*, a depth drawn uniformly between the two sides
of its largest jump (the mixed return that puts phantom points in free space).  The
draws come from the episode's own stream (``effect_rng(sensor_seed, "depth_edges")``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["edge_artefacts", "EDGE_JUMP", "RAMP_RATIO"]

#: Relative depth step that makes an edge (10 % of the nearer side).
EDGE_JUMP = 0.1
#: A step is a discontinuity, not a slanted surface (the ground toward the horizon), only
#: where it is this many times the step on the pixel's other side.
RAMP_RATIO = 3.0


def edge_artefacts(
    depth: np.ndarray, clean: np.ndarray, far: float, rate: float, rng: np.random.Generator, jump: float = EDGE_JUMP
) -> np.ndarray:
    """``depth`` (the noisy reading, (H, W), 0 = no return) with the artefacts at the
    edges of ``clean`` (the rendered depth, 0 = no return, ``far`` its far plane).

    :returns: a new float32 image; ``depth`` itself when ``rate`` is 0.
    """
    if rate <= 0.0:
        return depth
    d = np.where(clean > 0, clean, far).astype(np.float64)
    # The four neighbours as views of a NaN-bordered copy: on the border there is none, and
    # every comparison with NaN is false, so no step is judged there.
    padded = np.full((d.shape[0] + 2, d.shape[1] + 2), np.nan)
    padded[1:-1, 1:-1] = d
    up, down = padded[:-2, 1:-1], padded[2:, 1:-1]
    left, right = padded[1:-1, :-2], padded[1:-1, 2:]
    step_up, step_down, step_left, step_right = (np.abs(n - d) for n in (up, down, left, right))
    # The other side of the largest discontinuity to a 4-neighbour, per pixel (of two equal
    # steps the first in this order).
    other, is_edge = d.copy(), np.zeros(d.shape, bool)
    largest = np.zeros(d.shape)  # |other - d|
    for n, step, across in (
        (up, step_up, step_down),
        (down, step_down, step_up),
        (left, step_left, step_right),
        (right, step_right, step_left),
    ):
        jump_here = (step > jump * np.minimum(d, n)) & (step > RAMP_RATIO * across)
        larger = jump_here & (step > largest)
        np.copyto(other, n, where=larger)
        np.copyto(largest, step, where=larger)
        is_edge |= jump_here
    near_side = np.minimum(d, other)
    is_edge &= (clean > 0) | (other < far)
    u = rng.random(d.shape)
    out = np.array(depth, dtype=np.float32, copy=True)
    drop = is_edge & (u < 0.5 * rate)
    fly = is_edge & (u >= 0.5 * rate) & (u < rate)
    out[drop] = 0.0
    if fly.any():
        lo, hi = near_side[fly], np.maximum(d, other)[fly]
        out[fly] = (lo + rng.random(lo.shape) * (hi - lo)).astype(np.float32)
        out[fly & (out >= far)] = 0.0
    return out
