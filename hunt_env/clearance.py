"""Exact distance from a point to a scene's obstacles (for scoring, never observed)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from hunt_env.scenes.base import Scene

_K = 8  # nearest trunk axes examined before the exact bound says the rest are farther
#: Up to this many trunks every one is measured (one vectorised pass costs less than a
#: k-d tree query); above it the tree picks the nearest first.  Either way the result is
#: the minimum over every trunk of the same per-trunk distance.
_ALL_TRUNKS_MAX = 400


class Clearance:
    """Vectorised point-to-surface distance for every obstacle of a scene.

    Built once per reset; :meth:`nearest` is a k-d tree query with an exact bound.
    Distances are from the query point to the obstacle surface [m] (negative inside);
    the vehicle's own radius is not subtracted.
    """

    def __init__(self, scene: Scene):
        cyl = [o for o in scene.obstacles if o.kind == "cylinder"]
        box = [o for o in scene.obstacles if o.kind == "box"]
        sph = [o for o in scene.obstacles if o.kind == "sphere"]
        self._cyl_c = np.array([o.position for o in cyl]).reshape(-1, 3)
        self._cyl_rh = np.array([o.size for o in cyl]).reshape(-1, 2)
        # Horizontal k-d tree of trunk axes: a trunk at horizontal distance d from the
        # point is at least d - r_max away, which bounds everything past the k nearest.
        self._cyl_tree = cKDTree(self._cyl_c[:, :2]) if len(cyl) > _ALL_TRUNKS_MAX else None
        self._cyl_rmax = float(self._cyl_rh[:, 0].max()) if len(cyl) else 0.0
        self._box_c = np.array([o.position for o in box]).reshape(-1, 3)
        self._box_h = np.array([o.size for o in box]).reshape(-1, 3)
        yaw = np.array([o.yaw for o in box])
        self._box_cs = np.stack([np.cos(yaw), np.sin(yaw)], axis=1).reshape(-1, 2)
        self._sph_c = np.array([o.position for o in sph]).reshape(-1, 3)
        self._sph_r = np.array([o.size[0] for o in sph])

    def nearest(self, p_W: np.ndarray) -> float:
        """Distance [m] from ``p_W`` to the nearest obstacle surface (inf if none)."""
        best = np.inf
        if len(self._cyl_c):
            best = self._nearest_cylinder(p_W)
        if len(self._box_c):
            d = p_W - self._box_c
            c, s = self._box_cs[:, 0], self._box_cs[:, 1]
            local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
            q = np.abs(local) - self._box_h
            outside = np.linalg.norm(np.maximum(q, 0), axis=1)
            best = min(best, float(np.min(outside + np.minimum(q.max(axis=1), 0))))
        if len(self._sph_c):
            best = min(best, float(np.min(np.linalg.norm(p_W - self._sph_c, axis=1) - self._sph_r)))
        return best

    def _cylinder_distances(self, p_W: np.ndarray, idx) -> np.ndarray:
        d = p_W - self._cyl_c[idx]
        rh = self._cyl_rh[idx]
        radial = np.hypot(d[:, 0], d[:, 1]) - rh[:, 0]
        axial = np.abs(d[:, 2]) - 0.5 * rh[:, 1]
        outside = np.hypot(np.maximum(radial, 0), np.maximum(axial, 0))
        return outside + np.minimum(np.maximum(radial, axial), 0)

    def _nearest_cylinder(self, p_W: np.ndarray) -> float:
        if self._cyl_tree is not None:
            dh, idx = self._cyl_tree.query(p_W[:2], k=_K)
            best = float(np.min(self._cylinder_distances(p_W, idx)))
            if best <= dh[-1] - self._cyl_rmax:  # exact: every other trunk is farther
                return best
        return float(np.min(self._cylinder_distances(p_W, slice(None))))
