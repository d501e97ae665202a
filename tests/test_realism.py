"""Field realism (``hunt_env.realism``): sensor latency, command delay, plant mismatch."""

import math

import gymnasium as gym
import numpy as np
import pytest
from conftest import Target, TargetPath, open_scene, wall
from gymnasium.utils.env_checker import check_env

from hunt_env.actions import Thrusts, hover_action
from hunt_env.env import HuntEnv
from hunt_env.frames import quat_from_euler
from hunt_env.realism import FIELD, IDEAL, KNOBS, RealismParams, resolve
from hunt_env.scenes.base import TARGET_KINDS
from hunt_env.vehicle import VehicleParams, motor_lag_step

_MANNEQUIN = TARGET_KINDS["mannequin"]


def _walking_mannequin() -> Target:
    """A mannequin 6 m ahead walking left at 1 m/s (a delayed frame must see it where it was)."""
    z = _MANNEQUIN[2]
    path = TargetPath(np.array([0.0, 10.0]), np.array([[6.0, -1.0, z], [6.0, 9.0, z]]), np.array([0.0, 0.0]))
    return Target("mannequin", path)


def _step_scene():
    return open_scene(altitude=2.0, obstacles=[wall(10.0)], target=_walking_mannequin())


def _teleport(env, dp, rpy, v_W, omega_W):
    """A state step: the vehicle jumps to another pose and velocity, motors unchanged."""
    world = env.unwrapped.world
    st = world.state()
    world.reset_vehicle(st.p_WB + np.asarray(dp), quat_from_euler(*rpy), v_W, omega_W, world.motor_thrust)


def _fly_with_a_state_step(env, steps=12, step_at=5):
    obs, _ = env.reset(seed=0, options={"scene": _step_scene()})
    out = [obs]
    hover = hover_action(env.action_type, env.vehicle)
    for j in range(1, steps + 1):
        if j == step_at:
            _teleport(env, (0.3, 0.2, 0.5), (0.1, -0.05, 0.3), (1.0, 0.5, 0.3), (0.2, -0.1, 0.3))
        obs, _, term, _, _ = env.step(hover)
        assert not term
        out.append(obs)
    return out


@pytest.mark.parametrize(
    "knob, keys",
    [
        ("imu_latency", ("gyro", "accel")),
        ("attitude_latency", ("attitude",)),
        ("barometer_latency", ("altitude",)),
        ("odometry_latency", ("velocity",)),
        ("depth_latency", ("depth",)),
        ("detector_latency", ("detection",)),
    ],
)
def test_a_state_step_reaches_each_delayed_key_after_its_latency(clean_env, knob, keys):
    """40 ms at 50 Hz: the key of the delayed twin is the ideal one two steps later,
    the state step included, and every other key is untouched."""
    kw = dict(ctrl_freq=50.0, depth_rate=50.0, miss_rate=0.0, false_positive_rate=0.0)
    ideal = _fly_with_a_state_step(clean_env(**kw))
    delayed = _fly_with_a_state_step(clean_env(**kw, **{knob: 0.04}))
    lag, step_at = 2, 5
    valid = [o["velocity_valid"][0] == 1.0 for o in ideal]
    for key in keys:
        # the step is real: the ideal key changes at once (velocity: at its next valid frame)
        post = next(j for j in range(step_at, len(ideal)) if key != "velocity" or valid[j])
        assert not np.allclose(ideal[post][key], ideal[step_at - 1][key], atol=1e-3), key
        for j, obs in enumerate(delayed):
            src = max(j - lag, 0)  # before t = 0 the take-off hover
            if key == "velocity" and not (valid[j] and valid[src]):
                continue  # a dropout holds the last value; the dropout draws are shared
            np.testing.assert_allclose(obs[key], ideal[src][key], atol=1e-5, rtol=0, err_msg=f"{key} at step {j}")
        # not before: the two steps after the jump still read the state before it
        for j in (step_at, step_at + 1):
            assert not np.allclose(delayed[j][key], ideal[post][key], atol=1e-3), (key, j)
    for key in set(ideal[0]) - set(keys) - {"velocity", "velocity_valid", "detection"}:
        for j, obs in enumerate(delayed):
            np.testing.assert_allclose(obs[key], ideal[j][key], atol=1e-5, rtol=0, err_msg=f"{key} at step {j}")


@pytest.mark.parametrize("ctrl_freq", [50.0, 200.0])
def test_velocity_lags_a_commanded_climb_by_the_odometry_latency(clean_env, ctrl_freq):
    """30 ms: 1.5 control periods at 50 Hz (interpolated between steps), 6 at 200 Hz."""
    latency = 0.03
    kw = dict(ctrl_freq=ctrl_freq, depth=False, depth_rate=ctrl_freq)
    runs = []
    for env in (clean_env(**kw), clean_env(**kw, odometry_latency=latency)):
        obs, _ = env.reset(seed=0, options={"scene": open_scene(altitude=2.0)})
        climb = hover_action(env.action_type, env.vehicle) + 0.2  # level: the body z axis is up
        run = [obs]
        for _ in range(int(0.3 * ctrl_freq)):
            run.append(env.step(climb)[0])
        runs.append(run)
    ideal, delayed = runs
    steps = latency * ctrl_freq  # the latency in control periods
    n = math.floor(steps + 1e-9)
    w = max(steps - n, 0.0)  # weight of the older of the two bracketing steps
    v_i = np.array([o["velocity"][2] for o in ideal])
    v_d = np.array([o["velocity"][2] for o in delayed])
    ok = np.array([o["velocity_valid"][0] for o in ideal]) == 1.0
    assert v_i[-1] > 0.3  # it did climb
    # the climb starts at t = 0: the delayed velocity moves at the first step after 30 ms
    first_i, first_d = np.argmax(v_i > 1e-6), np.argmax(v_d > 1e-6)
    assert first_i == 1 and first_d == n + 1 and np.all(v_d[: n + 1] == 0.0)
    for j in range(n + 1, len(v_d)):
        if ok[j] and ok[j - n] and ok[j - n - 1]:
            expected = (1.0 - w) * v_i[j - n] + w * v_i[j - n - 1]
            assert v_d[j] == pytest.approx(expected, abs=1e-6), j


@pytest.mark.parametrize("ctrl_freq, delay", [(250.0, 0.02), (50.0, 0.012), (50.0, 0.02)])
def test_command_delay_holds_the_motors_then_applies_the_action(clean_env, ctrl_freq, delay):
    """Hover for 3 steps, then full thrust: the motors follow the full-thrust command
    from ``delay`` after it was given, through the published 30 ms lag."""
    env = clean_env(ctrl_freq=ctrl_freq, command_delay=delay)
    _, info = env.reset(seed=0, options={"scene": open_scene(altitude=3.0)})
    assert info["realism"]["command_delay"] == pytest.approx(delay)
    veh = env.vehicle
    hover = hover_action(env.action_type, veh)
    actions = [hover] * 3 + [np.ones(4, np.float32)] * 8
    thrusts = [env.step(a)[4]["motor_thrust"][0] for a in actions]
    # the expected thrust: commands per physics step, shifted by the delay in physics steps
    dt = 1.0 / env.physics_freq
    shift = int(round(delay / dt))
    issued = [float(Thrusts().to_command(veh, np.asarray(a, np.float64))[0]) for a in actions]
    commands = [veh.hover_thrust] * shift + [f for f in issued for _ in range(env.substeps)]
    f, expected = veh.hover_thrust, []
    for k in range(len(actions) * env.substeps):
        f = motor_lag_step(f, commands[k], dt, veh.motor_time_constant)
        if (k + 1) % env.substeps == 0:
            expected.append(f)
    np.testing.assert_allclose(thrusts, expected, rtol=1e-12)
    # at hover thrust until the command arrives, not a physics step longer
    first_change = next(k for k, f in enumerate(thrusts) if f > veh.hover_thrust + 1e-3)
    assert first_change * env.substeps <= 3 * env.substeps + shift < (first_change + 1) * env.substeps


def test_mismatch_draws_are_seeded_bounded_and_unpublished():
    envs = [HuntEnv("HuntForest-v0", realism="field", depth=False) for _ in range(2)]
    ideal = HuntEnv("HuntForest-v0", depth=False)
    nominal = VehicleParams()
    try:
        env = envs[0]
        draws = [env.reset(seed=s)[1]["realism"] for s in range(20)]
        assert envs[1].reset(seed=3)[1]["realism"] == draws[3]  # reproducible from the seed
        ratios = {
            "mass": [d["mass"] / nominal.mass for d in draws],
            "thrust_scale": [d["thrust_scale"] for d in draws],
            "motor_time_constant_up": [d["motor_time_constant_up"] / 0.03 for d in draws],
            "motor_time_constant_down": [d["motor_time_constant_down"] / 0.03 for d in draws],
            "rotor_drag_coefficient": [d["rotor_drag_coefficient"] / nominal.rotor_drag_coefficient for d in draws],
            "body_drag": [d["body_drag"][0] / nominal.body_drag[0] for d in draws],
        }
        half = {
            "mass": 0.10,
            "thrust_scale": 0.08,
            "motor_time_constant_up": 0.25,
            "motor_time_constant_down": 0.25,
            "rotor_drag_coefficient": 0.15,
            "body_drag": 0.20,
        }
        for name, r in ratios.items():
            r = np.array(r)
            assert np.all(np.abs(r - 1.0) <= half[name] + 1e-12), name
            assert np.ptp(r) > half[name], name  # 20 draws spread over the range
            assert len(set(r)) == 20, name  # every seed draws anew
        for d in draws:
            assert d["thrust_to_weight"] == pytest.approx(4.0 * d["thrust_scale"] * nominal.mass / d["mass"])
            drag = np.array(d["body_drag"]) / nominal.body_drag
            np.testing.assert_allclose(drag, drag[0], rtol=1e-12)  # one factor for the three axes
        # the up and down lags are drawn apart
        assert draws[0]["motor_time_constant_up"] != draws[0]["motor_time_constant_down"]
        # the controllers' view stays nominal; the simulated body is the draw
        env.reset(seed=5)
        assert env.published.vehicle == nominal and env.vehicle == nominal
        assert env.world.plant == env.plant and env.plant.mass == draws[5]["mass"]
        # the same scene and sensor draws as the ideal episode of that seed: the flight
        # controller's streams equal (IMU noise densities are exact at 50 Hz), the altitude
        # up to the barometer's airspeed error at rest in the wind; visual odometry and the
        # detector draw their statistics apart (tests/test_realism_field.py)
        obs_field, _ = env.reset(seed=5)
        obs_ideal, info_ideal = ideal.reset(seed=5)
        assert env.scene.obstacles == ideal.scene.obstacles and env.world.plant != ideal.world.plant
        for key in ("attitude", "gyro", "accel", "command"):
            np.testing.assert_array_equal(obs_field[key], obs_ideal[key], err_msg=key)
        wind = np.array(env.wind.current_W)
        baro_error = -FIELD.barometer_airspeed_coefficient * float(wind @ wind) / (2 * nominal.gravity)
        assert abs(baro_error) > 1e-4
        assert obs_field["altitude"][0] == pytest.approx(obs_ideal["altitude"][0] + baro_error, abs=1e-6)
        assert info_ideal["realism"]["mass"] == nominal.mass and info_ideal["realism"]["thrust_scale"] == 1.0
    finally:
        for e in (*envs, ideal):
            e.close()


def _plant_env(clean_env, seed, **knobs):
    env = clean_env(realism=RealismParams(**knobs))
    _, info = env.reset(seed=seed, options={"scene": open_scene(altitude=10.0)})
    return env, info["realism"]


def test_mass_and_thrust_mismatch_reach_the_physics(clean_env):
    """Nominal hover commands on the drawn vehicle: thrust k f_hover, net acceleration
    ``(4 k f_hover - m g) / m`` (drag removed)."""
    env, draw = _plant_env(clean_env, seed=4, mass_mismatch=0.1, thrust_mismatch=0.08)
    veh = env.vehicle
    assert abs(draw["mass"] / veh.mass - 1) > 0.01 and abs(draw["thrust_scale"] - 1) > 0.01
    hover = hover_action(env.action_type, veh)
    for _ in range(15):  # 0.3 s: ten motor time constants
        _, _, term, _, info = env.step(hover)
    assert not term
    np.testing.assert_allclose(info["motor_thrust"], draw["thrust_scale"] * veh.hover_thrust, rtol=1e-4)
    m, g = draw["mass"], veh.gravity
    expected = (4 * draw["thrust_scale"] * veh.hover_thrust - m * g) / m
    drag = veh.body_drag[2] * info["v_W"][2] / m
    assert info["a_W"][2] + drag == pytest.approx(expected, abs=0.02)
    assert abs(expected) > 0.3  # the nominal hover command does not hold the drawn vehicle


def test_asymmetric_motor_lag_follows_the_drawn_time_constants(clean_env):
    env, draw = _plant_env(clean_env, seed=0, motor_tau_mismatch=0.25)
    up, down = draw["motor_time_constant_up"], draw["motor_time_constant_down"]
    assert abs(up - down) > 0.002
    veh, dt = env.vehicle, 1.0 / env.physics_freq
    f, expected, thrusts = veh.hover_thrust, [], []
    for a, cmd, tau in [(1.0, veh.max_motor_thrust, up)] * 3 + [(-1.0, 0.0, down)] * 3:
        thrusts.append(env.step(np.full(4, a, np.float32))[4]["motor_thrust"])
        for _ in range(env.substeps):
            f = motor_lag_step(f, cmd, dt, tau)
        expected.append(f)
    np.testing.assert_allclose(np.array(thrusts), np.repeat(np.array(expected)[:, None], 4, 1), rtol=1e-12)


def test_yaw_torque_and_drag_mismatch_reach_the_physics(clean_env):
    knobs = dict(yaw_torque_mismatch=0.15, drag_mismatch=0.2)
    env, draw = _plant_env(clean_env, seed=1, **knobs)
    ref, _ = _plant_env(clean_env, seed=1)
    veh = env.vehicle
    kappa = draw["rotor_drag_coefficient"] / veh.rotor_drag_coefficient
    assert abs(kappa - 1) > 0.01 and abs(draw["body_drag"][2] / veh.body_drag[2] - 1) > 0.01
    # differential thrust: the yaw rate (no damping) scales with the yaw-torque ratio
    yaw = hover_action(env.action_type, veh) + np.array([0.05, -0.05, 0.05, -0.05], np.float32)
    for _ in range(10):
        r = env.step(yaw)[4]["omega_B"][2]
        r_ref = ref.step(yaw)[4]["omega_B"][2]
    assert r / r_ref == pytest.approx(kappa, rel=1e-4)
    # free fall with the motors off: -m (a_z + g) / v_z is the drawn vertical drag
    env.reset(seed=1, options={"scene": open_scene(altitude=10.0)})
    infos = [env.step(-np.ones(4, np.float32))[4] for _ in range(20)]
    v_mid = 0.5 * (infos[-1]["v_W"][2] + infos[-2]["v_W"][2])
    d_z = -draw["mass"] * (infos[-1]["a_W"][2] + veh.gravity) / v_mid
    assert d_z == pytest.approx(draw["body_drag"][2], rel=0.01)


def _episode(env, seed=4, n=30):
    rng = np.random.default_rng(9)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(n):
        a = hover_action(env.action_type, env.vehicle) + rng.uniform(-0.1, 0.1, 4).astype(np.float32)
        obs, _, term, trunc, _ = env.step(a)
        out.append(obs)
        if term or trunc:
            break
    return out


def test_field_with_every_knob_at_zero_is_the_ideal_episode():
    zero = {k: 0.0 for k in KNOBS}
    assert resolve("field", **zero) == IDEAL and resolve("ideal") is IDEAL and resolve("field") is FIELD
    assert resolve(FIELD, command_delay=0.03) == RealismParams(**{**FIELD.__dict__, "command_delay": 0.03})
    a, b = (
        HuntEnv("HuntPursuit-v0", action_type="velocity"),
        HuntEnv("HuntPursuit-v0", action_type="velocity", realism="field", **zero),
    )
    try:
        ra, rb = _episode(a), _episode(b)
        assert len(ra) == len(rb)
        for oa, ob in zip(ra, rb):
            for key in oa:
                np.testing.assert_array_equal(oa[key], ob[key], err_msg=key)
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"realism": "feild"}, r"^realism must be one of \('ideal', 'field'\), got 'feild'$"),
        ({"realism": None}, r"^realism must be one of"),
        ({"depth_latency": -0.01}, r"^depth_latency must be in \[0.0, 0.5\] s, got -0.01$"),
        ({"realism": "field", "command_delay": "soon"}, r"^command_delay must be in \[0.0, 0.5\] s, got 'soon'$"),
        ({"imu_latency": float("nan")}, r"^imu_latency must be in"),
        ({"mass_mismatch": 0.9}, r"^mass_mismatch must be in \[0.0, 0.5\], got 0.9$"),
        ({"drag_mismatch": -0.1}, r"^drag_mismatch must be in"),
    ],
)
def test_bad_realism_keywords_name_themselves(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HuntEnv("HuntForest-v0", depth=False, **kwargs)


def test_unknown_realism_knob_is_named():
    with pytest.raises(ValueError, match=r"unknown realism knob\(s\) \['wind'\]"):
        resolve("field", wind=3.0)
    with pytest.raises(ValueError, match="thrust_mismatch"):
        RealismParams(thrust_mismatch=0.6)


def test_an_unknown_environment_keyword_is_named_with_the_knobs():
    with pytest.raises(TypeError, match=r"^HuntForestEnv\(\) got unexpected keyword argument\(s\) \['ctrl_frq'\];"):
        gym.make("HuntForest-v0", realism="field", ctrl_frq=50.0)
    with pytest.raises(TypeError, match=r"\['wind'\]; .*RealismParams: depth_latency, .*, depth_edge_rate$"):
        HuntEnv("HuntForest-v0", depth=False, wind=3.0)


@pytest.mark.parametrize("env_id", ["HuntForest-v0", "HuntPursuit-v0"])
def test_gymnasium_check_env_under_field_realism(env_id):
    env = gym.make(env_id, realism="field")
    try:
        check_env(env.unwrapped, skip_render_check=True)
        assert env.unwrapped.realism == FIELD
    finally:
        env.close()
