"""HUNT reference equations and headings against hand-computed values."""

import math

import numpy as np
import pytest

from controllers.hunt.references import (
    detection_biased_heading,
    free_space_heading,
    loiter_reference,
    path_standoff,
    stage_times,
    track_heading,
    track_reference,
)
from hunt_env.camera import MOUNTS, CameraParams
from hunt_env.frames import quat_from_yaw

CAM = CameraParams()  # 64 x 48 depth camera, forward mount
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


def test_loiter_reference_matches_the_paper_equations():
    ref = loiter_reference([1.0, 2.0, 7.0], altitude=10.0, speed=2.0, psi=math.pi / 6, N=3, dt_stages=0.1)
    assert ref.shape == (4, 13)
    # p_bar_i = [p_x + i v dt cos psi, p_y + i v dt sin psi, p_z^loiter]
    assert np.allclose(ref[:, 0], [1.0, 1.17320508, 1.34641016, 1.51961524])
    assert np.allclose(ref[:, 1], [2.0, 2.1, 2.2, 2.3])
    assert np.allclose(ref[:, 2], 10.0)
    assert np.allclose(ref[:, 3:6], [1.73205081, 1.0, 0.0])  # v [cos psi, sin psi, 0]
    assert np.allclose(ref[:, 6:10], [0.96592583, 0.0, 0.0, 0.25881905])  # [cos psi/2, 0, 0, sin psi/2]
    assert np.all(ref[:, 10:] == 0.0)


def test_loiter_reference_on_a_non_uniform_stage_grid():
    assert np.allclose(stage_times(3, [0.1, 0.2, 0.3]), [0.0, 0.1, 0.3, 0.6])
    ref = loiter_reference([0.0, -1.0, 3.0], 5.0, 2.0, 0.0, 3, [0.1, 0.2, 0.3])
    assert np.allclose(ref[:, 0], [0.0, 0.2, 0.6, 1.2])
    assert np.allclose(ref[:, 1], -1.0)
    # A heading of 3 pi / 2 is -pi / 2: the same rotation with a non-negative scalar part.
    ref = loiter_reference([0, 0, 0], 5.0, 1.0, 1.5 * math.pi, 2, 0.5)
    assert np.allclose(ref[0, 6:10], [math.cos(-math.pi / 4), 0, 0, math.sin(-math.pi / 4)])
    assert np.allclose(ref[2, :2], [0.0, -1.0], atol=1e-12)


def test_reference_inputs_validate_themselves():
    with pytest.raises(ValueError, match="N"):
        loiter_reference([0, 0, 0], 5, 1, 0, 0, 0.1)
    with pytest.raises(ValueError, match="dt_stages"):
        loiter_reference([0, 0, 0], 5, 1, 0, 3, [0.1, 0.1])
    with pytest.raises(ValueError, match="dt_stages"):
        stage_times(2, [0.1, -0.1])
    with pytest.raises(ValueError, match="p_RB"):
        loiter_reference([0, np.nan, 0], 5, 1, 0, 3, 0.1)
    with pytest.raises(ValueError, match="d_xy"):
        track_reference([1, 1, 1], -2.0, 1.0, 0.0, 5)


def test_track_reference_matches_the_paper_equations():
    p = [3.0, 4.0, 5.0]
    psi = track_heading(p)
    assert psi == pytest.approx(math.atan2(-4.0, -3.0))  # -2.2142974 rad: body x toward the target
    ref = track_reference(p, d_xy=2.0, d_z=3.0, psi_track=psi, N=4)
    assert ref.shape == (5, 13)
    # [p_x, p_y, 0] d_xy / sqrt(p_x^2 + p_y^2) + [0, 0, d_z]
    assert np.allclose(ref[:, 0:3], [1.2, 1.6, 3.0])
    assert np.all(ref[:, 3:6] == 0.0) and np.all(ref[:, 10:] == 0.0)
    assert np.allclose(ref[:, 6:10], [0.4472136, 0.0, 0.0, -0.89442719])


def test_track_reference_right_above_the_target():
    assert track_heading([0.0, 0.0, 6.0], psi_fallback=0.5) == pytest.approx(0.5)
    ref = track_reference([0.0, 0.0, 6.0], 2.0, 3.0, 0.5, 2)
    assert np.all(np.isfinite(ref))
    # Standoff behind the look direction: -d_xy [cos psi, sin psi].
    assert np.allclose(ref[0, :3], [-2.0 * math.cos(0.5), -2.0 * math.sin(0.5), 3.0])
    # Continuous with the formula: just off the axis along the same bearing.
    near = track_reference([-0.01 * math.cos(0.5), -0.01 * math.sin(0.5), 6.0], 2.0, 3.0, 0.5, 2)
    assert np.allclose(near[0, :3], ref[0, :3])


def test_path_standoff_walks_back_along_the_target_path():
    u = np.array([0.0, 1.0])  # the vehicle's bearing from the target: north
    # A target that has not moved: the paper's radial standoff d_xy u.
    assert np.allclose(path_standoff([[5.0, 5.0]], 8.0, u), [0.0, 8.0])
    # Driven 10 m east in a straight line: 8 m straight behind it (west), not north.
    straight = np.column_stack([np.linspace(0.0, 10.0, 21), np.zeros(21)])
    assert np.allclose(path_standoff(straight, 8.0, u), [-8.0, 0.0])
    # Round a corner: 6 m north then 4 m east; 8 m back along the path is 4 m down the
    # northward leg, at (0, 2), an offset (-4, -4) from the target at (4, 6).
    corner = np.array([[0.0, 0.0], [0.0, 6.0], [4.0, 6.0]])
    off = path_standoff(corner, 8.0, u)
    assert np.allclose(off, [-4.0, -4.0])
    assert np.hypot(*off) == pytest.approx(math.sqrt(32.0))  # the chord: shorter than 8
    # A path shorter than the standoff continues from its oldest point along u: 3 m of
    # path, then 5 m north of the start.
    short = np.array([[0.0, 0.0], [3.0, 0.0]])
    assert np.allclose(path_standoff(short, 8.0, u), [-3.0, 5.0])
    # Continuous as the path reaches the standoff: 7.99 and 8.01 m of straight path.
    a = path_standoff([[0.0, 0.0], [7.99, 0.0]], 8.0, u)
    b = path_standoff([[0.0, 0.0], [8.01, 0.0]], 8.0, u)
    assert np.linalg.norm(a - b) < 0.03


def test_path_standoff_rejects_bad_paths():
    with pytest.raises(ValueError, match="path_xy"):
        path_standoff(np.zeros((0, 2)), 8.0, [1.0, 0.0])
    with pytest.raises(ValueError, match="path_xy"):
        path_standoff([[0.0, np.nan]], 8.0, [1.0, 0.0])
    with pytest.raises(ValueError, match="d_xy"):
        path_standoff([[0.0, 0.0]], -1.0, [1.0, 0.0])


def test_detection_bias_turns_toward_the_box_side():
    det_cam = CAM.scaled(320, 240)
    right = np.array([1, 0.5, 240.0, 120.0, 20, 20, 15.0])  # box 80 px right of centre
    left = np.array([1, 0.5, 80.0, 120.0, 20, 20, 15.0])
    bearing = math.atan2(-80.0 / det_cam.fx, 1.0)  # -0.4434 rad: to the right
    psi_r = detection_biased_heading(0.0, right, CAM, LEVEL, gain=1.0)
    psi_l = detection_biased_heading(0.0, left, CAM, LEVEL, gain=1.0)
    assert psi_r == pytest.approx(0.5 * bearing)  # weight = gain * confidence
    assert psi_l == pytest.approx(-0.5 * bearing)
    # Yawed vehicle: the box bearing is relative to its heading, the bias to psi_loiter.
    psi = detection_biased_heading(0.1, right, CAM, quat_from_yaw(0.3), gain=1.0)
    assert psi == pytest.approx(0.1 + 0.5 * (0.3 + bearing - 0.1))
    # High confidence saturates at the box bearing; no detection leaves the heading alone.
    conf = right.copy()
    conf[1] = 0.9
    assert detection_biased_heading(0.0, conf, CAM, LEVEL, gain=2.0) == pytest.approx(bearing)
    assert detection_biased_heading(0.2, np.zeros(7), CAM, LEVEL) == pytest.approx(0.2)
    assert detection_biased_heading(0.2, np.full(7, np.nan), CAM, LEVEL) == pytest.approx(0.2)


def _wall_with_left_gap(gap=(6, 18), wall_depth=3.0, gap_depth=0.0):
    d = np.full((48, 64), wall_depth)
    d[:, gap[0] : gap[1]] = gap_depth
    return d


def test_free_space_heading_points_at_the_gap_on_the_left():
    # Wall at 3 m, columns 6..17 open (no return): the gap's centre is u = 12.0.
    expected = math.atan2(-(12.0 - CAM.cx) / CAM.fx, 1.0)  # +0.5353 rad: left
    assert free_space_heading(_wall_with_left_gap(), CAM, LEVEL) == pytest.approx(expected, abs=1e-9)
    # Same with a far return instead of none, and with the vehicle yawed.
    far = _wall_with_left_gap(gap_depth=25.0)
    assert free_space_heading(far, CAM, LEVEL) == pytest.approx(expected, abs=1e-9)
    assert free_space_heading(far, CAM, quat_from_yaw(0.4)) == pytest.approx(0.4 + expected, abs=1e-9)
    # Gap on the right mirrors it.
    right = np.fliplr(_wall_with_left_gap())
    assert free_space_heading(right, CAM, LEVEL) == pytest.approx(-expected, abs=1e-9)
    # No free space at all: no heading.
    assert free_space_heading(np.full((48, 64), 3.0), CAM, LEVEL) is None


def test_free_space_heading_completes_sensor_dropouts_first():
    # A narrow gap (columns 4..9, centre u = 7) and 45 % missing pixels over the right
    # half of the wall: uncompleted, the dropouts join into the largest "free" region.
    rng = np.random.default_rng(0)
    d = _wall_with_left_gap(gap=(4, 10))
    holes = rng.random(d.shape) < 0.45
    holes[:, :32] = False
    d[holes] = 0.0
    expected = math.atan2(-(7.0 - CAM.cx) / CAM.fx, 1.0)
    assert free_space_heading(d, CAM, LEVEL) == pytest.approx(expected, abs=1e-9)
    assert free_space_heading(d, CAM, LEVEL, hole_size=1) < 0.0  # without completion: wrong side


def test_free_space_heading_with_the_pitched_down_camera():
    cam = CameraParams(pitch=MOUNTS["down45"])
    psi = free_space_heading(_wall_with_left_gap(), cam, LEVEL)
    # Gap centre at the image centre row (v = 24): ray_B = R_BC [x, 0, 1] has forward
    # component cos(45 deg) and left component -x.
    x = (12.0 - cam.cx) / cam.fx
    assert psi == pytest.approx(math.atan2(-x, math.cos(MOUNTS["down45"])), abs=1e-9)
