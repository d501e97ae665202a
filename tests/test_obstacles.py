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
    sel = select_obstacles_by_ttc(pts, ORIGIN, v, K=5, r_safe=0.5)
    assert np.array_equal(sel.points_R, np.array([ahead, oblique, far_ahead, behind, side]))
    assert sel.is_real.all()
    points, is_real = select_obstacles_by_ttc(pts, ORIGIN, v, K=2, r_safe=0.5)  # unpacks
    assert np.array_equal(points, [ahead, oblique])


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
    sel = select_obstacles_by_ttc(pts, p, v, K=10, r_safe=0.5)
    d = pts - p
    dist = np.linalg.norm(d, axis=1)
    c = d @ v / dist
    app = c > 0.05
    key_ttc = np.where(app, (dist - 0.5) / np.where(app, c, 1), np.inf)
    order = np.lexsort((np.where(app, key_ttc, dist), ~app))[:10]
    assert np.array_equal(sel.points_R, pts[order])
    # Few approaching points: all of them, then the nearest others.
    v_up = np.array([0.0, 0.0, 1.0])
    sel = select_obstacles_by_ttc(pts[:50], p, v_up, K=10)
    c = (pts[:50] - p) @ v_up / np.linalg.norm(pts[:50] - p, axis=1)
    n_app = int((c > 0.05).sum())
    assert 0 < n_app < 50
    assert np.all((sel.points_R[: min(n_app, 10)] - p) @ v_up > 0)
