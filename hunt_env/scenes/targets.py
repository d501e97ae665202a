"""Target placement and the ATV path generator (pure, seeded; no PyBullet).

* :func:`place_ahead` samples a spot ahead of the start (distance and bearing from +x)
  that satisfies a caller's free-space test; the forest's mannequin and the urban car
  use it.
* :class:`StreetGrid` is the street network of a city (straight streets along x and y).
* :func:`make_atv_path` drives HuntPursuit-v0's mannequin on an ATV along that network:
  a random route (straight on, left, right at each crossing), corners rounded with arcs,
  a smooth lateral wander inside the lane (the paper's "irregular gravel paths"), a random
  speed profile between 2 and 10 m/s limited by lateral and longitudinal acceleration,
  sampled at 20 Hz for 120 s.

Targets stand on the ground: their centre is at ``z = half height`` of their box
(:data:`hunt_env.scenes.base.TARGET_KINDS`). Targets are not obstacles and have no size
quantisation: the world builds one body per target kind.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter1d

from hunt_env.scenes.base import TARGET_KINDS, Target, TargetPath
from hunt_env.validation import check_in_range, check_pair

__all__ = [
    "sample_ahead",
    "place_ahead",
    "stationary_target",
    "StreetGrid",
    "AtvPathConfig",
    "make_atv_path",
]


def sample_ahead(rng: np.random.Generator, distance_range, max_bearing: float) -> np.ndarray:
    """A point ``p_xy`` [m] at a uniform distance and bearing off +x from the origin."""
    d = rng.uniform(*distance_range)
    b = rng.uniform(-max_bearing, max_bearing)
    return np.array([d * math.cos(b), d * math.sin(b)])


def place_ahead(
    rng: np.random.Generator,
    distance_range,
    max_bearing: float,
    is_free: Callable[[np.ndarray, float], bool],
    yaw_of: Callable[[np.random.Generator, np.ndarray], float] | None = None,
    max_tries: int = 2000,
) -> tuple[np.ndarray, float, bool]:
    """Rejection-sample a target spot ahead of the origin.

    :param distance_range: ``(d_min, d_max)`` from the origin [m].
    :param max_bearing: largest angle off +x [rad].
    :param is_free: ``is_free(p_xy, yaw)`` accepts a spot.
    :param yaw_of: heading for a spot, ``yaw_of(rng, p_xy)`` [rad]; uniform by default.
    :return: ``(p_xy, yaw, found)``; when no try is accepted, the last sample and ``False``
        (the caller clears space there).
    """
    for _ in range(max_tries):
        p_xy = sample_ahead(rng, distance_range, max_bearing)
        yaw = rng.uniform(-math.pi, math.pi) if yaw_of is None else yaw_of(rng, p_xy)
        if is_free(p_xy, yaw):
            return p_xy, float(yaw), True
    return p_xy, float(yaw), False


def stationary_target(kind: str, p_xy, yaw: float) -> Target:
    """A target of ``kind`` standing on the ground at ``p_xy`` [m], heading ``yaw`` [rad]."""
    half_z = TARGET_KINDS[kind][2]
    return Target(kind, TargetPath.stationary((float(p_xy[0]), float(p_xy[1]), half_z), float(yaw)))


@dataclass(frozen=True)
class StreetGrid:
    """A rectangular street network in W [m].

    North-south streets are centred on ``x = street_x[i]`` with width ``width_x[i]``;
    east-west streets on ``y = street_y[j]`` with width ``width_y[j]``. Every street runs
    the full extent of the grid, from the outer edge of the first crossing street to the
    outer edge of the last one. Crossing ``(i, j)`` is at ``(street_x[i], street_y[j])``.
    """

    street_x: tuple[float, ...]
    width_x: tuple[float, ...]
    street_y: tuple[float, ...]
    width_y: tuple[float, ...]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the paved area [m]."""
        return (
            self.street_x[0] - self.width_x[0] / 2,
            self.street_x[-1] + self.width_x[-1] / 2,
            self.street_y[0] - self.width_y[0] / 2,
            self.street_y[-1] + self.width_y[-1] / 2,
        )

    def rects(self) -> np.ndarray:
        """Street rectangles ``(M, 4)`` as ``(x_min, x_max, y_min, y_max)`` rows [m]."""
        x0, x1, y0, y1 = self.extent
        ns = [(x - w / 2, x + w / 2, y0, y1) for x, w in zip(self.street_x, self.width_x)]
        ew = [(x0, x1, y - w / 2, y + w / 2) for y, w in zip(self.street_y, self.width_y)]
        return np.array(ns + ew, dtype=float)

    def street_at(self, p_xy, margin: float = 0.0) -> tuple[str, int] | None:
        """The street holding ``p_xy`` at least ``margin`` inside its edges.

        :return: ``("x", i)`` for the north-south street i, ``("y", j)`` for the east-west
            street j (the nearer centre line wins at a crossing), or ``None``.
        """
        x, y = float(p_xy[0]), float(p_xy[1])
        x0, x1, y0, y1 = self.extent
        if not (x0 + margin <= x <= x1 - margin and y0 + margin <= y <= y1 - margin):
            return None
        best, best_d = None, math.inf
        for axis, centres, widths, coord in (
            ("x", self.street_x, self.width_x, x),
            ("y", self.street_y, self.width_y, y),
        ):
            for k, (c, w) in enumerate(zip(centres, widths)):
                d = abs(coord - c)
                if d <= w / 2 - margin and d < best_d:
                    best, best_d = (axis, k), d
        return best


@dataclass(frozen=True)
class AtvPathConfig:
    """The ATV's drive along the street grid (HuntPursuit-v0).

    Speeds in m/s, accelerations in m/s^2, lengths in metres, times in seconds.
    """

    #: Length of the sampled path [s].
    duration: float = 120.0
    #: Time the ATV stays parked at its start before it pulls away from rest [s]: long
    #: enough for the vehicle to climb to its loiter altitude and see it (an ATV driving
    #: off at 10 m/s from t = 0 along the flight street is never seen by a 5 m/s search).
    start_delay: float = 5.0
    #: Sample rate of the path [Hz].
    rate: float = 20.0
    #: The random speed profile's range [m/s]; the top is a hard limit.
    speed_range: tuple[float, float] = (2.0, 10.0)
    #: Bound on the magnitude of the total (longitudinal + lateral) acceleration [m/s^2].
    max_accel: float = 3.0
    #: Distance between the random speed profile's knots [m].
    speed_knot_spacing: tuple[float, float] = (30.0, 90.0)
    #: Corner radius at a turn [m], before the lateral wander.
    turn_radius_range: tuple[float, float] = (6.0, 10.0)
    #: Probability of going straight on at a crossing (left and right share the rest).
    straight_probability: float = 0.5
    #: Largest lateral wander off the street's centre line [m].
    max_offset: float = 1.2
    #: Wavelengths of the lateral wander's three sinusoids [m].
    wander_wavelength_range: tuple[float, float] = (40.0, 120.0)

    def __post_init__(self):
        check_in_range("duration", self.duration, 1.0, 1200.0)
        check_in_range("start_delay", self.start_delay, 0.0, 0.5 * self.duration)
        check_in_range("rate", self.rate, 5.0, 200.0)
        check_pair("speed_range", self.speed_range, 0.5, 20.0)
        check_in_range("max_accel", self.max_accel, 0.5, 10.0)
        check_pair("speed_knot_spacing", self.speed_knot_spacing, 5.0, 500.0)
        check_pair("turn_radius_range", self.turn_radius_range, 3.0, 20.0)
        check_in_range("straight_probability", self.straight_probability, 0.0, 1.0)
        check_in_range("max_offset", self.max_offset, 0.0, 3.0)
        if self.max_offset >= self.turn_radius_range[0] - 1.0:
            raise ValueError(
                f"max_offset must be below turn_radius_range[0] - 1 = {self.turn_radius_range[0] - 1.0} m, "
                f"got {self.max_offset!r}"
            )
        check_pair("wander_wavelength_range", self.wander_wavelength_range, 10.0, 1000.0)


#: Dense arc-length step of the path geometry [m]; small enough that linear interpolation
#: adds < 0.05 m/s^2 to the 20 Hz finite-difference acceleration.
_DS = 0.025
#: Share of ``max_accel`` granted to each of the longitudinal and lateral components.
_ACCEL_SHARE = 0.9 / math.sqrt(2.0)


def _route(rng, grid: StreetGrid, start_xy, min_length: float, straight_p: float) -> np.ndarray:
    """Corner points of a random no-U-turn route along the grid, heading +x first."""
    xs, ys = np.asarray(grid.street_x), np.asarray(grid.street_y)
    if len(xs) < 2 or len(ys) < 2:
        raise ValueError("the ATV needs a street grid with at least 2 streets each way")
    j = int(np.argmin(np.abs(ys - start_xy[1])))
    if abs(ys[j] - start_xy[1]) > grid.width_y[j] / 2:
        raise ValueError(f"ATV start {tuple(start_xy)} is not on an east-west street")
    # first crossing far enough ahead for a full corner arc
    ahead = np.nonzero(xs >= start_xy[0] + 15.0)[0]
    if len(ahead) == 0:
        raise ValueError(f"ATV start {tuple(start_xy)} has no crossing 15 m ahead on its street")
    node = (int(ahead[0]), j)
    heading = (1, 0)
    points = [(float(start_xy[0]), float(ys[j])), (float(xs[node[0]]), float(ys[j]))]
    length = points[1][0] - points[0][0]
    while length < min_length:
        di, dj = heading
        moves = [(straight_p, (di, dj)), ((1 - straight_p) / 2, (-dj, di)), ((1 - straight_p) / 2, (dj, -di))]
        options = [
            (w, d) for w, d in moves if 0 <= node[0] + d[0] < len(xs) and 0 <= node[1] + d[1] < len(ys) and w > 0
        ]
        if not options:  # straight-only preference at the grid edge: take any turn
            options = [
                (1.0, d) for _, d in moves[1:] if 0 <= node[0] + d[0] < len(xs) and 0 <= node[1] + d[1] < len(ys)
            ]
        w = np.array([o[0] for o in options])
        heading = options[int(rng.choice(len(options), p=w / w.sum()))][1]
        node = (node[0] + heading[0], node[1] + heading[1])
        p = (float(xs[node[0]]), float(ys[node[1]]))
        length += math.hypot(p[0] - points[-1][0], p[1] - points[-1][1])
        points.append(p)
    return np.array(points)


def _rounded_polyline(rng, corners: np.ndarray, radius_range) -> np.ndarray:
    """Dense points (spacing ~_DS) along ``corners`` with 90-degree turns rounded by arcs."""
    seg = np.diff(corners, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    u = seg / seg_len[:, None]
    out = []
    cursor = corners[0]

    def line(a, b):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / _DS)))
        return a + (b - a) * (np.arange(n)[:, None] / n)

    for k in range(1, len(corners) - 1):
        u_in, u_out = u[k - 1], u[k]
        cross = u_in[0] * u_out[1] - u_in[1] * u_out[0]
        if abs(cross) < 1e-9:
            continue  # straight on
        radius = min(rng.uniform(*radius_range), 0.45 * seg_len[k - 1], 0.45 * seg_len[k])
        a = corners[k] - radius * u_in  # tangent points of a 90-degree fillet
        side = np.array([-u_in[1], u_in[0]]) * math.copysign(1.0, cross)
        centre = a + radius * side
        out.append(line(cursor, a))
        phi0 = math.atan2(*(a - centre)[::-1])
        n = max(2, int(math.ceil(radius * math.pi / 2 / _DS)))
        phi = phi0 + math.copysign(math.pi / 2, cross) * np.arange(n) / n
        out.append(centre + radius * np.stack([np.cos(phi), np.sin(phi)], axis=1))
        cursor = corners[k] + radius * u_out
    out.append(line(cursor, corners[-1]))
    out.append(corners[-1][None, :])
    return np.concatenate(out)


def _arc_length(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def make_atv_path(
    rng: np.random.Generator, grid: StreetGrid, start_xy, config: AtvPathConfig = AtvPathConfig()
) -> TargetPath:
    """The mannequin-on-ATV's path along ``grid``, starting at ``start_xy`` heading +x.

    :param grid: the street network; the path never leaves its streets.
    :param start_xy: start [m], on an east-west street with a crossing >= 15 m ahead.
    :return: a :class:`TargetPath` sampled at ``config.rate`` for ``config.duration`` s;
        ``z`` is the ATV box's half height, ``yaws`` the direction of travel.
    :raises ValueError: if the start is not on an east-west street of ``grid``.
    """
    c = config
    v_max = c.speed_range[1]
    corners = _route(rng, grid, start_xy, 1.1 * v_max * c.duration + 50.0, c.straight_probability)
    centre_line = _rounded_polyline(rng, corners, c.turn_radius_range)
    s0 = _arc_length(centre_line)

    # lateral wander: three sinusoids whose amplitudes sum to max_offset
    amp = rng.uniform(0.3, 1.0, 3)
    amp *= c.max_offset / amp.sum()
    lam = rng.uniform(*c.wander_wavelength_range, 3)
    phase = rng.uniform(0.0, 2 * math.pi, 3)
    offset = (amp[None, :] * np.sin(2 * math.pi * s0[:, None] / lam[None, :] + phase[None, :])).sum(axis=1)
    tangent = np.gradient(centre_line, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    path = centre_line + offset[:, None] * normal

    s = _arc_length(path)
    ds = np.diff(s)
    step = np.diff(path, axis=0)
    heading_seg = np.unwrap(np.arctan2(step[:, 1], step[:, 0]))
    kappa = np.zeros(len(path))
    kappa[1:-1] = np.diff(heading_seg) / (0.5 * (ds[:-1] + ds[1:]))
    # conservative: the largest curvature within +-1 m of each point
    kappa = maximum_filter1d(np.abs(kappa), size=int(2.0 / _DS) | 1)

    # random speed profile: cosine-blended knots
    knots_s = [0.0]
    while knots_s[-1] < s[-1]:
        knots_s.append(knots_s[-1] + rng.uniform(*c.speed_knot_spacing))
    knots_s = np.array(knots_s)
    # alternate slow and fast stretches so that every path spans the speed range
    lo, hi = c.speed_range
    mid = 0.5 * (lo + hi)
    slow = rng.uniform(lo, mid, len(knots_s))
    fast = rng.uniform(mid, hi, len(knots_s))
    knots_v = np.where((np.arange(len(knots_s)) + rng.integers(2)) % 2 == 0, slow, fast)
    k = np.clip(np.searchsorted(knots_s, s, side="right") - 1, 0, len(knots_s) - 2)
    tau = (s - knots_s[k]) / (knots_s[k + 1] - knots_s[k])
    blend = 0.5 * (1.0 - np.cos(math.pi * tau))
    v = knots_v[k] + (knots_v[k + 1] - knots_v[k]) * blend

    a_share = _ACCEL_SHARE * c.max_accel
    v = np.minimum(v, np.sqrt(a_share / np.maximum(kappa, 1e-9)))
    v = np.minimum(v, v_max)
    # longitudinal limit |v dv/ds| <= a: forward (acceleration) then backward (braking),
    # from rest at the start
    v2 = v**2
    v2[0] = 0.0
    v2 = np.minimum.accumulate(v2 - 2 * a_share * s) + 2 * a_share * s
    v2 = np.minimum.accumulate((v2 + 2 * a_share * s)[::-1])[::-1] - 2 * a_share * s
    v = np.sqrt(np.maximum(v2, 0.0))
    v[1:] = np.maximum(v[1:], 1e-3)  # only the start is at rest (keeps ds / v finite)

    t = np.concatenate([[0.0], np.cumsum(ds / (0.5 * (v[:-1] + v[1:])))])
    times = np.arange(int(round(c.duration * c.rate)) + 1) / c.rate
    tau = times - c.start_delay
    s_k = np.interp(tau, t, s)  # parked at s = 0 until start_delay
    # The first dense step leaves rest at constant acceleration (the piecewise-linear s(t)
    # would hold its mean speed there and jump at its end).
    first = (tau > 0.0) & (tau < t[1])
    s_k[first] = np.minimum(0.5 * (v[1] ** 2 / (2.0 * s[1])) * tau[first] ** 2, s[1])
    xy = np.stack([np.interp(s_k, s, path[:, 0]), np.interp(s_k, s, path[:, 1])], axis=1)
    heading_pt = np.concatenate([heading_seg[:1], 0.5 * (heading_seg[:-1] + heading_seg[1:]), heading_seg[-1:]])
    yaw = np.interp(s_k, s, heading_pt)
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    z = np.full(len(times), TARGET_KINDS["mannequin_atv"][2])
    return TargetPath(times, np.column_stack([xy, z]), yaw)
