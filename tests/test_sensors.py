"""Onboard sensors against geometry computed by hand."""

import math

import numpy as np
from conftest import Obstacle, mannequin_at, open_scene, wall

from hunt_env.actions import hover_action
from hunt_env.frames import quat_yaw
from hunt_env.scenes.base import TARGET_KINDS, Scene


def test_accelerometer_reads_plus_g_at_rest(clean_env):
    env = clean_env()
    obs, _ = env.reset(seed=0, options={"scene": open_scene()})
    obs, *_ = env.step(hover_action(env.action_type, env.vehicle))
    assert np.allclose(obs["accel"], [0, 0, env.vehicle.gravity], atol=1e-4)
    assert np.allclose(obs["gyro"], 0, atol=1e-6)
    assert math.isclose(obs["altitude"][0], 2.0, abs_tol=1e-4)


def test_noisy_accelerometer_mean_and_spread(clean_env):
    env = clean_env(noise_scale=1.0)
    env.reset(seed=3, options={"scene": open_scene()})
    a = np.array([env.step(hover_action(env.action_type, env.vehicle))[0]["accel"] for _ in range(200)])
    p = env.published.sensors.imu
    assert abs(a[:, 2].mean() - env.vehicle.gravity) < 4 * p.accel_bias_init
    assert 0.7 * p.accel_noise < a[:, 2].std() < 1.3 * p.accel_noise


def test_depth_to_a_wall(clean_env):
    env = clean_env()
    obs, _ = env.reset(seed=0, options={"scene": open_scene(obstacles=[wall(5.0)])})
    d = obs["depth"]
    h, w = d.shape
    expected = 5.0 - env.camera.p_BC[0]  # z-depth: the same for every pixel on the wall
    centre = d[h // 2 - 4 : h // 2 + 4, w // 2 - 4 : w // 2 + 4]
    assert np.allclose(centre, expected, atol=0.01)
    # off-axis pixels on the wall also read the z-depth, not the ray length
    assert np.allclose(d[h // 2, 2], expected, atol=0.02)


def test_noisy_depth_within_noise(clean_env):
    env = clean_env(noise_scale=1.0)
    obs, _ = env.reset(seed=0, options={"scene": open_scene(obstacles=[wall(8.0)])})
    d = obs["depth"]
    h, w = d.shape
    block = d[h // 2 - 8 : h // 2 + 8, w // 2 - 8 : w // 2 + 8]
    valid = block[block > 0]
    expected = 8.0 - env.camera.p_BC[0]
    sigma = env.published.sensors.depth.per_depth_sq * expected**2
    assert abs(valid.mean() - expected) < 4 * sigma / math.sqrt(valid.size)
    assert 0.8 * sigma < valid.std() < 1.2 * sigma
    assert 0.0 < 1 - valid.size / block.size < 0.1  # a few missing pixels


def test_visible_target_detected_with_the_right_box(clean_env):
    env = clean_env(false_positive_rate=0.0, miss_rate=0.0)
    he = TARGET_KINDS["mannequin"]
    x = 8.0
    obs, info = env.reset(seed=0, options={"scene": open_scene(altitude=he[2], target=mannequin_at((x, 0.0, he[2])))})
    det = obs["detection"]
    cam = env.detector_camera
    near = x - he[0] - cam.p_BC[0]  # nearest face, whose corners bound the box
    assert det[0] == 1.0 and 0.5 < det[1] <= 1.0
    assert math.isclose(det[2], cam.cx, abs_tol=0.5) and math.isclose(det[3], cam.cy, abs_tol=0.5)
    assert math.isclose(det[4], cam.fx * 2 * he[1] / near, rel_tol=0.02)
    assert math.isclose(det[5], min(cam.fy * 2 * he[2] / near, cam.height), rel_tol=0.02)
    assert math.isclose(det[6], x - cam.p_BC[0], abs_tol=0.01)


def test_target_behind_a_tree_is_not_detected(clean_env):
    env = clean_env(false_positive_rate=0.0, miss_rate=0.0)
    he = TARGET_KINDS["mannequin"]
    tree = Obstacle("cylinder", (4.0, 0.0, 7.5), (0.4, 15.0))
    scene = open_scene(altitude=he[2], obstacles=[tree], target=mannequin_at((8.0, 0.0, he[2])))
    obs, info = env.reset(seed=0, options={"scene": scene})
    assert obs["detection"][0] == 0.0 and info["target_confidence"] == 0.0
    # moved out from behind the tree, it is seen again
    scene = open_scene(altitude=he[2], obstacles=[tree], target=mannequin_at((8.0, 2.5, he[2])))
    obs, info = env.reset(seed=0, options={"scene": scene})
    assert obs["detection"][0] == 1.0 and info["target_confidence"] > 0.5


def test_attitude_yaw_is_relative_to_take_off(clean_env):
    env = clean_env()
    scene = open_scene()
    scene = Scene(scene.obstacles, scene.bounds, scene.start, 1.2, None)
    obs, _ = env.reset(seed=0, options={"scene": scene})
    assert abs(quat_yaw(obs["attitude"])) < 1e-9


def test_visual_odometry_velocity_and_dropout(clean_env):
    env = clean_env(noise_scale=0.0)
    obs, _ = env.reset(seed=0, options={"scene": open_scene(obstacles=[wall(12.0)])})
    assert obs["velocity_valid"][0] == 1.0 and np.allclose(obs["velocity"], 0, atol=1e-9)
    # 30 m up with a forward camera and nothing around: no structure, no odometry
    obs, _ = env.reset(seed=0, options={"scene": open_scene(altitude=30.0)})
    assert obs["velocity_valid"][0] == 0.0


def test_depth_of_the_ground_row_by_row_and_pixel_centres(clean_env):
    """Each pixel is the ray through its centre: the ground reads h / tan(angle below axis)."""
    env = clean_env()
    pole = Obstacle("cylinder", (5.0 + env.camera.p_BC[0], 0.0, 5.0), (0.3, 10.0))
    obs, _ = env.reset(seed=0, options={"scene": open_scene(altitude=2.0, obstacles=[pole])})
    d, cam = obs["depth"], env.camera
    tan_v = (np.arange(cam.height) + 0.5 - cam.cy) / cam.fy
    expected = np.where(tan_v > 0, 2.0 / np.maximum(tan_v, 1e-9), 0.0)
    expected[expected > cam.far] = 0.0
    column = d[:, 3]
    ground = expected > 0
    np.testing.assert_allclose(column[ground], expected[ground], rtol=1e-4)
    assert np.all(column[~ground] == 0.0)  # sky: no return
    # a pole of radius 0.3 m dead ahead at 5 m spans +-2.0 px about the centre: 4 columns
    cols = np.flatnonzero((d[10] > 0) & (d[10] < 6))
    assert cols.tolist() == [cam.width // 2 - 2, cam.width // 2 - 1, cam.width // 2, cam.width // 2 + 1]
