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

import numba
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

    The same image and the same draws from ``rng`` as :func:`_edge_artefacts_numpy`, bit
    for bit: one uniform per pixel, then one per flying pixel.

    :returns: a new float32 image; ``depth`` itself when ``rate`` is 0.
    """
    if rate <= 0.0:
        return depth
    clean = np.asarray(clean)
    # A missing return reads as the far plane in clean's own precision (np.where's), and
    # a flying pixel is compared with the far plane in float32 (numpy's weak scalar).
    fill = float(np.result_type(clean.dtype, far).type(far))
    u = rng.random(clean.shape)
    out = np.array(depth, dtype=np.float32, copy=True)
    at, lo, hi = _edge_pass(clean, out, u, fill, float(far), float(jump), float(rate))
    if at.size:
        _mix_flying(out, at, lo, hi, rng.random(at.size), np.float32(far))
    return out


# Hand-written: no library computes stereo edge artefacts, and on a 64 x 48 image numpy's
# per-call overhead (some 30 whole-image operations) costs more than the arithmetic.
@numba.njit(cache=True)
def _edge_pass(clean, out, u, fill, far, jump, rate):
    """Classify every pixel of ``clean`` as :func:`_edge_artefacts_numpy` does (the same
    float64 steps, border rules and tie-break up, down, left, right), drop the edge pixels
    whose ``u`` is below ``rate / 2`` in ``out`` and return the flying ones: their flat
    indices in order and the near and far sides of their largest jump."""
    h, w = clean.shape
    d = np.empty((h, w))
    for i in range(h):
        for j in range(w):
            c = clean[i, j]
            d[i, j] = np.float64(c) if c > 0 else fill
    flat_out = out.reshape(-1)
    flat_u = u.reshape(-1)
    at = np.empty(h * w, np.int64)
    lo = np.empty(h * w)
    hi = np.empty(h * w)
    n = 0
    drop = 0.5 * rate
    # Selects and non-short-circuit ``&`` instead of branches: edges are too many and too
    # scattered for the branch predictor.
    for i in range(h):
        vertical = 0 < i < h - 1
        for j in range(w):
            here = d[i, j]
            other = here
            largest = 0.0
            if vertical:
                up_side, down_side = d[i - 1, j], d[i + 1, j]
                up, down = abs(here - up_side), abs(down_side - here)
                up_edge = (up > jump * (here if here < up_side else up_side)) & (up > RAMP_RATIO * down)
                down_edge = (down > jump * (down_side if down_side < here else here)) & (down > RAMP_RATIO * up)
                other = up_side if up_edge else other
                largest = up if up_edge else largest
                other = down_side if down_edge else other
                largest = down if down_edge else largest
            if 0 < j < w - 1:
                left_side, right_side = d[i, j - 1], d[i, j + 1]
                left, right = abs(here - left_side), abs(right_side - here)
                left_edge = (left > jump * (here if here < left_side else left_side)) & (left > RAMP_RATIO * right)
                left_edge &= left > largest
                other = left_side if left_edge else other
                largest = left if left_edge else largest
                right_edge = (right > jump * (right_side if right_side < here else here)) & (right > RAMP_RATIO * left)
                right_edge &= right > largest
                other = right_side if right_edge else other
                largest = right if right_edge else largest
            edge = (largest > 0) & ((clean[i, j] > 0) | (other < far))
            k = i * w + j
            x = flat_u[k]
            flat_out[k] = 0.0 if edge & (x < drop) else flat_out[k]
            # Written at every pixel, kept (n advanced) only at a flying one.
            at[n] = k
            lo[n] = here if here < other else other
            hi[n] = other if here < other else here
            n += edge & (x >= drop) & (x < rate)
    return at[:n], lo[:n], hi[:n]


@numba.njit(cache=True)
def _mix_flying(out, at, lo, hi, r, far32):
    """The flying pixels' depths, uniform between ``lo`` and ``hi`` by ``r`` (float64,
    then float32), no return at or beyond the far plane."""
    flat_out = out.reshape(-1)
    for m in range(at.size):
        flying = np.float32(lo[m] + r[m] * (hi[m] - lo[m]))
        flat_out[at[m]] = 0.0 if flying >= far32 else flying


def _edge_artefacts_numpy(
    depth: np.ndarray, clean: np.ndarray, far: float, rate: float, rng: np.random.Generator, jump: float = EDGE_JUMP
) -> np.ndarray:
    """:func:`edge_artefacts` in numpy operations on the whole image: the reference the
    compiled pass is tested against (``tests/test_depth_edges.py``)."""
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
