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
    valid = clean > 0
    d = np.where(valid, clean, far)
    if d.dtype != np.float64:
        d = d.astype(np.float64)
    # Each step between two neighbours once (|a - b| and the nearer side are symmetric):
    # rows i, i + 1 and columns j, j + 1.
    step_v = np.abs(d[1:] - d[:-1])
    step_h = np.abs(d[:, 1:] - d[:, :-1])
    jump_v = step_v > jump * np.minimum(d[1:], d[:-1])
    jump_h = step_h > jump * np.minimum(d[:, 1:], d[:, :-1])
    ramp_v, ramp_h = RAMP_RATIO * step_v, RAMP_RATIO * step_h
    # A pixel on the image border has no neighbour beyond it, hence no step across to
    # compare with: only rows 1..H-2 judge their vertical steps, columns 1..W-2 their
    # horizontal ones.  Of a pixel's two steps along one axis at most one is RAMP_RATIO
    # times the other.
    up, down, left, right = step_v[:-1], step_v[1:], step_h[:, :-1], step_h[:, 1:]
    up_edge = jump_v[:-1] & (up > ramp_v[1:])
    down_edge = jump_v[1:] & (down > ramp_v[:-1])
    left_edge = jump_h[:, :-1] & (left > ramp_h[:, 1:])
    right_edge = jump_h[:, 1:] & (right > ramp_h[:, :-1])
    # The other side of the largest discontinuity, per pixel (of two equal steps the first
    # of up, down, left, right); ``largest`` is 0 where there is none (a jump is > 0).
    other, largest = d.copy(), np.zeros(d.shape)
    np.copyto(other[1:-1], d[:-2], where=up_edge)
    np.copyto(other[1:-1], d[2:], where=down_edge)
    np.copyto(largest[1:-1], up, where=up_edge)
    np.copyto(largest[1:-1], down, where=down_edge)
    left_edge &= left > largest[:, 1:-1]
    np.copyto(other[:, 1:-1], d[:, :-2], where=left_edge)
    np.copyto(largest[:, 1:-1], left, where=left_edge)
    right_edge &= right > largest[:, 1:-1]
    np.copyto(other[:, 1:-1], d[:, 2:], where=right_edge)
    np.copyto(largest[:, 1:-1], right, where=right_edge)
    is_edge = (largest > 0) & (valid | (other < far))
    edge = np.flatnonzero(is_edge)
    u = rng.random(d.shape).reshape(-1)[edge]
    out = np.array(depth, dtype=np.float32, copy=True)
    flat_out = out.reshape(-1)
    flat_out[edge[u < 0.5 * rate]] = 0.0
    fly = (u >= 0.5 * rate) & (u < rate)
    if fly.any():
        at = edge[fly]
        here, there = d.reshape(-1)[at], other.reshape(-1)[at]
        lo, hi = np.minimum(here, there), np.maximum(here, there)
        flying = (lo + rng.random(lo.shape) * (hi - lo)).astype(np.float32)
        flying[flying >= far] = 0.0
        flat_out[at] = flying
    return out
