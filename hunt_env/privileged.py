"""Privileged truth of a running episode: true state, obstacle geometry, target.

**No onboard policy may use this module.**  An onboard policy (the HUNT expert, the
distilled students, PPO, the baselines) sees the world only through its observation and
``env.unwrapped.published``; ``tests/test_privileged.py`` flies every onboard spec with
:func:`privileged_state` made to raise and with an environment that shows it nothing but
its published parameters.  Its users are the privileged teacher (``hunt_oracle``,
:mod:`controllers.hunt.oracle`) and critics during training; a board row flown with it
is privileged and marked so.

:func:`privileged_state` reads the simulator's truth after the last ``reset`` or
``step`` without drawing a random number, stepping the world or touching an
observation::

    import gymnasium as gym, hunt_env
    from hunt_env.privileged import privileged_state

    env = gym.make("HuntForest-v0")
    obs, info = env.reset(seed=0)
    truth = privileged_state(env, radius=15.0)
    truth.p_WB, truth.v_WB, truth.q_WB, truth.omega_B   # the vehicle in W (body rates in B)
    truth.obstacles.nearest_W                           # nearest surface point of each obstacle
    truth.p_WT, truth.v_WT                              # the target (None without one)

Frames (``hunt_env.frames``): W is the simulator's world (z up, the ground at z = 0); B
the body; the take-off frame is W's gravity axis at ``start_p_W`` turned by
``start_yaw`` (the yaw anchor of the paper's R_t while loitering).  SI units, scalar-first
quaternions.  Every array is a read-only copy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hunt_env.scenes.base import Obstacle, Scene
from hunt_env.validation import check_positive

__all__ = ["PrivilegedState", "ObstacleGeometry", "ObstacleSet", "privileged_state", "obstacle_geometry"]


def _frozen(a) -> np.ndarray:
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class ObstacleSet:
    """Obstacles of the scene and their nearest surface points to one query point.

    :param obstacles: the obstacles (``hunt_env.scenes.base.Obstacle``, in W), nearest first.
    :param nearest_W: (M, 3) the nearest point of each obstacle's surface to the query point [m].
    :param distance: (M,) distance from the query point to that surface [m], negative inside.
    :param index: (M,) each obstacle's index in ``scene.obstacles`` (and in
        :class:`ObstacleGeometry`, for queries at other points).
    """

    obstacles: tuple[Obstacle, ...]
    nearest_W: np.ndarray
    distance: np.ndarray
    index: np.ndarray

    def __len__(self) -> int:
        return len(self.obstacles)


class ObstacleGeometry:
    """Vectorised nearest surface points of a scene's obstacles (cylinders, boxes,
    spheres as ``hunt_env.scenes.base`` defines them), built once per scene.

    :param scene: the scene in W (``env.unwrapped.scene``).
    """

    def __init__(self, scene: Scene):
        self.obstacles = tuple(scene.obstacles)
        kinds = np.array([o.kind for o in self.obstacles])
        self._cyl = np.flatnonzero(kinds == "cylinder")
        self._box = np.flatnonzero(kinds == "box")
        self._sph = np.flatnonzero(kinds == "sphere")
        obs = self.obstacles
        self._cyl_c = np.array([obs[i].position for i in self._cyl], float).reshape(-1, 3)
        self._cyl_rh = np.array([obs[i].size for i in self._cyl], float).reshape(-1, 2)
        self._box_c = np.array([obs[i].position for i in self._box], float).reshape(-1, 3)
        self._box_h = np.array([obs[i].size for i in self._box], float).reshape(-1, 3)
        yaw = np.array([obs[i].yaw for i in self._box], float)
        self._box_cs = np.stack([np.cos(yaw), np.sin(yaw)], axis=1).reshape(-1, 2)
        self._sph_c = np.array([obs[i].position for i in self._sph], float).reshape(-1, 3)
        self._sph_r = np.array([obs[i].size[0] for i in self._sph], float)
        # A horizontal bound on each obstacle's reach from its centre, to cull by radius.
        reach = np.zeros(len(obs))
        reach[self._cyl] = self._cyl_rh[:, 0]
        reach[self._box] = np.hypot(self._box_h[:, 0], self._box_h[:, 1])
        reach[self._sph] = self._sph_r
        self._centre_xy = np.array([o.position[:2] for o in obs], float).reshape(-1, 2)
        # Vertical extent of the upright prisms (cylinders, boxes); NaN for spheres.
        span = np.full((len(obs), 2), np.nan)
        span[self._cyl] = self._cyl_c[:, 2:3] + np.outer(0.5 * self._cyl_rh[:, 1], [-1.0, 1.0])
        span[self._box] = self._box_c[:, 2:3] + np.outer(self._box_h[:, 2], [-1.0, 1.0])
        self._span = span
        self._reach = reach

    def __len__(self) -> int:
        return len(self.obstacles)

    def candidates(self, p_W: np.ndarray, radius: float) -> np.ndarray:
        """Indices of the obstacles that may come within ``radius`` [m] of ``p_W``
        horizontally (a superset of those whose surface does)."""
        d = np.hypot(*(self._centre_xy - np.asarray(p_W, float)[:2]).T) - self._reach
        return np.flatnonzero(d <= radius)

    def nearest_points(self, p_W: np.ndarray, index: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The nearest surface point (M, 3) [m] of each obstacle in ``index`` (default:
        all) to the point ``p_W`` (3,), and the distance to it (M,) [m], negative inside.

        :param p_W: query point in W [m]; a (P, 3) array gives (P, M, 3) and (P, M).
        """
        p = np.asarray(p_W, dtype=float)
        single = p.ndim == 1
        P = p.reshape(-1, 3)
        idx = np.arange(len(self.obstacles)) if index is None else np.asarray(index, dtype=int)
        q = np.empty((len(P), len(idx), 3))
        dist = np.empty((len(P), len(idx)))
        column = np.full(len(self.obstacles), -1)
        column[idx] = np.arange(len(idx))
        for members, fn in ((self._cyl, self._cylinder), (self._box, self._boxes), (self._sph, self._spheres)):
            cols = column[members]
            rows = np.flatnonzero(cols >= 0)
            if len(rows) == 0:
                continue
            q[:, cols[rows]], dist[:, cols[rows]] = fn(P, rows)
        return (q[0], dist[0]) if single else (q, dist)

    def _cylinder(self, P, rows):
        c, rh = self._cyl_c[rows], self._cyl_rh[rows]
        d = P[:, None, :] - c[None]
        rho = np.hypot(d[..., 0], d[..., 1])
        r, half = rh[:, 0], 0.5 * rh[:, 1]
        safe = np.maximum(rho, 1e-12)
        ux, uy = d[..., 0] / safe, d[..., 1] / safe
        ux = np.where(rho > 1e-12, ux, 1.0)
        uy = np.where(rho > 1e-12, uy, 0.0)
        z = np.clip(d[..., 2], -half, half)
        inside = (rho < r) & (np.abs(d[..., 2]) < half)
        # outside: the radius clamped to the side, the height to the trunk's span
        rq = np.minimum(rho, r)
        q = np.stack([rq * ux, rq * uy, z], axis=-1)
        # inside: the nearer of the side and the caps
        to_side, to_cap = r - rho, half - np.abs(d[..., 2])
        side = np.stack([r * ux, r * uy, d[..., 2]], axis=-1)
        cap = np.stack([d[..., 0], d[..., 1], np.sign(d[..., 2]) * half], axis=-1)
        q_in = np.where((to_side <= to_cap)[..., None], side, cap)
        q = np.where(inside[..., None], q_in, q)
        dist = np.linalg.norm(d - q, axis=-1)
        return q + c[None], np.where(inside, -dist, dist)

    def _boxes(self, P, rows):
        c, h, cs = self._box_c[rows], self._box_h[rows], self._box_cs[rows]
        co, si = cs[:, 0], cs[:, 1]
        d = P[:, None, :] - c[None]
        local = np.stack([co * d[..., 0] + si * d[..., 1], -si * d[..., 0] + co * d[..., 1], d[..., 2]], axis=-1)
        clamped = np.clip(local, -h, h)
        inside = np.all(np.abs(local) < h, axis=-1)
        # inside: pushed out through the nearest face
        gap = h - np.abs(local)
        axis = np.argmin(gap, axis=-1)
        face = local.copy()
        np.put_along_axis(
            face,
            axis[..., None],
            np.take_along_axis(np.sign(local) * h, axis[..., None], axis=-1),
            axis=-1,
        )
        ql = np.where(inside[..., None], face, clamped)
        q = np.stack([co * ql[..., 0] - si * ql[..., 1], si * ql[..., 0] + co * ql[..., 1], ql[..., 2]], axis=-1)
        dist = np.linalg.norm(local - ql, axis=-1)
        return q + c[None], np.where(inside, -dist, dist)

    def _spheres(self, P, rows):
        c, r = self._sph_c[rows], self._sph_r[rows]
        d = P[:, None, :] - c[None]
        n = np.linalg.norm(d, axis=-1)
        u = d / np.maximum(n, 1e-12)[..., None]
        u = np.where((n > 1e-12)[..., None], u, np.array([0.0, 0.0, 1.0]))
        return c[None] + r[None, :, None] * u, n - r[None]

    def upright_span(self, index: np.ndarray | None = None) -> np.ndarray:
        """``(M, 2)`` the bottom and top height [m] of each upright prism (cylinder, box)
        in ``index`` (default: all); NaN rows for spheres."""
        idx = np.arange(len(self.obstacles)) if index is None else np.asarray(index, dtype=int)
        return self._span[idx].copy()

    def footprints(self, z: float, margin: float = 0.0, index: np.ndarray | None = None):
        """Horizontal discs covering each obstacle's cross-section at height ``z`` [m],
        grown by ``margin`` [m] in every direction: ``(centres_xy (M, 2), radii (M,))``,
        the radius NaN where the grown obstacle does not reach ``z``.  Exact for
        cylinders and spheres; a box's disc is the circle around its rectangle.

        :param index: the obstacles (default: all), as in :meth:`nearest_points`.
        """
        idx = np.arange(len(self.obstacles)) if index is None else np.asarray(index, dtype=int)
        radii = np.full(len(self.obstacles), np.nan)
        if len(self._cyl):
            dz = np.abs(z - self._cyl_c[:, 2])
            r = self._cyl_rh[:, 0] + margin
            radii[self._cyl] = np.where(dz <= 0.5 * self._cyl_rh[:, 1] + margin, r, np.nan)
        if len(self._sph):
            r2 = (self._sph_r + margin) ** 2 - (z - self._sph_c[:, 2]) ** 2
            radii[self._sph] = np.where(r2 > 0, np.sqrt(np.maximum(r2, 0.0)), np.nan)
        if len(self._box):
            dz = np.abs(z - self._box_c[:, 2])
            r = np.hypot(self._box_h[:, 0], self._box_h[:, 1]) + margin
            radii[self._box] = np.where(dz <= self._box_h[:, 2] + margin, r, np.nan)
        return self._centre_xy[idx], radii[idx]

    def within(self, p_W: np.ndarray, radius: float | None = None) -> ObstacleSet:
        """The obstacles whose surface lies within ``radius`` [m] of ``p_W`` (``None``:
        all of them), nearest first, with their nearest surface points."""
        idx = self.candidates(p_W, radius) if radius is not None else np.arange(len(self.obstacles))
        q, d = self.nearest_points(p_W, idx)
        keep = np.ones(len(idx), bool) if radius is None else d <= radius
        order = np.argsort(d[keep], kind="stable")
        sel = idx[keep][order]
        index = np.array(sel, dtype=int)
        index.setflags(write=False)
        return ObstacleSet(
            tuple(self.obstacles[i] for i in sel), _frozen(q[keep][order]), _frozen(d[keep][order]), index
        )


_GEOMETRY_CACHE: dict[int, tuple[Scene, ObstacleGeometry]] = {}
_GEOMETRY_CACHE_SIZE = 8


def obstacle_geometry(env) -> ObstacleGeometry:
    """The :class:`ObstacleGeometry` of the episode ``env`` flies (built once per scene).

    Privileged: no onboard policy may call it (module docstring)."""
    scene = _scene(env)
    hit = _GEOMETRY_CACHE.get(id(scene))
    if hit is not None and hit[0] is scene:
        return hit[1]
    geometry = ObstacleGeometry(scene)
    if len(_GEOMETRY_CACHE) >= _GEOMETRY_CACHE_SIZE:
        _GEOMETRY_CACHE.pop(next(iter(_GEOMETRY_CACHE)))
    _GEOMETRY_CACHE[id(scene)] = (scene, geometry)
    return geometry


def _scene(env) -> Scene:
    base = getattr(env, "unwrapped", env)
    scene = getattr(base, "scene", None)
    if not isinstance(scene, Scene):
        raise RuntimeError(f"privileged_state needs a HuntEnv after reset(); got {type(base).__name__} without a scene")
    return scene


@dataclass(frozen=True)
class PrivilegedState:
    """The truth of an episode at one instant (after the last ``reset`` or ``step``).

    Privileged: no onboard policy may read it (module docstring).

    :param t: episode time [s].
    :param p_WB: body position in W [m].
    :param v_WB: body velocity in W [m/s].
    :param q_WB: body attitude, scalar first (``R_WB`` its rotation matrix).
    :param omega_B: body rates of B in W, expressed in B [rad/s].
    :param a_WB: the last control step's mean acceleration in W [m/s^2].
    :param motor_thrust: the four motors' (lagged) thrusts [N].
    :param wind_W: the air's velocity in W [m/s] (zeros in calm air).
    :param start_p_W: take-off position in W [m]; with ``start_yaw`` [rad] the take-off frame.
    :param start_yaw: take-off heading in W [rad].
    :param obstacles: the obstacles within the query radius (all without one), nearest
        first, with their nearest surface points to ``p_WB``.
    :param geometry: the whole scene's :class:`ObstacleGeometry` (nearest surface points
        at any query point: along a planned path, a candidate heading).
    :param bounds: ``(x_min, x_max, y_min, y_max)`` of the scene in W [m]; the ground is z = 0.
    :param ceiling: height above which the vehicle has left the scene [m].
    :param p_WT: target position (its box centre) in W [m]; ``None`` without a target.
    :param v_WT: target velocity in W [m/s]; ``None`` without a target.
    :param yaw_WT: target heading in W [rad] (0 without a target).
    :param target_kind: ``mannequin``, ``car``, ``mannequin_atv`` or ``None``.
    :param target_half_extents: the target's box half extents [m] (``None`` without one).
    :param target_confidence: the detector's noise-free confidence on the target in its
        last frame (0 when not in view or occluded); the task acquires the target at
        ``task.acquire_confidence``.
    :param phase: the task's phase, ``search`` or ``track``.
    """

    t: float
    p_WB: np.ndarray
    v_WB: np.ndarray
    q_WB: np.ndarray
    R_WB: np.ndarray
    omega_B: np.ndarray
    a_WB: np.ndarray
    motor_thrust: np.ndarray
    wind_W: np.ndarray
    start_p_W: np.ndarray
    start_yaw: float
    obstacles: ObstacleSet
    geometry: ObstacleGeometry
    bounds: tuple[float, float, float, float]
    ceiling: float
    p_WT: np.ndarray | None
    v_WT: np.ndarray | None
    yaw_WT: float
    target_kind: str | None
    target_half_extents: tuple[float, float, float] | None
    target_confidence: float
    phase: str


def privileged_state(env, radius: float | None = None) -> PrivilegedState:
    """The episode's truth now (:class:`PrivilegedState`), read from ``env.unwrapped``.

    **Privileged: no onboard policy may call it.**  It draws no random number and
    changes nothing: observations, dynamics and every later draw are those of an episode
    in which it is never called.

    :param env: a ``Hunt*-v0`` environment (any wrapper) after ``reset``.
    :param radius: report the obstacles whose surface lies within this distance [m] of
        the vehicle; ``None``: every obstacle of the scene.
    :raises RuntimeError: before the first ``reset``.
    :raises ValueError: for a ``radius`` that is not a positive number.
    """
    if radius is not None:
        radius = check_positive("radius", radius)
    base = getattr(env, "unwrapped", env)
    scene = _scene(env)
    st = base._state
    p_WB = _frozen(st.p_WB)
    target = scene.target
    if target is not None:
        p_T = _frozen(target.path.position(base.t))
        v_T = _frozen(target.path.velocity(base.t))
        yaw_T = float(target.path.yaw(base.t))
    else:
        p_T = v_T = None
        yaw_T = 0.0
    wind = base.wind
    geometry = obstacle_geometry(env)
    return PrivilegedState(
        t=float(base.t),
        p_WB=p_WB,
        v_WB=_frozen(st.v_WB),
        q_WB=_frozen(st.q_WB),
        R_WB=_frozen(st.R_WB),
        omega_B=_frozen(st.omega_B),
        a_WB=_frozen(base._a_W),
        motor_thrust=_frozen(base.world.motor_thrust),
        wind_W=_frozen(np.zeros(3) if wind is None else wind.current_W),
        start_p_W=_frozen(scene.start),
        start_yaw=float(scene.start_yaw),
        obstacles=geometry.within(p_WB, radius),
        geometry=geometry,
        bounds=tuple(float(b) for b in scene.bounds),
        ceiling=float(scene.ceiling),
        p_WT=p_T,
        v_WT=v_T,
        yaw_WT=yaw_T,
        target_kind=None if target is None else target.kind,
        target_half_extents=None if target is None else tuple(target.half_extents),
        target_confidence=float(base._target_confidence),
        phase=str(base.task.phase),
    )
