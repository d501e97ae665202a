"""The filter's onboard estimate: state and obstacle points from the observation alone.

Only the observation is read: ``q_RB`` (``attitude``), ``v_RB = R(q_RB) v_B`` from the
visual-odometry velocity (between its valid frames carried on by the accelerometer,
``v_RB += (R(q_RB) f_B - g e_z) dt``), ``omega_B`` from the gyro,
``p_RB = 0`` (the filter works in R axes centred on the body), the motor thrusts from the
filter's own commands through the published motor lag (:meth:`OnboardEstimate.applied`;
the look-ahead starts from them), and obstacle points from
each new depth frame (:func:`controllers.hunt.obstacles.depth_to_points_R`), kept as
body offsets between frames and moved by ``-v_RB dt`` as the expert does.  No depth key
(``depth=False``) means no obstacle rows: the filter only clips.

The points: the expert's own TTC selection
(:func:`controllers.hunt.obstacles.select_obstacles_by_ttc`, shared code) for K = 10
points, ranked with ``r_safe = 0`` and ``ttc_max = 2 s``, plus, every step, the 4
nearest points of a local map: every return within 3 m, one per 0.2 m cube, moved with
the body and kept until the body is 3 m from where it saw it (or 30 s passed) or a frame
sees through it (a trunk inside the camera's 0.3 m near range or turned out of view is
still there, however long the brake holds the vehicle beside it, and so is a bush that
slid under the forward camera), and
virtual points 1.5 m left, right and behind for the space the forward camera has not
seen, one 2 m above (a trunk goes on above the part the camera saw), and, for a forward
camera, one 3 m ahead while the heading is out of its view (the vehicle pitched beyond
the vertical field of view):
unseen is occupied, so the speed toward it is what the brake stops in time (each is a
half-space row, :mod:`policies.safety_filter.model`); K = 19 point rows.  The left,
right and behind planes stay put on the ground and come back only as the camera sees
the space (:meth:`OnboardEstimate._advance_unseen`): riding with the body they bounded
the speed into unseen space, not the distance, and a slide at the admitted speed went
on into trees never seen.  For a camera pitched down beyond its field of view (above
the canopy) the ground row stands at the unseen space below the body (1.5 m, anchored
likewise, never further than the returns below), and a return less than 1.5 m below
the body counts as a column up to body height (a crown is seen from above, never from
the side).  With the
paper's ranking alone, points already inside ``r_safe`` rank by a negative TTC (the
barely approaching, tangential ones first), a slow drift toward far points fills all ten
with far points, and on a wall the ten cluster above-ahead while climbing; each of these
let the point straight ahead drop out in tests.
"""

from __future__ import annotations

import math

import numpy as np

from controllers.hunt.model import NX, OMEGA_B, Q_RB, V_RB
from controllers.hunt.obstacles import depth_to_points_R, select_obstacles_by_ttc, squared_norms
from hunt_env import actions
from hunt_env.frames import quat_rotate, quat_to_rotmat
from hunt_env.vehicle import VehicleParams, motor_lag_step
from policies.safety_filter.config import N_UNSEEN, SafetyFilterConfig

__all__ = ["OnboardEstimate"]

#: The least distance an unseen-space plane is kept at [m] (its normal must stay defined).
_UNSEEN_MIN = 0.05


def _heading_axes(q: np.ndarray, R: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(fwd, left)``: the horizontal heading of ``q_RB`` (or of its matrix ``R``) and its
    left, unit vectors in R."""
    R = quat_to_rotmat(q) if R is None else R
    fwd = np.array([R[0, 0], R[1, 0], 0.0])
    nf = math.sqrt(fwd.dot(fwd))  # np.linalg.norm's own sum, without its overhead
    fwd = fwd / nf if nf > 1e-6 else np.array([1.0, 0.0, 0.0])
    return fwd, np.array([-fwd[1], fwd[0], 0.0])


def _first_of_each(keys: np.ndarray) -> np.ndarray:
    """The index of each distinct key's first occurrence, in key order:
    ``np.unique(keys, return_index=True)[1]`` by the same stable sort, without its
    overhead."""
    perm = keys.argsort(kind="stable")
    sorted_keys = keys[perm]
    first = np.empty(len(keys), dtype=bool)
    first[:1] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
    return perm[first]


#: A padded (not real) point: far below, never near the body [m].
_PADDING_POINT = (0.0, 0.0, -1.0e3)
_LEVEL = (1.0, 0.0, 0.0, 0.0)
#: Time constant of the thrust ratio's smoothing [s] (OnboardEstimate.observe_thrust).
THRUST_RATIO_TIME_S = 0.5
#: Readings above this count as true in the observation's validity flags.
_VALID = 0.5


def linear_quantile(values: np.ndarray, q: float) -> float:
    """``np.quantile(values, q)`` (its default ``linear`` method, the same floating-point
    steps) from one partition, cheaper than ``np.quantile`` on a frame's pixels."""
    v = np.asarray(values, dtype=float).ravel()
    index = (v.size - 1) * float(q)
    lo = math.floor(index)
    if not (0.0 <= q <= 1.0) or lo + 1 >= v.size or not np.isfinite(v).all():
        return float(np.quantile(values, q))
    part = np.partition(v, (lo, lo + 1))
    a, b = float(part[lo]), float(part[lo + 1])
    gamma = index - lo
    # numpy's _lerp: from below under a half, from above from a half on.
    return b - (b - a) * (1.0 - gamma) if gamma >= 0.5 else a + (b - a) * gamma


class OnboardEstimate:
    """The filter's state from the observation alone (module docstring).

    :param camera: the depth camera's :class:`hunt_env.camera.CameraParams`.
    :param dt: control period [s].
    :param config: filter settings (K, r_safe, depth stride).
    :param vehicle: published vehicle parameters (the motor lag; default ones if ``None``).
    :param action_type: the environment's action type (how a command becomes thrusts).
    """

    def __init__(
        self,
        camera,
        dt: float,
        config: SafetyFilterConfig,
        vehicle: VehicleParams | None = None,
        action_type: str = "thrusts",
        latencies: dict[str, float] | None = None,
        bounds=None,
    ):
        self.camera = camera
        # The published stream latencies: the estimate is of t - lead (the IMU's and the
        # attitude's); a depth frame and an odometry velocity older than that are brought
        # to it (the depth points moved by the velocity, the odometry carried on by the
        # accelerometer over the difference).
        lat = dict(latencies or {})
        lead = max(float(lat.get("imu", 0.0)), float(lat.get("attitude", 0.0)))
        self.depth_age_s = max(float(lat.get("depth", 0.0)) - lead, 0.0)
        self.odometry_age_s = max(float(lat.get("odometry", 0.0)) - lead, 0.0)
        # The thrust ratio's published range (mass and thrust mismatch): [1, 1] without bounds.
        self.thrust_ratio_range = (1.0, 1.0) if bounds is None else bounds.thrust_ratio_range
        self.dt = float(dt)
        self.config = config
        self.vehicle = vehicle or VehicleParams()
        self.action = actions.action_type(action_type, what="OnboardEstimate: action_type")
        # Thrust and rate commands (not the velocity type's onboard controller): the
        # accelerometer carries the velocity and ground returns leave the seen range.
        self._thrust_command = self.action.name != "velocity"
        # How fast forward flight brings seen space beside and below the body, per m/s
        # (_advance_unseen).
        cam = camera
        self._side_gain = float(np.tan(0.5 * cam.fov_h)) if cam is not None else 0.0
        lower_edge = (cam.pitch + 0.5 * cam.fov_v) if cam is not None else 0.0
        self._below_gain = float(np.tan(lower_edge)) if 0.0 < lower_edge < 0.5 * np.pi else 0.0
        self._padding = np.tile(np.array(_PADDING_POINT), (config.n_rows, 1))
        self.reset()

    def reset(self) -> None:
        self.motor_thrusts = np.full(4, self.vehicle.hover_thrust)
        self.thrust_ratio = 1.0
        self.v_RB = np.zeros(3)
        self.offsets_R = np.zeros((0, 3))  # the point rows' offsets: TTC points, then nearest
        self._ttc_R = np.zeros((0, 3))  # the last frame's TTC points, moved with the body
        self.map_R = np.zeros((0, 3))  # remembered returns (local map, body-centred R axes)
        self.map_age_s = np.zeros(0)
        self.map_moved_R = np.zeros((0, 3))  # the body's displacement since each was seen (R axes)
        self._last_depth = None
        self.seen_range_m: float | None = None  # no depth frame yet
        # How far the unseen space is to the left, right, behind and (a down-looking
        # mount) below [m]: anchored to the ground, not to the body (_advance_unseen).
        D = self.config.unseen_distance
        self.unseen_m = None if D is None else np.array([D, D, D, self.config.unseen_below_distance])
        self.seen_below_m = np.inf  # how far below the nearest return within reach lies [m]

    def update(self, obs: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, float | None]:
        """``(x0 (13,), points_R (K, 3), is_real (K,), altitude [m] or None)``."""
        q = np.asarray(obs["attitude"], dtype=float)
        n = math.sqrt(q.dot(q))
        q = q / n if np.isfinite(n) and n > 1e-6 else np.array(_LEVEL)
        v_B = np.asarray(obs["velocity"], dtype=float)
        valid = np.asarray(obs.get("velocity_valid", [0.0]), dtype=float).reshape(-1)[0]
        accel = obs.get("accel")
        accel_ok = accel is not None and np.all(np.isfinite(accel)) and self._thrust_command
        if valid > _VALID and np.all(np.isfinite(v_B)):
            self.v_RB = quat_rotate(q, v_B)
            if self.odometry_age_s and accel_ok:  # the frame's velocity, carried on to t - lead
                f_R = quat_rotate(q, np.asarray(accel, dtype=float).reshape(3))
                self.v_RB = self.v_RB + (f_R - np.array([0.0, 0.0, self.vehicle.gravity])) * self.odometry_age_s
        elif accel_ok:
            # Between valid odometry frames (and through a dropout: open sky, the ground
            # out of range, fast rotation) the accelerometer carries the velocity on:
            # a_RB = R(q_RB) f_B - g e_z.  Held instead, a vehicle climbing out of the
            # odometry's range at full thrust outruns the velocity the filter believes.
            # Not for the velocity type: its look-ahead flies the onboard velocity
            # controller from x0, and that controller flies on the held odometry velocity
            # (carried on, the model and the controller disagree, and full speed ahead into
            # the forest is no longer held off the trunks).
            f_R = quat_rotate(q, np.asarray(accel, dtype=float).reshape(3))
            self.v_RB = self.v_RB + (f_R - np.array([0.0, 0.0, self.vehicle.gravity])) * self.dt
        gyro = np.asarray(obs.get("gyro", np.zeros(3)), dtype=float)
        x0 = np.zeros(NX)
        x0[V_RB] = self.v_RB
        x0[Q_RB] = q
        x0[OMEGA_B] = np.where(np.isfinite(gyro), gyro, 0.0)
        # Between depth frames the body-relative offsets move opposite to the body.
        self._ttc_R = self._ttc_R - self.v_RB * self.dt
        self.map_R = self.map_R - self.v_RB * self.dt
        self.map_age_s = self.map_age_s + self.dt
        self.map_moved_R = self.map_moved_R + self.v_RB * self.dt
        R = quat_to_rotmat(q)
        self._advance_unseen(q, R)
        alt = obs.get("altitude")
        alt = float(np.asarray(alt, dtype=float).reshape(-1)[0]) if alt is not None else None
        alt = alt if alt is not None and np.isfinite(alt) else None
        depth = obs.get("depth")
        if depth is not None and not (self._last_depth is not None and np.array_equal(depth, self._last_depth)):
            self._last_depth = np.array(depth, copy=True)
            d = np.where(np.isfinite(depth), depth, 0.0)
            pts = depth_to_points_R(d, self.camera, q, np.zeros(3), stride=self.config.depth_stride)
            self.seen_range_m = self._seen_range(d, pts, alt)
            # A frame depth_age_s old is of the body where it was then: the map is brought
            # there for it, and everything moved back by the distance flown since.
            flown = self.v_RB * self.depth_age_s
            if self.depth_age_s:
                self.map_R = self.map_R + flown
            self._select_points(pts, d, q, alt)
            if self.depth_age_s:
                self.map_R = self.map_R - flown
                self._ttc_R = self._ttc_R - flown
        self._fold_forgotten(self._nearest_rows(), q, R, alt)
        points, is_real = self._point_rows(q, R)
        cfg = self.config
        if self.unseen_m is not None and not self.mount_sees_heading() and cfg.ground_clearance is not None:
            # Below a down-looking mount: the ground row at the unseen space below (the
            # treetops there are nearer than the ground), h = d_below - r_safe.
            floor = float(self.unseen_m[3]) - cfg.r_safe + cfg.ground_clearance
            alt = floor if alt is None else min(alt, floor)
        return x0, points, is_real, alt

    def _seen_range(self, depth: np.ndarray, pts_R: np.ndarray, altitude: float | None) -> float:
        """The ``seen_range_quantile`` of the frame's depth [m] over its pixels (stride
        ``depth_stride``), a pixel with no return or a return from the ground counting
        as the camera's far range.

        For thrust and rate commands a ground return (within ``ground_band`` of the
        barometric ground) is the ground row's, not an obstacle the brake must stop short of: counted as an obstacle, a
        vehicle pitched into a fast chase over open ground (the camera full of it) was
        held to the range of the grass ahead and braked on many of the expert's
        HuntPursuit-v0 steps.  The velocity type keeps every return: its onboard
        controller flies on them, and with the ground's left out, full speed ahead into
        the forest is no longer held off the trunks.
        ``pts_R`` are the frame's returns
        in R axes about the body (``depth_to_points_R``, the same stride), in pixel order.
        """
        cfg = self.config
        far = float(getattr(self.camera, "far", np.inf))
        d = np.asarray(depth, dtype=float)[:: cfg.depth_stride, :: cfg.depth_stride]
        valid = np.isfinite(d) & (d > 0.0)
        z = np.where(valid, d, far)
        if (
            self._thrust_command
            and altitude is not None
            and cfg.ground_band is not None
            and len(pts_R) == int(valid.sum())
        ):
            ground = np.zeros_like(valid)
            ground[valid] = pts_R[:, 2] < -(altitude - cfg.ground_band)
            z = np.where(ground, far, z)
        return linear_quantile(z, cfg.seen_range_quantile)

    def speed_limit(self) -> float | None:
        """The speed the brake stops from within the range the camera sees,
        ``sqrt(2 a (range - r_safe))`` with ``a = seen_deceleration``, at least
        ``seen_speed_min`` [m/s]; ``None`` before the first depth frame or when off (then
        ``speed_max`` alone bounds the speed)."""
        cfg = self.config
        if self.seen_range_m is None or cfg.seen_deceleration is None:
            return None
        free = max(self.seen_range_m - cfg.r_safe, 0.0)
        return max(float(np.sqrt(2.0 * cfg.seen_deceleration * free)), cfg.seen_speed_min)

    def observe_thrust(self, accel, motors: np.ndarray, x0: np.ndarray) -> float:
        """Update :attr:`thrust_ratio` from the accelerometer's specific force ``accel``
        (body axes) and the motor thrusts [N] ``motors`` at the estimate's time; returns it.

        The thrust ratio ``k`` is the motors' thrust per commanded newton over the
        published vehicle's, per unit mass (a heavier vehicle or weaker motors: ``k < 1``):
        the specific force along body z is ``k sum(f) / m - d_z v_z / m``, so each step
        with some thrust (a quarter of the weight at least) gives a reading, smoothed over
        :data:`THRUST_RATIO_TIME_S` and clipped to the published range
        (:attr:`thrust_ratio_range`, from the mass and thrust bounds).  Without bounds the
        range is ``[1, 1]`` and ``k`` stays exactly 1.  For the ``velocity`` type the
        motors are the onboard controller's law replayed on the estimate
        (:meth:`applied`)."""
        lo, hi = self.thrust_ratio_range
        if not hi > lo or accel is None:
            return self.thrust_ratio
        a = np.asarray(accel, dtype=float).reshape(3)
        veh = self.vehicle
        total = float(np.sum(motors))
        if not (np.all(np.isfinite(a)) and total > 0.25 * veh.weight):
            return self.thrust_ratio
        v_Bz = float(quat_to_rotmat(np.asarray(x0[Q_RB], dtype=float))[:, 2] @ np.asarray(x0[V_RB], dtype=float))
        reading = (a[2] + veh.body_drag[2] * v_Bz / veh.mass) * veh.mass / total
        alpha = min(self.dt / THRUST_RATIO_TIME_S, 1.0)
        self.thrust_ratio = float(np.clip(self.thrust_ratio + alpha * (reading - self.thrust_ratio), lo, hi))
        return self.thrust_ratio

    def applied(self, action: np.ndarray, x0: np.ndarray) -> np.ndarray:
        """Advance the motor thrusts [N] one period under the applied normalised
        ``action`` from the estimate ``x0`` (the rate loop of ``ctbr`` on its gyro rate);
        returns the thrusts the action commands [N]."""
        onboard = None
        if self.action.name == "velocity":  # the velocity controller reads attitude and body velocity
            q = np.asarray(x0[Q_RB], dtype=float)
            onboard = {"attitude": q, "velocity": quat_to_rotmat(q).T @ np.asarray(x0[V_RB], dtype=float)}
        f_cmd, rate_loop = self.action.motor_commands(self.vehicle, np.asarray(action, dtype=float), onboard)
        if f_cmd is None:
            f_cmd = rate_loop(np.asarray(x0[OMEGA_B], dtype=float))
        self.motor_thrusts = motor_lag_step(self.motor_thrusts, f_cmd, self.dt, self.vehicle.motor_time_constant)
        return f_cmd

    def _select_points(self, pts: np.ndarray, depth: np.ndarray, q: np.ndarray, altitude: float | None) -> None:
        """A new depth frame (its returns ``pts`` in R axes about the body [m], the
        image ``depth`` it came from, the attitude ``q``, the barometric ``altitude``):
        its TTC points, and the local map of remembered returns (:meth:`_remember`).

        Under a forward camera, returns within ``ground_band`` of the barometric ground
        are the ground row's and take no point row: flying fast and low, the ground
        ahead-below has a shorter time to contact than a trunk a few metres ahead, and
        the ten TTC points and the four nearest would all go to the ground while the
        trunk took its first row inside its braking distance."""
        cfg = self.config
        if altitude is not None and cfg.ground_band is not None and self.mount_sees_heading() and len(pts):
            pts = pts[pts[:, 2] >= -(altitude - cfg.ground_band)]
        if not self.mount_sees_heading() and len(pts):
            # The lower edge saw free space below only down to the returns there: the
            # plane below comes back no further than the nearest return within reach.
            reach = cfg.unseen_below_distance + cfg.r_safe
            off = np.hypot(pts[:, 0], pts[:, 1])
            near = (off < reach) & (pts[:, 2] < 0.0)
            # The surface under the body, which the frame does not reach, may rise toward
            # it from a return at below_slope per metre of horizontal offset (a crown
            # seen on its flank has its top higher, nearer the body).
            depth_below = -pts[near, 2] - cfg.below_slope * off[near]
            self.seen_below_m = float(max(np.min(depth_below), 0.0)) if near.any() else np.inf
            # A down-looking mount sees a crown from above, never its side at body height:
            # a point less than canopy_layer below the body stands for a column up to it
            # (on a copy: the caller's cloud also gave the seen range).
            lift = (pts[:, 2] < 0.0) & (pts[:, 2] > -cfg.canopy_layer)
            pts = pts.copy()
            pts[lift, 2] = 0.0
        elif not self.mount_sees_heading():
            self.seen_below_m = np.inf
        # Ranked by pure time to contact (r_safe = 0 in the ranking: with r_safe in it,
        # points already inside the radius get TTC <= 0 and the barely approaching,
        # tangential ones rank first) within ttc_max; beyond it by distance, so that a
        # slow drift toward far points never pushes the nearest ones out of the K.
        # The point ahead (the first a ball of r_safe flying on along v would touch) and the
        # spread (r_safe / 2 apart) are the expert's; given here, r_safe = 0 turns them off.
        sel = select_obstacles_by_ttc(
            pts,
            np.zeros(3),
            self.v_RB,
            K=cfg.n_obstacles,
            r_safe=0.0,
            ttc_max=cfg.ttc_max,
            tube_radius=cfg.r_safe,
            min_spacing=0.5 * cfg.r_safe,
        )
        self._ttc_R = sel.points_R[sel.is_real]
        if cfg.n_nearest:
            self._remember(pts, depth, q)

    def _remember(self, pts: np.ndarray, depth: np.ndarray, q: np.ndarray) -> None:
        """The local map the nearest rows come from: every return within
        ``memory_radius``, one per ``map_voxel`` cube (the newest), moved with the body and
        kept until the body is ``memory_travel`` from where it was when the return was
        seen (or ``memory_s`` passed).  A
        remembered point that this frame sees through (a return beyond it at its pixel:
        a moving target has gone, or the return was noise) is dropped; one the camera
        cannot see (out of view, inside the near range, or hidden) is kept: a trunk
        beside the body, a bush that slid under it.  Before, only the 4 nearest points of
        each frame were kept, and a bush seen beyond a nearer trunk was forgotten before
        the vehicle sank onto it."""
        cfg = self.config
        # A down-looking mount's crown points are lifted to body height (_select_points):
        # not where their returns were, so the frame would see through them.
        carve = self.mount_sees_heading()
        keep = ~self._seen_through(self.map_R, depth, q) if carve else np.ones(len(self.map_R), dtype=bool)
        near = squared_norms(pts) < cfg.memory_radius**2
        new = pts[near]
        P = np.concatenate([new, self.map_R[keep]])
        age = np.concatenate([np.zeros(len(new)), self.map_age_s[keep]])
        moved = np.concatenate([np.zeros((len(new), 3)), self.map_moved_R[keep]])
        if len(P):
            # One key per cube: 21 bits per axis (np.unique on rows is much slower).
            k = np.floor(P / cfg.map_voxel).astype(np.int64) + (1 << 20)
            first = _first_of_each((k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2])
            P, age, moved = P[first], age[first], moved[first]
        self.map_R, self.map_age_s, self.map_moved_R = P, age, moved

    def _seen_through(self, P: np.ndarray, depth: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Which points ``P`` (R axes about the body) the frame ``depth`` sees through:
        in view beyond the near range, with a return more than ``carve_margin`` beyond."""
        if not len(P):
            return np.zeros(0, dtype=bool)
        cam = self.camera
        H, W = depth.shape
        cam = cam if (cam.width, cam.height) == (W, H) else cam.scaled(W, H)
        p_C = ((P @ quat_to_rotmat(q)) - np.asarray(cam.p_BC, dtype=float)) @ cam.R_BC
        z = p_C[:, 2]
        ahead = z > cam.near
        out = np.zeros(len(P), dtype=bool)
        if not ahead.any():
            return out
        uv = np.floor(cam.project(p_C[ahead])).astype(np.int64)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        idx = np.flatnonzero(ahead)[inside]
        d = depth[uv[inside, 1], uv[inside, 0]]
        out[idx] = (d > 0.0) & (d > z[idx] + self.config.carve_margin)
        return out

    def _nearest_rows(self) -> np.ndarray:
        """The point rows' offsets this step: the last frame's TTC points, then the
        ``n_nearest`` nearest remembered returns at least ``nearest_spacing`` apart (the
        map moves every step, so a point beside or below the body becomes a row as the
        body nears it).  Returns the remembered points forgotten this step (M, 3)."""
        cfg = self.config
        dist = squared_norms(self.map_R)
        alive = (self.map_age_s < cfg.memory_s) & (squared_norms(self.map_moved_R) < cfg.memory_travel**2)
        alive &= dist < cfg.memory_radius**2
        forgotten = self.map_R[~alive]
        if len(forgotten):
            self.map_R, self.map_age_s, self.map_moved_R, dist = (
                self.map_R[alive],
                self.map_age_s[alive],
                self.map_moved_R[alive],
                dist[alive],
            )
        self.offsets_R = np.concatenate([self._ttc_R, self._spaced_nearest(dist)])
        return forgotten

    def column_above(self) -> float | None:
        """How far above an obstacle point its row's column reaches [m] (``None``: the
        point alone).  Under a forward camera ``column_above`` (a trunk goes on above the
        part the camera saw); under a down-looking one 0 (a crown seen from above is a
        column from the ground up to its returns, which are lifted to body height when
        seen: sinking below them beside the crown is flying into its side)."""
        above = self.config.column_above
        return above if above is None or self.mount_sees_heading() else 0.0

    def _fold_forgotten(self, points_R: np.ndarray, q: np.ndarray, R: np.ndarray, altitude: float | None) -> None:
        """A remembered return the map forgets (``memory_travel`` from where it was seen,
        by age, or gone out of ``memory_radius`` while its column still reaches the body,
        the vertical extent :func:`policies.safety_filter.model.column_point` gives its
        row) becomes unseen space:
        the plane left, right or behind (the one along the point's larger horizontal
        offset from the heading) comes in to it, and grows back only as the camera sees
        the space (:meth:`_advance_unseen`).  Forgotten outright, a sphere the student
        dithered beside for 3 m of flight was out of every row, and the next slide hit it.
        Points ahead of the body are the camera's and are left out, and so are points
        whose column passes more than ``r_safe`` above or below the body."""
        if not len(points_R) or self.unseen_m is None:
            return
        cfg = self.config
        z = points_R[:, 2]
        above = self.column_above()
        if above is None:
            top, bottom = z, z
        else:
            grounded = np.ones(len(z), dtype=bool) if altitude is None else z + altitude >= cfg.column_base
            top = z + np.where(grounded, above, 0.0)
            bottom = np.full(len(z), -np.inf if altitude is None else -altitude)
        reaches = (top > -cfg.r_safe) & (bottom < cfg.r_safe)
        fwd, left = _heading_axes(q, R)
        f, lat = points_R[reaches] @ fwd, points_R[reaches] @ left
        behind = -f >= np.abs(lat)
        side = ~behind & (f < np.abs(lat))
        nearest = [
            lat[side & (lat > 0.0)],  # left
            -lat[side & (lat <= 0.0)],  # right
            -f[behind],
        ]
        for i, d in enumerate(nearest):
            if len(d):
                self.unseen_m[i] = max(min(float(self.unseen_m[i]), float(np.min(d))), _UNSEEN_MIN)

    def _spaced_nearest(self, dist: np.ndarray) -> np.ndarray:
        """The ``n_nearest`` rows (3,) of the map: nearest first, each at least
        ``nearest_spacing`` from the rows already picked (greedy, like non-maximum
        suppression), and where fewer clusters than rows are in reach, the nearest of the
        rest (``dist``: the squared distances to the body)."""
        cfg = self.config
        k = min(cfg.n_nearest, len(dist))
        if cfg.nearest_spacing <= 0.0 or k <= 1:
            return self.map_R[np.argpartition(dist, k - 1)[:k]] if 0 < k < len(dist) else self.map_R[:k]
        candidates = self.map_R[np.argsort(dist)]
        free = np.ones(len(candidates), dtype=bool)  # not within the spacing of a pick
        picked = np.zeros(len(candidates), dtype=bool)
        spacing2 = cfg.nearest_spacing**2
        n_picked = 0
        while n_picked < k:
            i = int(np.argmax(free))  # the nearest free candidate
            if not free[i]:
                break
            picked[i] = True
            n_picked += 1
            d = candidates - candidates[i]
            free &= squared_norms(d) >= spacing2
        rest = np.flatnonzero(~picked)[: k - n_picked]
        return np.concatenate([candidates[picked], candidates[rest]])

    def _point_rows(self, q: np.ndarray, R: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(points_R (K, 3), is_real (K,))``: the offsets, padding, then the unseen-space
        points left, right, behind and ahead of the current heading at body height (ahead
        only while the heading is out of view), and above."""
        cfg = self.config
        K = cfg.n_rows
        points = self._padding.copy()
        is_real = np.zeros(K, dtype=bool)
        m = min(K - cfg.n_unseen, len(self.offsets_R))
        points[:m] = self.offsets_R[:m]
        is_real[:m] = True
        if cfg.n_unseen:
            R = quat_to_rotmat(q) if R is None else R
            fwd, left = _heading_axes(q, R)
            d_left, d_right, d_behind, _ = self.unseen_m
            up = np.array([0.0, 0.0, cfg.unseen_above_distance])
            if self.mount_sees_heading():
                # A forward mount: ahead while the heading is out of view (the fourth slot).
                fourth = cfg.unseen_ahead_distance * fwd
                fourth_real = not self.heading_in_view(R, fwd)
            else:
                # A down-looking mount never sees ahead at body height (its tasks take that
                # as open above the canopy; a crown reaching up to it is a column of its seen
                # points, _select_points); below it is the ground row's (update).
                fourth, fourth_real = cfg.unseen_ahead_distance * fwd, False
            points[K - N_UNSEEN :] = [d_left * left, -d_right * left, -d_behind * fwd, fourth, up]
            is_real[K - N_UNSEEN :] = [True, True, True, fourth_real, True]
        return points, is_real

    def _advance_unseen(self, q: np.ndarray, R: np.ndarray | None = None) -> None:
        """Move the unseen-space planes with the ground, not with the body.

        A plane that rides along with the body bounds the speed toward unseen space, not
        the distance flown into it: sliding sideways at the admitted speed (a roll-rate
        proposal the filter keeps turning into a slide) or sinking at it (zero thrust
        above the canopy) goes on for ever into space the camera never looked at.  So
        each plane's distance shrinks by the speed toward it, ``D' = -v . n``, and grows
        back only as the camera sees the space: the side planes by ``tan(fov_h / 2)``
        times the forward speed (flying forward brings seen space alongside), the one
        behind by the forward speed (the body has flown through it), the one below a
        down-looking mount by ``tan(pitch + fov_v / 2)`` times the forward speed (the
        frame's lower edge saw that deep below the point now under the body), but no
        further than the nearest return within reach below; each at
        most its configured distance and at least ``_UNSEEN_MIN`` (then its row asks
        for recovery, and the brake holds the vehicle)."""
        if self.unseen_m is None or not self.config.unseen_anchored:
            return
        fwd, left = _heading_axes(q, R)
        v = self.v_RB
        v_f, v_l = float(v @ fwd), float(v @ left)
        ahead = max(v_f, 0.0)
        side = ahead * self._side_gain
        below = ahead * self._below_gain
        cfg = self.config
        rate = np.array([side - v_l, side + v_l, v_f, below + float(v[2])])
        cap = np.array([cfg.unseen_distance] * 3 + [min(cfg.unseen_below_distance, self.seen_below_m)])
        # np.clip's operations (the cap wins where it lies below the least distance), without its overhead.
        self.unseen_m = np.minimum(np.maximum(self.unseen_m + rate * self.dt, _UNSEEN_MIN), cap)

    def mount_sees_heading(self) -> bool:
        """Whether the camera sees the heading in level flight: a forward mount does, one
        pitched down beyond its vertical field of view (above the canopy) never does, and
        its tasks take the space ahead at body height as open (no point ahead)."""
        return abs(self.camera.pitch) < 0.5 * self.camera.fov_v - self.config.view_margin

    def heading_in_view(self, R_RB: np.ndarray, fwd_R: np.ndarray) -> bool:
        """Whether the horizontal heading ``fwd_R`` lies inside the depth camera's field of
        view (``view_margin`` inside its edges) at the attitude ``R_RB``."""
        d = R_RB.T @ fwd_R  # the heading in body axes
        p = self.camera.pitch  # the optical axis is body x pitched down by p
        along = d[0] * np.cos(p) - d[2] * np.sin(p)
        up = d[0] * np.sin(p) + d[2] * np.cos(p)
        if along <= 0.0:
            return False
        m = self.config.view_margin
        return bool(
            abs(np.arctan2(up, along)) < 0.5 * self.camera.fov_v - m
            and abs(np.arctan2(d[1], along)) < 0.5 * self.camera.fov_h - m
        )
