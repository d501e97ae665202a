"""Depth to R-frame points and the time-to-collision obstacle selection."""

import numpy as np
import pytest

from controllers.hunt.obstacles import SENTINEL_OFFSET_R, depth_to_points_R, select_obstacles_by_ttc
from hunt_env.camera import MOUNTS, CameraParams
from hunt_env.frames import quat_from_euler, quat_from_yaw, quat_to_rotmat

CAM = CameraParams()
ORIGIN = np.zeros(3)


def test_depth_to_points_R_by_hand():
    depth = np.zeros((48, 64))
    depth[24, 32] = 5.0  # pixel centre (32.5, 24.5): ray [0.5/fx, 0.5/fy, 1]
    p_RB = np.array([1.0, 2.0, 3.0])
    pts = depth_to_points_R(depth, CAM, quat_from_yaw(np.pi / 2), p_RB)
    # C -> B: z_C = x_B, x_C = -y_B, y_C = -z_B, plus the 0.08 m lever arm; yaw 90 deg: x_B -> y_R.
    x_B = [5.0 + 0.08, -2.5 / CAM.fx, -2.5 / CAM.fy]
    assert pts.shape == (1, 3)
    assert np.allclose(pts[0], p_RB + [-x_B[1], x_B[0], x_B[2]])


def test_depth_to_points_R_chain_stride_and_dropouts():
    rng = np.random.default_rng(0)
    cam = CameraParams(pitch=MOUNTS["down45"])
    depth = rng.uniform(1.0, 15.0, (48, 64))
    depth[5, 7] = 0.0
    depth[7, 9] = np.nan
    q = quat_from_euler(0.1, -0.2, 0.7)
    p = np.array([0.5, -1.0, 12.0])
    pts = depth_to_points_R(depth, cam, q, p, stride=1)
    assert pts.shape == (48 * 64 - 2, 3)
    clean = np.where(np.isfinite(depth), depth, 0.0)
    ref = (cam.deproject(clean) @ cam.R_BC.T + cam.p_BC) @ quat_to_rotmat(q).T + p
    assert np.allclose(pts, ref)
    assert depth_to_points_R(depth, cam, q, p, stride=2).shape == (24 * 32, 3)  # dropouts off-grid
    assert depth_to_points_R(depth, cam, q, p, stride=3).shape == (16 * 22, 3)
    with pytest.raises(ValueError, match="stride"):
        depth_to_points_R(depth, cam, q, p, stride=0)


def test_ttc_ranks_straight_ahead_before_the_side_and_receding_last():
    v = np.array([2.0, 0.0, 0.0])
    ahead = [5.0, 0.0, 0.0]  # c = 2 m/s, TTC = (5 - 0.5) / 2 = 2.25 s
    side = [0.0, 3.0, 0.0]  # c = 0: not approaching, distance 3 m
    behind = [-1.0, 0.0, 0.0]  # receding, distance 1 m
    far_ahead = [10.0, 0.0, 0.0]  # TTC 4.75 s
    oblique = [4.0, 3.0, 0.0]  # |d| = 5, c = 1.6, TTC = 4.5 / 1.6 = 2.8125 s
    pts = np.array([side, behind, far_ahead, ahead, oblique])
    sel = select_obstacles_by_ttc(pts, ORIGIN, v, K=5, r_safe=0.5, ttc_max=np.inf)
    assert np.array_equal(sel.points_R, np.array([ahead, oblique, far_ahead, behind, side]))
    assert sel.is_real.all()
    points, is_real = select_obstacles_by_ttc(pts, ORIGIN, v, K=2, r_safe=0.5, ttc_max=np.inf)  # unpacks
    assert np.array_equal(points, [ahead, oblique])
    # The default 2 s horizon: ahead (2.25 s) and the others by distance, ahead kept.
    sel = select_obstacles_by_ttc(pts, ORIGIN, v, K=2, r_safe=0.5)
    assert np.array_equal(sel.points_R, [behind, ahead])


def test_ttc_pads_with_the_far_sentinel():
    p = np.array([1.0, 2.0, 5.0])
    sel = select_obstacles_by_ttc(np.array([[3.0, 2.0, 5.0]]), p, [1.0, 0, 0], K=10)
    assert sel.points_R.shape == (10, 3)
    assert np.array_equal(sel.is_real, [True] + [False] * 9)
    assert np.allclose(sel.points_R[1:], p + SENTINEL_OFFSET_R)
    assert np.allclose(sel.points_R[1:, 2], -995.0)  # 1 km below the vehicle
    empty = select_obstacles_by_ttc(np.zeros((0, 3)), p, [1.0, 0, 0], K=3)
    assert not empty.is_real.any() and np.allclose(empty.points_R, p + SENTINEL_OFFSET_R)


def test_ttc_edge_cases():
    v = np.array([1.0, 0.0, 0.0])
    inside = [0.3, 0.0, 0.0]  # within r_safe and approaching: negative TTC, first
    pts = np.array([[6.0, 0, 0], inside, [np.nan, 0, 0], [2.0, 0.0, 0.0]])
    sel = select_obstacles_by_ttc(pts, ORIGIN, v, K=4, r_safe=0.5)
    assert np.array_equal(sel.points_R[:3], [inside, [2.0, 0, 0], [6.0, 0, 0]])
    assert np.array_equal(sel.is_real, [True, True, True, False])  # NaN row ignored
    # ttc_max sends slow, far approaches to the distance-ranked group.
    sel = select_obstacles_by_ttc(np.array([[6.0, 0, 0], [0, 1.5, 0]]), ORIGIN, v, K=2, ttc_max=3.0)
    assert np.array_equal(sel.points_R, [[0, 1.5, 0], [6.0, 0, 0]])
    # Unknown velocity: nearest first.
    sel = select_obstacles_by_ttc(np.array([[6.0, 0, 0], [0, 1.5, 0]]), ORIGIN, [np.nan] * 3, K=2)
    assert np.array_equal(sel.points_R, [[0, 1.5, 0], [6.0, 0, 0]])
    with pytest.raises(ValueError, match="K"):
        select_obstacles_by_ttc(pts, ORIGIN, v, K=0)


def test_ttc_partial_selection_matches_a_full_sort():
    rng = np.random.default_rng(7)
    pts = rng.uniform(-10, 10, (3072, 3))
    p, v = np.array([0.5, -0.2, 0.1]), np.array([3.0, 1.0, -0.5])
    paper = dict(K=10, r_safe=0.5, ttc_max=np.inf, tube_radius=0.0, min_spacing=0.0)
    sel = select_obstacles_by_ttc(pts, p, v, **paper)
    d = pts - p
    dist = np.linalg.norm(d, axis=1)
    c = d @ v / dist
    app = c > 0.05
    key_ttc = np.where(app, (dist - 0.5) / np.where(app, c, 1), np.inf)
    inside = dist <= 0.5
    group = np.where(inside, 0, np.where(app, 1, 2))
    order = np.lexsort((np.where(group == 1, key_ttc, dist), group))[:10]
    assert np.array_equal(sel.points_R, pts[order])
    # Few approaching points: all of them, then the nearest others.
    v_up = np.array([0.0, 0.0, 1.0])
    sel = select_obstacles_by_ttc(pts[:50], p, v_up, K=10, ttc_max=np.inf, tube_radius=0.0, min_spacing=0.0)
    c = (pts[:50] - p) @ v_up / np.linalg.norm(pts[:50] - p, axis=1)
    n_app = int((c > 0.05).sum())
    assert 0 < n_app < 50
    assert np.all((sel.points_R[: min(n_app, 10)] - p) @ v_up > 0)


def _selected(sel, point) -> bool:
    return bool(np.any(np.all(sel.points_R[sel.is_real] == point, axis=1)))


def _min_gap(points) -> float:
    gaps = np.linalg.norm(points[:, None] - points[None], axis=2)
    return float(gaps[np.triu_indices(len(points), 1)].min())


def test_ttc_points_inside_r_safe_do_not_crowd_out_the_point_ahead():
    # (a) Passing a trunk: twenty points 0.3-0.45 m to the left, inside r_safe = 0.6 m,
    # barely approaching (c ~ 0.065 m/s, TTC ~ -4 s: by the paper's ranking they take all
    # ten rows, the most tangential first), and twenty as near but receding (by the
    # paper's ranking they come after every approaching point).  A trunk 4 m ahead
    # (TTC 1.7 s) and ten points of a row of trunks to the left (TTC 1.7-2.9 s).
    v = np.array([2.0, 0.0, 0.0])
    y = np.linspace(0.3, 0.45, 20)
    tangential = np.stack([np.full(20, 0.01), y, np.zeros(20)], axis=1)
    receding = np.stack([np.full(20, -0.05), y - 0.02, np.zeros(20)], axis=1)
    ahead = np.array([4.0, 0.05, 0.0])
    row = np.stack([np.full(10, 3.6), np.linspace(1.0, 4.6, 10), np.zeros(10)], axis=1)
    pts = np.concatenate([tangential, receding, row, [ahead]])
    sel = select_obstacles_by_ttc(pts, ORIGIN, v, K=10, r_safe=0.6, ttc_max=np.inf)
    assert _selected(sel, ahead)
    # The points inside r_safe rank first, nearest first, approaching or not: the
    # nearest (0.3 m, receding) leads, and the rest of that trunk is within 0.3 m of it.
    assert np.array_equal(sel.points_R[0], receding[0])
    assert int((np.linalg.norm(sel.points_R, axis=1) <= 0.6).sum()) == 1
    assert _min_gap(sel.points_R) >= 0.3 - 1e-9  # r_safe / 2 apart
    assert np.array_equal(sel.points_R[1:], np.concatenate([row[:1], [ahead], row[1:8]]))  # by TTC
    # Nothing else in view: the trunk beside fills the ten rows, the point ahead kept.
    sel = select_obstacles_by_ttc(np.concatenate([tangential, [ahead]]), ORIGIN, v, K=10, r_safe=0.6)
    assert _selected(sel, ahead) and sel.is_real.all()


def test_ttc_horizon_keeps_a_near_point_beside_the_path():
    # (b) A wall 20 m ahead (35 points, approaching, TTC ~ 10 s) and a trunk 0.8 m to the
    # side (not approaching).  Without a horizon the wall takes all ten rows.
    v = np.array([2.0, 0.0, 0.0])
    gy, gz = np.meshgrid(np.linspace(-3.0, 3.0, 7), np.linspace(-1.0, 1.0, 5))
    wall = np.stack([np.full(gy.size, 20.0), gy.ravel(), gz.ravel()], axis=1)
    beside = np.array([0.0, 0.8, 0.0])
    pts = np.concatenate([wall, [beside]])
    paper = select_obstacles_by_ttc(pts, ORIGIN, v, K=10, r_safe=0.6, ttc_max=np.inf, min_spacing=0.0)
    assert not _selected(paper, beside)
    sel = select_obstacles_by_ttc(pts, ORIGIN, v, K=10, r_safe=0.6)  # the 2 s default
    assert np.array_equal(sel.points_R[0], beside)  # nearest of the distance-ranked
    assert _selected(sel, [20.0, 0.0, 0.0])  # and the wall straight ahead
    # A slow drift (0.1 m/s) toward far points does not push out the near one either.
    sel = select_obstacles_by_ttc(pts, ORIGIN, [0.1, 0, 0], K=10, r_safe=0.6)
    assert np.array_equal(sel.points_R[0], beside)


def test_ttc_on_a_wall_keeps_the_point_ahead_and_spreads():
    # (c) A wall at 45 deg, x = 3 - y, on a 5 cm grid: the points of least TTC are near
    # (2, 1, 0) (TTC ~ 0.9 s), and the paper's ranking takes its ten from there; the ball
    # of r_safe flying on along x first touches the wall near y = 0.4.
    v = np.array([2.0, 0.0, 0.0])
    gy, gz = np.meshgrid(np.arange(0.0, 2.5, 0.05), np.arange(-0.5, 0.51, 0.05))
    wall = np.stack([3.0 - gy.ravel(), gy.ravel(), gz.ravel()], axis=1)
    r = 0.6
    lateral2 = wall[:, 1] ** 2 + wall[:, 2] ** 2
    tube = lateral2 <= r * r
    ahead = wall[tube][np.argmin(wall[tube, 0] - np.sqrt(r * r - lateral2[tube]))]
    paper = select_obstacles_by_ttc(wall, ORIGIN, v, K=10, r_safe=r, tube_radius=0.0, min_spacing=0.0)
    assert not _selected(paper, ahead)
    assert np.linalg.norm(paper.points_R - paper.points_R[0], axis=1).max() < 0.2  # one patch
    sel = select_obstacles_by_ttc(wall, ORIGIN, v, K=10, r_safe=r)
    assert _selected(sel, ahead)
    assert np.array_equal(sel.points_R[0], paper.points_R[0])  # the TTC ranking leads
    assert _min_gap(sel.points_R) >= 0.3 - 1e-9
    assert np.linalg.norm(sel.points_R - sel.points_R[0], axis=1).max() > 0.7  # not one patch
    # Without the spacing, the point ahead is still kept (in the last row).
    sel = select_obstacles_by_ttc(wall, ORIGIN, v, K=10, r_safe=r, min_spacing=0.0)
    assert np.array_equal(sel.points_R[:9], paper.points_R[:9]) and _selected(sel, ahead)


def _reference_choice(pts, v, K, r_safe, ttc_max, spacing):
    """The spread choice by brute force: full sort, then a plain greedy loop."""
    d = np.asarray(pts, dtype=float)
    dist = np.linalg.norm(d, axis=1)
    c = d @ v / dist
    app = c > 0.05
    ttc = np.where(app, (dist - r_safe) / np.where(app, c, 1.0), np.inf)
    inside = dist <= r_safe
    group = np.where(inside, 0, np.where(app & (ttc <= ttc_max), 1, 2))
    order = np.lexsort((np.where(group == 1, ttc, dist), group))
    chosen = []
    for i in order:
        if len(chosen) == K:
            break
        if all(np.sum((d[i] - d[j]) ** 2) >= spacing**2 for j in chosen):
            chosen.append(i)
    for i in order:  # fewer than K that far apart: the best-ranked others
        if len(chosen) == K:
            break
        if i not in chosen:
            chosen.append(i)
    return d[sorted(chosen, key=list(order).index)]


def test_ttc_spread_choice_matches_a_brute_force_greedy():
    rng = np.random.default_rng(3)
    v = np.array([3.0, 0.5, -0.2])
    # A dense blob 2 m ahead (2000 points in a 0.2 m ball: the first pools all lie in it,
    # so the choice has to go on down the ranking) and 1000 points around.
    blob = np.array([2.0, 0.3, 0.0]) + 0.2 * rng.uniform(-1, 1, (2000, 3)) / np.sqrt(3)
    cloud = rng.uniform(-8, 8, (1000, 3))
    for pts in (np.concatenate([blob, cloud]), cloud, blob[:300]):
        sel = select_obstacles_by_ttc(pts, ORIGIN, v, K=10, r_safe=0.5, tube_radius=0.0, min_spacing=0.4)
        assert np.array_equal(sel.points_R, _reference_choice(pts, v, 10, 0.5, 2.0, 0.4))
    # Fewer than K points 0.4 m apart: the best-ranked others fill the rows.
    sel = select_obstacles_by_ttc(blob[:300], ORIGIN, v, K=10, r_safe=0.5, tube_radius=0.0, min_spacing=0.4)
    assert sel.is_real.all() and np.linalg.norm(sel.points_R - blob.mean(axis=0), axis=1).max() < 0.25


def test_ttc_rejects_bad_tube_and_spacing():
    for kw in ({"tube_radius": -0.1}, {"min_spacing": np.nan}, {"min_spacing": np.inf}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            select_obstacles_by_ttc(np.ones((3, 3)), ORIGIN, [1.0, 0, 0], **kw)


def test_squared_norms_are_einsums_sums_bit_for_bit():
    """The TTC selection's and the filter's squared distances: the same floats as
    ``np.einsum("ij,ij->i", d, d)``, on clouds of every size the camera gives."""
    from controllers.hunt.obstacles import squared_norms

    rng = np.random.default_rng(11)
    for n in (1, 2, 7, 64, 641, 2277, 3072):
        d = rng.normal(size=(n, 3)) * rng.uniform(0.1, 20.0)
        assert np.array_equal(squared_norms(d), np.einsum("ij,ij->i", d, d))
    assert squared_norms(np.zeros((0, 3))).shape == (0,)
    np.testing.assert_array_equal(squared_norms(np.array([[1.0, 2.0, 2.0]])), [9.0])
