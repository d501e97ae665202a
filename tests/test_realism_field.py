"""Field realism, part 2: wind and gusts, the barometer's airspeed error, perception
statistics (``hunt_env.realism``, ``hunt_env.wind``, ``hunt_env.sensors.bursts``)."""

import inspect
import math

import numpy as np
import pytest
from conftest import Target, TargetPath, open_scene
from scipy.spatial.transform import Rotation

from controllers.cascade import CascadeConfig, CascadeController
from hunt_env.actions import hover_action
from hunt_env.camera import CameraParams
from hunt_env.contract import DETECTOR_IMAGE_SIZE
from hunt_env.env import HuntEnv
from hunt_env.envs import ENV_CLASSES
from hunt_env.frames import quat_from_yaw, quat_to_rotmat
from hunt_env.realism import FIELD, IDEAL, KNOBS, RealismParams, resolve
from hunt_env.scenes.base import TARGET_KINDS
from hunt_env.sensors.barometer import Barometer
from hunt_env.sensors.bursts import BurstChain
from hunt_env.sensors.depth_edges import edge_artefacts
from hunt_env.sensors.detector import TargetDetector
from hunt_env.sensors.imu import Imu
from hunt_env.sensors.odometry import VisualOdometry
from hunt_env.sensors.params import BarometerParams, DetectorParams, ImuParams, OdometryParams
from hunt_env.sensors.truth import Truth
from hunt_env.vehicle import VehicleParams
from hunt_env.wind import Turbulence, Wind, low_altitude_turbulence

_G = VehicleParams().gravity
#: The part-2 knobs off: what part 1's "field" was.
_PART2_OFF = dict(
    max_wind_speed=0.0,
    gust_intensity=0.0,
    barometer_airspeed_coefficient=0.0,
    detector_min_box=0.0,
    miss_burst_frames=0.0,
    false_positive_burst_frames=0.0,
    odometry_frame_average=False,
    odometry_scale_bias=0.0,
    odometry_dropout_rate_gain=0.0,
    odometry_dropout_burst_frames=0.0,
    imu_noise_density=False,
    camera_mismatch=0.0,
    depth_edge_rate=0.0,
)


def _truth(v_W=(0.0, 0.0, 0.0), omega_B=(0.0, 0.0, 0.0), wind_W=None, p_W=(0.0, 0.0, 2.0), t=0.0) -> Truth:
    return Truth(
        t,
        np.array(p_W, float),
        np.array([1.0, 0.0, 0.0, 0.0]),
        np.array(v_W, float),
        np.array(omega_B, float),
        np.zeros(3),
        0.0,
        np.eye(3),
        None if wind_W is None else np.array(wind_W, float),
    )


def _runs(flags: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True in ``flags``, the first and last (cut) left out."""
    edges = np.diff(np.concatenate([[0], flags.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return (ends - starts)[1:-1]


# ---------------------------------------------------------------------------- wind


def _strong_wind_seed(env, scene, lo=2.5):
    """The first seed whose mean wind is at least ``lo`` m/s."""
    for seed in range(100):
        _, info = env.reset(seed=seed, options={"scene": scene})
        if info["realism"]["mean_wind_speed"] >= lo:
            return seed
    raise AssertionError("no seed with a strong wind")


def _hover_in_wind(env, seed, scene, controller, seconds):
    obs, info = env.reset(seed=seed, options={"scene": scene})
    wind = np.array(info["realism"]["mean_wind_W"])
    hover = hover_action(env.action_type, env.vehicle)
    if controller is not None:
        controller.reset()
    p, v = [], []
    for _ in range(int(seconds * env.ctrl_freq)):
        obs, _, term, _, info = env.step(hover if controller is None else controller.act(obs))
        assert not term, info["termination"]
        p.append(info["p_W"])
        v.append(info["v_W"])
    return wind, np.array(p), np.array(v)


@pytest.mark.parametrize("gust_intensity", [0.0, FIELD.gust_intensity])
def test_wind_pushes_a_hover_that_the_cascade_controller_holds(clean_env, gust_intensity):
    """Open loop the vehicle is carried off at the wind's speed through the drag on the
    airspeed (``x = U (t - tau (1 - exp(-t / tau)))``, ``tau = m / d``); the cascade's
    velocity loop holds it to the steady-state error of a P loop against drag,
    ``v = (d / m) U / (k_v + d / m)``: about an eighth of the wind's speed."""
    scene, seconds = open_scene(altitude=2.0), 8.0
    kw = dict(depth=False, max_wind_speed=5.0, gust_intensity=gust_intensity)
    free, held = clean_env(**kw), clean_env(**kw)
    seed = _strong_wind_seed(free, scene)
    wind, p_free, _ = _hover_in_wind(free, seed, scene, None, seconds)
    _, p_held, v_held = _hover_in_wind(held, seed, scene, CascadeController.for_env(held, speed_scale=0.0), seconds)
    U = float(np.linalg.norm(wind))
    e = wind / U
    veh = held.vehicle
    d_over_m = veh.body_drag[0] / veh.mass
    drift_free, drift_held = p_free[:, :2] @ e[:2], p_held[:, :2] @ e[:2]
    tau, t = 1.0 / d_over_m, seconds
    expected = U * (t - tau * (1.0 - math.exp(-t / tau)))
    assert expected > 10.0
    if gust_intensity == 0.0:
        assert drift_free[-1] == pytest.approx(expected, rel=0.01)
        # straight downwind, level: nothing across the wind, nothing vertical
        assert np.abs(p_free[:, :2] @ np.array([-e[1], e[0]])).max() < 1e-3
        assert np.abs(p_free[:, 2] - 2.0).max() < 1e-3
    else:
        assert drift_free[-1] == pytest.approx(expected, rel=0.25)
    # the wind pushes the controlled vehicle too, downwind ...
    assert drift_held[25] > 0.01 and drift_held[-1] > 0.05 * U * seconds
    # ... which it then holds: from rest its drift speed rises to the P loop's steady
    # state and no further, under a third of the free drift
    steady = d_over_m * U / (CascadeConfig().k_v + d_over_m)
    assert steady < 0.13 * U
    assert np.linalg.norm(p_held[:, :2], axis=1).max() < 1.15 * steady * seconds < 0.3 * expected
    assert float(np.mean(v_held[-100:, :2] @ e[:2])) == pytest.approx(steady, abs=0.1)
    assert np.abs(p_held[-50:, 2] - 2.0).max() < 0.5


def test_gusts_have_the_documented_sigma_and_correlation_time():
    """Sample statistics over 2000 s at 250 Hz: standard deviation and the
    autocorrelation at one correlation time (``exp(-1)``) on each axis."""
    dt, n = 1.0 / 250.0, 500_000
    turbulence = Turbulence(sigma=(0.5, 0.5, 0.25), length_scale=(2.0, 1.0, 0.5), airspeed=2.0)
    assert turbulence.time_constant == (1.0, 0.5, 0.25)
    wind = Wind((1.0, -2.0, 0.0), 0.3, turbulence, dt, np.random.default_rng(0))
    w = np.array([wind.step() for _ in range(n)])
    # back to the gust axes: u along the direction, v across it
    c, s = math.cos(0.3), math.sin(0.3)
    g = np.column_stack(
        [
            c * (w[:, 0] - 1.0) + s * (w[:, 1] + 2.0),
            -s * (w[:, 0] - 1.0) + c * (w[:, 1] + 2.0),
            w[:, 2],
        ]
    )
    for axis in range(3):
        x = g[:, axis]
        sigma, tau = turbulence.sigma[axis], turbulence.time_constant[axis]
        assert abs(x.mean()) < 0.1 * sigma, axis
        assert x.std() == pytest.approx(sigma, rel=0.07), axis
        lag = int(round(tau / dt))
        rho = float(np.mean(x[:-lag] * x[lag:]) / np.mean(x * x))
        assert rho == pytest.approx(math.exp(-1.0), abs=0.05), axis
        # one step: the discretisation's exp(-dt / tau)
        rho1 = float(np.mean(x[:-1] * x[1:]) / np.mean(x * x))
        assert rho1 == pytest.approx(math.exp(-dt / tau), abs=2e-3), axis
    assert abs(np.corrcoef(g[:, 0], g[:, 2])[0, 1]) < 0.05  # axes apart


def test_low_altitude_turbulence_follows_mil_f_8785c():
    t = low_altitude_turbulence(12.0, 0.5, airspeed=5.0)
    h = 12.0 / 0.3048
    base = 0.177 + 0.000823 * h
    assert t.sigma == (0.5, 0.5, pytest.approx(0.5 * base**0.4))
    assert t.length_scale[2] == pytest.approx(12.0)
    assert t.length_scale[0] == t.length_scale[1] == pytest.approx(h / base**1.2 * 0.3048)
    assert t.time_constant[0] == pytest.approx(t.length_scale[0] / 5.0)
    low = low_altitude_turbulence(0.5, 0.5, airspeed=0.0)  # clamped to 10 ft, 1 m/s
    assert low.length_scale[2] == pytest.approx(3.048) and low.airspeed == 1.0


def test_episode_wind_is_seeded_bounded_and_turns_with_the_world(clean_env):
    env, scene = clean_env(depth=False, realism="field"), open_scene(altitude=2.0)
    draws = [env.reset(seed=s, options={"scene": scene})[1]["realism"] for s in range(40)]
    speeds = np.array([d["mean_wind_speed"] for d in draws])
    assert speeds.min() >= 0.0 and speeds.max() <= FIELD.max_wind_speed and np.ptp(speeds) > 2.0
    assert speeds.mean() == pytest.approx(FIELD.max_wind_speed / 2, abs=0.4)  # uniform in [0, 3]
    for d in draws:
        assert d["mean_wind_W"][2] == 0.0 and math.hypot(*d["mean_wind_W"][:2]) == pytest.approx(d["mean_wind_speed"])
        # the forest's 2 m loiter: the low-altitude model clamped at 10 ft, V = hypot(2 m/s, U)
        ref = low_altitude_turbulence(2.0, FIELD.gust_intensity, math.hypot(2.0, d["mean_wind_speed"]))
        assert d["gust_sigma"] == pytest.approx(ref.sigma)
        assert d["gust_time_constant"] == pytest.approx(ref.time_constant)
    assert clean_env(depth=False, realism="field").reset(seed=7, options={"scene": scene})[1]["realism"] == draws[7]
    # the direction is drawn relative to the take-off heading: a rotated world, the same wind
    turned = clean_env(depth=False, realism="field", world_offset=(5.0, -3.0, 0.7))
    w = np.array(turned.reset(seed=7, options={"scene": scene})[1]["realism"]["mean_wind_W"])
    c, s = math.cos(0.7), math.sin(0.7)
    np.testing.assert_allclose(w[:2], np.array([[c, -s], [s, c]]) @ np.array(draws[7]["mean_wind_W"][:2]), atol=1e-12)
    calm = clean_env(depth=False).reset(seed=7, options={"scene": scene})[1]["realism"]
    assert calm["mean_wind_W"] == (0.0, 0.0, 0.0) and calm["gust_sigma"] == (0.0, 0.0, 0.0)


# ---------------------------------------------------------------------------- barometer


def test_barometer_error_scales_with_airspeed_squared():
    baro = Barometer(BarometerParams(), 0.0, airspeed_coefficient=0.1, gravity=_G)
    baro.reset(np.random.default_rng(0))
    rng = np.random.default_rng(0)
    errors = {v: baro.read(_truth(v_W=(v, 0.0, 0.0)), 0.02, rng) - 2.0 for v in (2.5, 5.0, 10.0)}
    assert errors[10.0] == pytest.approx(-0.1 * 100.0 / (2 * _G))  # 0.51 m low at 10 m/s
    assert errors[5.0] / errors[2.5] == pytest.approx(4.0) and errors[10.0] / errors[5.0] == pytest.approx(4.0)
    # the airspeed, not the ground speed: flying with a 4 m/s tailwind at 10 m/s reads 6 m/s
    tail = baro.read(_truth(v_W=(10.0, 0.0, 0.0), wind_W=(4.0, 0.0, 0.0)), 0.02, rng) - 2.0
    assert tail == pytest.approx(-0.1 * 36.0 / (2 * _G))
    assert Barometer(BarometerParams(), 0.0).read(_truth(v_W=(10.0, 0.0, 0.0)), 0.02, rng) == 2.0


def test_barometer_airspeed_error_in_the_environment_reads_the_wind(clean_env):
    """Twin hovers in the same wind (physics identical): the altitudes differ by
    ``-k |v - w|^2 / (2 g)`` at every step."""
    kw = dict(depth=False, max_wind_speed=3.0)
    with_error, without = clean_env(**kw, barometer_airspeed_coefficient=0.1), clean_env(**kw)
    scene = open_scene(altitude=2.0)
    seed = _strong_wind_seed(without, scene, lo=1.5)
    hover = hover_action(without.action_type, without.vehicle)
    _, info = with_error.reset(seed=seed, options={"scene": scene})
    without.reset(seed=seed, options={"scene": scene})
    wind = np.array(info["realism"]["mean_wind_W"])
    for _ in range(100):
        obs_a, _, _, _, info = with_error.step(hover)
        obs_b, _, _, _, _ = without.step(hover)
        v_air = info["v_W"] - wind
        expected = obs_b["altitude"][0] - 0.1 * float(v_air @ v_air) / (2 * _G)
        assert obs_a["altitude"][0] == pytest.approx(expected, abs=2e-6)
    assert float(v_air @ v_air) > 0.5  # the wind still blows past it


# ---------------------------------------------------------------------------- detector


def _mannequin_at(x: float) -> Target:
    return Target("mannequin", TargetPath.stationary((x, 0.0, TARGET_KINDS["mannequin"][2])))


@pytest.mark.parametrize("min_box", [0.0, 6.0])
def test_a_target_below_the_minimum_box_is_never_detected(clean_env, min_box):
    """A mannequin (0.5 m wide) is 4.2 px wide at 20 m, 8.4 px at 10 m."""
    frames = {}
    for x in (10.0, 20.0):
        env = clean_env(depth=False, depth_rate=50.0, miss_rate=0.0, false_positive_rate=0.0, detector_min_box=min_box)
        obs, _ = env.reset(seed=0, options={"scene": open_scene(altitude=0.9, target=_mannequin_at(x))})
        dets = [obs["detection"]]
        hover = hover_action(env.action_type, env.vehicle)
        for _ in range(40):
            dets.append(env.step(hover)[0]["detection"])
        frames[x] = np.array(dets)
    near, far = frames[10.0], frames[20.0]
    assert near[:, 0].min() == 1.0 and near[:, 4].min() >= 8.0  # detected on every frame
    if min_box == 0.0:
        assert far[:, 0].min() == 1.0 and far[:, 4].max() < 6.0
    else:
        assert far[:, 0].max() == 0.0  # never


def _burst_detector(**kw) -> TargetDetector:
    cam = CameraParams().scaled(*DETECTOR_IMAGE_SIZE)
    return TargetDetector(cam, DetectorParams(), 0.0, **kw)


def test_detection_misses_and_false_positives_come_in_bursts_of_the_documented_length():
    """200 000 frames: a near, fully visible target missed 5 % of the frames in bursts of
    6 on average; with no target in view, false positives 1 % of the frames in bursts
    of 4, each burst one box."""
    n = 200_000
    det = _burst_detector(min_box=6.0, miss_burst_frames=6.0, false_positive_burst_frames=4.0)
    det.reset_statistics(np.random.default_rng(1), np.random.default_rng(2))
    box, rng, omega = np.array([160.0, 120.0, 40.0, 80.0, 4.0]), np.random.default_rng(0), np.zeros(3)
    missed = np.array([det.read(box, 1.0, omega, rng)[0] == 0.0 for _ in range(n)])
    runs = _runs(missed)
    assert missed.mean() == pytest.approx(0.05, rel=0.1)
    assert runs.mean() == pytest.approx(6.0, rel=0.1) and len(runs) > 1000
    # against i.i.d. misses: bursts of 1 / (1 - 0.05) = 1.05 frames
    iid = _burst_detector()
    iid_missed = np.array([iid.read(box, 1.0, omega, rng)[0] == 0.0 for _ in range(n)])
    assert iid_missed.mean() == pytest.approx(0.05, rel=0.1) and _runs(iid_missed).mean() < 1.1
    spurious = np.array([det.read(np.zeros(5), 0.0, omega, rng) for _ in range(n)])
    on = spurious[:, 0] == 1.0
    assert on.mean() == pytest.approx(0.01, rel=0.15)
    assert _runs(on).mean() == pytest.approx(4.0, rel=0.15)
    # one box per burst, a new one for the next
    starts = np.flatnonzero(np.diff(on.astype(int)) == 1) + 1
    for a in starts[:50]:
        b = a + int(np.argmin(on[a:]))
        np.testing.assert_array_equal(spurious[a:b], np.repeat(spurious[a : a + 1], b - a, 0))
    assert len({tuple(spurious[a]) for a in starts}) == len(starts)


def test_burst_chain_rejects_a_rate_its_bursts_cannot_reach():
    with pytest.raises(ValueError, match=r"^miss_burst_frames: a long-run rate of 0.9 needs bursts of at least"):
        TargetDetector(CameraParams(), DetectorParams(miss_rate=0.9), 0.0, miss_burst_frames=2.0)
    chain = BurstChain("x", 1.0, 3.0)
    rng = np.random.default_rng(0)
    chain.reset(rng)
    assert all(chain.step(rng) for _ in range(100))  # a rate of 1 never leaves the burst


# ---------------------------------------------------------------------------- visual odometry


def _dropout_share(vo, omega_B, n, rng):
    truth = _truth(v_W=(1.0, 0.0, 0.0), omega_B=omega_B)
    return np.array([not vo.read(truth, 1.0, 5.0, rng)[1] for _ in range(n)])


def test_odometry_dropout_rises_with_angular_rate_in_bursts():
    """``p(w) = 0.02 (1 + 0.25 w^2)``: 2 % at rest, 4 % at 2 rad/s, 10 % at 4 rad/s, in
    bursts of 4 frames."""
    rng = np.random.default_rng(0)
    vo = VisualOdometry(OdometryParams(), 0.0, dropout_rate_gain=0.25, dropout_burst_frames=4.0)
    vo.reset_statistics(None, np.random.default_rng(3))
    shares = {}
    for w in (0.0, 2.0, 4.0):
        dropped = _dropout_share(vo, (0.0, 0.0, w), 100_000, rng)
        shares[w] = dropped.mean()
        assert shares[w] == pytest.approx(0.02 * (1 + 0.25 * w * w), rel=0.15), w
        assert _runs(dropped).mean() == pytest.approx(4.0, rel=0.15), w
    assert shares[0.0] < shares[2.0] < shares[4.0]
    # i.i.d. under the rate gain alone
    iid = VisualOdometry(OdometryParams(), 0.0, dropout_rate_gain=0.25)
    dropped = _dropout_share(iid, (4.0, 0.0, 0.0), 100_000, rng)
    assert dropped.mean() == pytest.approx(0.1, rel=0.1) and _runs(dropped).mean() < 1.2


def test_a_spinning_vehicle_reads_velocity_invalid_in_the_environment(clean_env):
    """A 3 rad/s yaw spin with a large rate gain (``p(w) = 1``): every frame drops out
    (``velocity_valid`` 0), where the same spin without it reads valid velocities."""
    valid = {}
    for gain in (0.0, 100.0):
        env = clean_env(depth=False, depth_rate=50.0, odometry_dropout_rate_gain=gain, odometry_dropout_burst_frames=3)
        env.reset(seed=0, options={"scene": open_scene(altitude=3.0)})
        env.world.reset_vehicle((0.0, 0.0, 3.0), quat_from_yaw(0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 3.0))
        hover = hover_action(env.action_type, env.vehicle)
        valid[gain] = [env.step(hover)[0]["velocity_valid"][0] for _ in range(20)]
    assert min(valid[0.0]) == 1.0 and max(valid[100.0]) == 0.0


def test_odometry_reads_the_mean_velocity_over_its_frame_with_the_episode_scale(clean_env):
    """A climb under full thrust, frames every 2 control steps: the VO velocity is
    ``scale R_WB^T (p_k - p_k-2) / 40 ms``."""
    env = clean_env(depth=False, depth_rate=25.0, odometry_frame_average=True, odometry_scale_bias=0.03)
    _, info = env.reset(seed=2, options={"scene": open_scene(altitude=2.0)})
    scale = info["realism"]["odometry_scale"]
    assert 0.97 <= scale <= 1.03 and abs(scale - 1.0) > 1e-3
    climb = hover_action(env.action_type, env.vehicle) + 0.3
    p, checked = [info["p_W"]], 0
    for k in range(1, 16):
        obs, _, _, _, info = env.step(climb)
        p.append(info["p_W"])
        if obs["velocity_valid"][0] == 1.0:
            mean_W = (p[k] - p[max(k - 2, 0)]) / 0.04
            expected = scale * quat_to_rotmat(info["q_W"]).T @ mean_W
            np.testing.assert_allclose(obs["velocity"], expected, atol=2e-6)
            assert abs(obs["velocity"][2] - scale * info["v_W"][2]) > 0.01 or k < 3  # not the instant's
            checked += 1
    assert checked >= 6


# ---------------------------------------------------------------------------- IMU


def test_imu_noise_as_densities_scales_with_the_control_rate():
    """Twice the sigma per sample at 200 Hz, the data sheet's at 50 Hz."""
    params = ImuParams(accel_bias_walk=0.0, accel_bias_init=0.0, gyro_bias_walk=0.0, gyro_bias_init=0.0)
    field = resolve("field")
    assert field.imu_noise_factor(50.0) == 1.0 and field.imu_noise_factor(200.0) == 2.0
    assert IDEAL.imu_noise_factor(200.0) == 1.0
    rng = np.random.default_rng(0)
    for rate in (50.0, 200.0):
        imu = Imu(params, 1.0, _G, field.imu_noise_factor(rate))
        imu.reset(rng)
        accel, gyro = zip(*(imu.read(_truth(), 1.0 / rate, rng) for _ in range(20_000)))
        k = math.sqrt(rate / 50.0)
        assert np.std(np.array(accel)[:, 0]) == pytest.approx(params.accel_noise * k, rel=0.03)
        assert np.std(np.array(gyro)[:, 1]) == pytest.approx(params.gyro_noise * k, rel=0.03)


# ---------------------------------------------------------------------------- knobs


def test_field_nominal_values_and_presets():
    assert (FIELD.max_wind_speed, FIELD.gust_intensity, FIELD.barometer_airspeed_coefficient) == (3.0, 0.5, 0.1)
    assert (FIELD.detector_min_box, FIELD.miss_burst_frames, FIELD.false_positive_burst_frames) == (6.0, 6.0, 4.0)
    assert FIELD.odometry_frame_average is True and FIELD.imu_noise_density is True
    assert (FIELD.odometry_scale_bias, FIELD.odometry_dropout_rate_gain, FIELD.odometry_dropout_burst_frames) == (
        0.03,
        0.25,
        4.0,
    )
    for name in _PART2_OFF:
        assert getattr(IDEAL, name) == _PART2_OFF[name], name
    assert RealismParams(odometry_frame_average=1, imu_noise_density=0.0).odometry_frame_average is True


def test_one_effect_off_leaves_every_other_draw():
    """Each effect draws from its own stream: the plant, the wind and the VO scale of a
    seed do not depend on which other effects are on."""

    def draws(**knobs):
        env = HuntEnv("HuntForest-v0", depth=False, realism="field", **knobs)
        try:
            return env.reset(seed=11)[1]["realism"]
        finally:
            env.close()

    full = draws()
    plant = ("mass", "thrust_scale", "motor_time_constant_up", "body_drag")
    wind = ("mean_wind_W", "gust_sigma", "gust_time_constant")
    no_wind = draws(max_wind_speed=0.0, gust_intensity=0.0)
    assert no_wind["mean_wind_speed"] == 0.0 and no_wind["gust_sigma"] == (0.0, 0.0, 0.0)
    assert all(no_wind[k] == full[k] for k in (*plant, "odometry_scale"))
    no_plant = draws(mass_mismatch=0.0, thrust_mismatch=0.0, motor_tau_mismatch=0.0, drag_mismatch=0.0)
    assert all(no_plant[k] == full[k] for k in (*wind, "odometry_scale")) and no_plant["mass"] == 1.2
    no_stats = draws(odometry_scale_bias=0.0, miss_burst_frames=0.0, odometry_dropout_burst_frames=0.0)
    assert all(no_stats[k] == full[k] for k in (*plant, *wind)) and no_stats["odometry_scale"] == 1.0
    assert full["odometry_scale"] != 1.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"max_wind_speed": -1.0}, r"^max_wind_speed must be in \[0.0, 15.0\] m/s, got -1.0$"),
        ({"max_wind_speed": 20.0}, r"^max_wind_speed must be in"),
        ({"gust_intensity": float("nan")}, r"^gust_intensity must be in \[0.0, 5.0\] m/s, got nan$"),
        ({"barometer_airspeed_coefficient": 2.0}, r"^barometer_airspeed_coefficient must be in \[-1.0, 1.0\], got 2"),
        ({"detector_min_box": -6}, r"^detector_min_box must be in \[0.0, 120.0\] px, got -6$"),
        ({"miss_burst_frames": 0.5}, r"^miss_burst_frames must be 0 \(off\) or in \[1, 1000\] frames, got 0.5$"),
        ({"false_positive_burst_frames": "long"}, r"^false_positive_burst_frames must be 0 \(off\) or in"),
        ({"odometry_dropout_burst_frames": 1e6}, r"^odometry_dropout_burst_frames must be 0 \(off\) or in"),
        ({"odometry_frame_average": "yes"}, r"^odometry_frame_average must be True or False, got 'yes'$"),
        ({"imu_noise_density": 2}, r"^imu_noise_density must be True or False, got 2$"),
        ({"odometry_scale_bias": 0.6}, r"^odometry_scale_bias must be in \[0.0, 0.5\], got 0.6$"),
        ({"odometry_dropout_rate_gain": -0.1}, r"^odometry_dropout_rate_gain must be in \[0.0, 100.0\] s\^2/rad\^2"),
        (
            {"miss_rate": 0.9, "miss_burst_frames": 2.0},
            r"^miss_burst_frames: a long-run rate of 0.9 needs bursts of at least rate / \(1 - rate\) = 9 frames",
        ),
    ],
)
def test_bad_part2_knobs_name_themselves(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HuntEnv("HuntForest-v0", depth=False, **kwargs)


def test_field_with_the_part2_knobs_off_keeps_part1_episodes_and_ideal_draws_nothing():
    """``"field"`` with wind, barometer and perception knobs off runs part 1's field
    episode (the sensor stream drawn as ideal's: the same first altitude), and
    ``"ideal"`` creates no wind and no statistics stream."""
    part1 = resolve("field", **_PART2_OFF)
    assert not (part1.blows or part1.draws_perception) and FIELD.blows and FIELD.draws_perception
    env, ideal = HuntEnv("HuntForest-v0", realism=part1), HuntEnv("HuntForest-v0")
    try:
        obs_p1, info = env.reset(seed=3)
        obs_ideal, _ = ideal.reset(seed=3)
        for key in obs_ideal:
            np.testing.assert_array_equal(obs_p1[key], obs_ideal[key], err_msg=key)
        assert env.wind is None and ideal.wind is None and info["realism"]["odometry_scale"] == 1.0
        assert ideal.detector._miss is None and ideal.odometry._dropout is None
    finally:
        env.close()
        ideal.close()


def test_a_dropout_share_above_what_its_bursts_reach_lengthens_them():
    """Bursts of 3 reach at most 3 / 4 of the frames at their length; a share of 0.9
    lengthens them to 9 frames, and a share of 1 never ends."""
    chain, rng = BurstChain("x", 0.02, 3.0), np.random.default_rng(0)
    chain.reset(rng)
    on = np.array([chain.step(rng, 0.9) for _ in range(50_000)])
    assert on.mean() == pytest.approx(0.9, abs=0.02) and _runs(on).mean() == pytest.approx(9.0, rel=0.1)
    assert all(chain.step(rng, 1.0) for _ in range(200))


def test_every_knob_is_a_documented_keyword():
    keywords = inspect.signature(HuntEnv).parameters
    assert keywords["realism_overrides"].kind is inspect.Parameter.VAR_KEYWORD
    env = HuntEnv("HuntForest-v0", depth=False, **{knob: getattr(FIELD, knob) for knob in KNOBS})
    try:
        assert env.realism == FIELD
    finally:
        env.close()
    for knob in KNOBS:
        for cls in ENV_CLASSES.values():
            assert f"| {knob} |" in cls.__doc__ or f" {knob}," in cls.__doc__ or f", {knob} |" in cls.__doc__, knob


def test_depth_edge_artefacts_drop_or_mix_only_edge_pixels():
    """A box at 2 m on a wall at 5 m, no return right of column 28: with rate 1 every edge
    pixel is an artefact, half no return, half a flying pixel between the two sides;
    every other pixel, the ground-like ramp included, is untouched."""
    clean = np.full((24, 32), 5.0, np.float32)
    clean[8:16, 10:20] = 2.0
    clean[:, 28:] = 0.0
    clean[20:, :28] = np.linspace(3.0, 12.0, 28)[None, :]  # a slanted surface: 0.33 m a pixel
    reading = np.where(clean > 0, clean + np.float32(0.01), 0.0).astype(np.float32)
    assert edge_artefacts(reading, clean, 20.0, 0.0, np.random.default_rng(0)) is reading
    out = edge_artefacts(reading, clean, 20.0, 1.0, np.random.default_rng(0))
    box = np.zeros_like(clean, bool)
    box[8:16, 10:20] = True
    grown = box.copy()
    grown[7:17, 10:20] = True
    grown[8:16, 9:21] = True
    inner = np.zeros_like(box)
    inner[9:15, 11:19] = True
    box_edge = grown & ~inner  # both sides of the box's outline, 4-adjacent
    rim = np.zeros_like(box)
    rim[:20, 27:29] = True  # the wall's last column and the first without a return
    rim[20:, 27] = True  # the ramp's end (12 m) against no return: a step of 8 m
    rim[20:, 28] = True
    rim[19:21, :28] = True  # the wall's foot against the ramp: a real step
    changed = out != reading
    assert not changed[~(box_edge | rim)].any()
    assert not changed[21:, :27].any()  # the slanted surface, its image border included
    dropped, flying = box_edge & (out == 0), box_edge & (out > 0)
    assert (dropped | flying).sum() == box_edge.sum() and np.all(changed[box_edge])
    assert 0.3 < dropped.sum() / box_edge.sum() < 0.7
    assert np.all((out[flying] >= 2.0) & (out[flying] <= 5.0))
    # Next to no return, a flying pixel mixes with the far plane (or reads no return).
    far_side = out[rim[:, :] & (clean == 0)]
    assert np.all((far_side == 0) | ((far_side >= 5.0) & (far_side < 20.0))) and np.any(far_side > 0)


def test_depth_edges_in_the_environment_come_from_their_own_stream():
    def frame(**knobs):
        env = HuntEnv("HuntForest-v0", noise_scale=0.0, **knobs)
        try:
            return env.reset(seed=2)[0]["depth"]
        finally:
            env.close()

    clean, edged, again = frame(), frame(depth_edge_rate=0.5), frame(depth_edge_rate=0.5)
    np.testing.assert_array_equal(edged, again)
    changed = clean != edged
    assert 0 < changed.mean() < 0.2
    assert np.all((edged[changed] == 0) | (edged[changed] > 0.3))


def test_camera_mount_error_is_drawn_with_the_plant_and_never_published():
    c = 0.05
    env = HuntEnv("HuntForest-v0", noise_scale=0.0, camera_mismatch=c, mass_mismatch=0.1)
    plain = HuntEnv("HuntForest-v0", noise_scale=0.0, mass_mismatch=0.1)
    try:
        rot = [env.reset(seed=s)[1]["realism"]["camera_rotation"] for s in range(10)]
        assert all(max(abs(a) for a in r) <= c for r in rot) and len(set(rot)) == 10
        assert np.ptp(np.array(rot)) > c  # spread over the range
        obs, info = env.reset(seed=4)
        obs_plain, info_plain = plain.reset(seed=4)
        # The mass draw does not depend on the camera's, drawn after it.
        assert info["realism"]["mass"] == info_plain["realism"]["mass"]
        assert info_plain["realism"]["camera_rotation"] == (0.0, 0.0, 0.0)
        assert env.published.camera == plain.published.camera
        np.testing.assert_array_equal(env.published.camera.R_BC, plain.published.camera.R_BC)
        # The frame is rendered from the turned mount: the same scene, another image.
        assert env.scene.obstacles == plain.scene.obstacles
        assert np.mean(obs["depth"] != obs_plain["depth"]) > 0.05
        R = Rotation.from_rotvec(info["realism"]["camera_rotation"]).as_matrix()
        st = env.world.state()
        p_WC, R_WC = env._camera_pose(env.camera, env._truth(st, np.zeros(3)))
        np.testing.assert_allclose(R_WC, st.R_WB @ R @ env.camera.R_BC, atol=1e-12)
    finally:
        env.close()
        plain.close()
