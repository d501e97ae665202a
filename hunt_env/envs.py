"""The five registered environments, each documented in Gymnasium's section style."""

from __future__ import annotations

from hunt_env.env import HuntEnv
from hunt_env.tasks import TASKS, SearchTask, TaskSpec, TraverseTask

_SPACES = """
    ## Action Space

    ``Box(-1, 1, (4,), float32)``.  With ``action_type="thrusts"`` (default, the paper's
    input) each entry is a motor's normalised thrust, ``f_i = (a_i + 1) / 2 * f_max`` with
    ``f_max = 11.77 N`` (thrust-to-weight 4, 1.2 kg); motor order front-left, rear-left,
    rear-right, front-right (``hunt_env.vehicle``).  With ``action_type="ctbr"``:
    ``a_0`` is the collective thrust ``(a_0 + 1) / 2 * 4 f_max`` and ``a_1..a_3`` the body
    rates in units of ``max_body_rate = (6, 6, 3) rad/s``, tracked by an onboard rate
    controller at the physics rate.  With ``action_type="velocity"``: ``a_0..a_2`` the
    velocity in the heading frame H (gravity aligned, x along the current heading:
    forward, lateral, vertical) in units of ``(10, 5, 3) m/s`` and ``a_3`` the yaw rate in
    units of 1.5 rad/s, tracked by the published onboard velocity controller
    (``hunt_env.velocity_control``: a proportional velocity loop on the observation's VO
    velocity and attitude, tilt limited to 40 deg, over the rate controller); the zero
    action hovers.  Out-of-range actions are clipped; NaN or infinite entries raise
    ``ValueError`` naming the index.

    ## Observation Space

    ``Dict`` of float32 arrays, only onboard observables (nothing global):

    | key | shape | meaning | min | max |
    |-----|-------|---------|-----|-----|
    | attitude | (4,) | ``q_RB`` [w, x, y, z]; yaw relative to take-off, drifting | -1 | 1 |
    | gyro | (3,) | body rate [rad/s] (noise + bias) | -50 | 50 |
    | accel | (3,) | specific force in B [m/s^2], +g on z at rest | -200 | 200 |
    | altitude | (1,) | barometric altitude [m] (bias + noise) | -20 | 200 |
    | velocity | (3,) | visual-odometry velocity in B [m/s], the last valid estimate | -50 | 50 |
    | velocity_valid | (1,) | 1 on a step with a fresh valid estimate, 0 between frames or on a dropout | 0 | 1 |
    | depth | (H, W) | z-depth [m], 0 = no return; absent with ``depth=False`` | 0 | 20 |
    | detection | (7,) | valid, confidence, u, v, w, h [px of 320x240], depth [m] | 0 | see space |
    | command | (4,) | loiter altitude [m], speed [m/s], standoff d_xy [m], d_z [m] | 0 | 100 |

    Ground truth goes to ``info`` only: ``p_W``, ``v_W``, ``q_W``, ``omega_B``, ``a_W``,
    ``target_p_W``, ``target_v_W``, ``nearest_obstacle`` [m from the body centre to the
    nearest obstacle surface], ``collision``, ``is_success``, ``phase`` (``search`` or
    ``track``), ``termination``, ``target_confidence``, ``motor_thrust``; the reset
    ``info["realism"]`` holds the episode's latencies, command delay and true vehicle
    (mass, thrust_scale, thrust_to_weight, motor time constants up and down,
    rotor_drag_coefficient, body_drag), its wind (mean_wind_W [m/s in W],
    mean_wind_speed, gust_sigma [m/s] and gust_time_constant [s] along and across the
    mean wind and up) and odometry_scale (the VO scale factor).
"""

_ARGS = """
    ## Arguments

    | keyword | type | default | meaning |
    |---------|------|---------|---------|
    | ctrl_freq | float | 50 | control rate [Hz], 10..500 (the paper runs 200) |
    | physics_freq | float | auto | physics rate [Hz], >= 240, a multiple of ctrl_freq (default 250 at 50 Hz) |
    | action_type | str | "thrusts" | "thrusts", "ctbr" or "velocity" |
    | depth | bool | True | render the depth camera (False drops the ``depth`` key) |
    | depth_resolution | (int, int) | (64, 48) | (width 16..320, height 12..240) |
    | depth_rate | float | 30 | depth / odometry / detector rate [Hz], <= ctrl_freq |
    | camera_mount | str | task's | "forward" or "down45" (45 deg down) |
    | noise_scale | float | 1.0 | multiplies every sensor noise, 0..10 (0: clean) |
    | speed, altitude | float | task's | loiter set-points [m/s], [m] |
    | density | float | task's | forest trees per m^2 (forest tasks) |
    | time_limit | float | task's | episode length [s] |
    | hold_time | float | task's | search tasks: seconds within the standoff tolerance to succeed |
    | miss_rate, false_positive_rate | float | 0.05, 0.01 | detector error rates per frame |
    | render_mode | str | None | "rgb_array" (chase view) or "human" (PyBullet GUI) |
    | renderer | str | "tiny" | "tiny" (TinyRenderer) or "egl" |
    | realism | str | "ideal" | "ideal" (no delays, simulated vehicle = published), "field", or a ``RealismParams`` |
    | depth_latency, odometry_latency, detector_latency | float | 0 / 0.04, 0.03, 0.05 | camera streams' age [s] |
    | imu_latency, attitude_latency, barometer_latency | float | 0 / 0.005 each | flight-controller streams' age [s] |
    | command_delay | float | 0 / 0.02 | action to motors [s] (nearest physics step); delays <= 0.5 |
    | mass_mismatch, thrust_mismatch | float | 0 / 0.10, 0.08 | per-episode true mass, thrust per commanded N: +-share |
    | motor_tau_mismatch | float | 0 / 0.25 | true motor time constants, up and down drawn apart: +-share |
    | yaw_torque_mismatch, drag_mismatch | float | 0 / 0.15, 0.20 | true yaw-torque ratio and body drag: +-share |
    | max_wind_speed | float | 0 / 3 | per-episode mean wind, uniform in [0, this] m/s, any direction, <= 15 |
    | gust_intensity | float | 0 / 0.5 | Dryden gusts' horizontal sigma [m/s], <= 5 (MIL-F-8785C low altitude) |
    | barometer_airspeed_coefficient | float | 0 / 0.1 | k: altitude off by -k v_air^2 / (2 g), -1..1 |
    | detector_min_box | float | 0 / 6 | shortest box side detected [px of 320x240] (6 px: a mannequin at ~14 m) |
    | miss_burst_frames, false_positive_burst_frames | float | 0 / 6, 4 | mean burst [frames]; 0: i.i.d. |
    | odometry_frame_average | bool | False / True | VO velocity: the mean over its frame interval |
    | odometry_scale_bias | float | 0 / 0.03 | per-episode VO scale factor: +-share |
    | odometry_dropout_rate_gain | float | 0 / 0.25 | g of the VO dropout p0 (1 + g w^2), w the body rate |
    | odometry_dropout_burst_frames | float | 0 / 4 | mean VO dropout burst [frames]; 0: i.i.d. |
    | imu_noise_density | bool | False / True | IMU white noise as densities: per-sample sigma x sqrt(ctrl_freq / 50) |
    | camera_mismatch | float | 0 / 0.0175 | true camera mount's rotation error, +- per body axis [rad] (1 deg) |
    | depth_edge_rate | float | 0 / 0.5 | share of depth-edge pixels with an artefact: half none, half flying |

    The rows after ``realism`` are the fields of ``hunt_env.realism.RealismParams``, each
    a keyword overriding its preset's value (default column: the "ideal" / "field" value;
    ``gym.make("{env_id}", realism="field", command_delay=0.03)``: the field preset with
    a 30 ms command delay).  The observation at ``t`` holds each
    sensor's reading of the state at ``t - latency`` (interpolated between control steps);
    a camera frame is captured its latency before it is delivered and held until the
    next.  The mismatch factors are drawn uniformly once per episode from the seed;
    ``env.unwrapped.published`` keeps the nominal values.  The wind acts on the vehicle
    only, through the drag on the airspeed, and is never observed; the barometer reads
    its airspeed (k = 0.1: 0.51 m low at 10 m/s).  Misses, false positives and VO
    dropouts keep their per-frame rates (``miss_rate``, ...) as long-run shares and come
    in bursts; the VO dropout probability, g in [s^2/rad^2], doubles at 2 rad/s with
    g = 0.25 and reads ``velocity_valid = 0``.  The camera mount's error is drawn with the
    plant (``info["realism"]["camera_rotation"]``); frames are rendered and detected from
    the true mount.  These effects ignore ``noise_scale``.  The pipeline's timing
    (latencies and command delay, never drawn) is published in
    ``env.unwrapped.published.latencies`` and ``.command_delay``.

    Per episode: ``env.reset(seed=s, options={"speed": 3.0, "density": 0.05})`` (density:
    forest tasks) flies that episode with those set-points; ``env.unwrapped.set_curriculum(
    speed=..., density=...)`` sets them for every later episode (``train.curriculum``).

    ```python
    import gymnasium as gym, hunt_env
    env = gym.make("{env_id}")
    obs, info = env.reset(seed=0)
    ```
"""


_VERSIONS = """
    ## Version History

    * v0: release 1.0, task version 1 (``hunt_env.tasks.TASK_VERSIONS["{env_id}"]``), which
      covers the 0.x history summarised in ``CHANGELOG.md``.  The id stays ``-v0`` for
      release 1.0; a later change of the task's behaviour (scene generation, dynamics,
      sensors, reward, scoring) bumps it to ``-v1`` and is listed here.
"""


def _doc(env_id: str, description: str, rewards: str, start: str, end: str) -> str:
    """The environment's documentation in Gymnasium's sections, its version history last."""
    return (
        f"\n    ## Description\n\n    {description}\n"
        + _SPACES
        + f"\n    ## Rewards\n\n    {rewards}\n"
        + f"\n    ## Starting State\n\n    {start}\n"
        + f"\n    ## Episode End\n\n    {end}\n"
        + _ARGS.replace("{env_id}", env_id)
        + _VERSIONS.replace("{env_id}", env_id)
    )


def _reward_docs() -> tuple[str, str]:
    """The search and the traverse reward, written out from the task classes' weights."""
    t, s = TraverseTask, SearchTask
    step = "Per step, times ``dt / time_limit`` (so that each term's episode total is bounded by its weight)"
    loiter = (
        f"{t.progress_weight:g} clip(v . e_psi0 / speed, -1, 1) - {t.altitude_weight:g} "
        f"min(|z - altitude|, {t.altitude_error_cap:g})"
    )
    effort = f"{t.effort_weight:g} min(|a|^2 / g^2, {t.effort_cap:g})"

    def ends(task) -> str:
        b = task.return_bounds()
        return (
            f"-{task.crash_penalty:g} on a crash (collision, floor, flip, leaving the area), "
            f"+{task.success_bonus:g} on success.\n    Episode returns: crash in [{b['crash'][0]:g}, "
            f"{b['crash'][1]:g}], timeout in [{b['timeout'][0]:g}, {b['timeout'][1]:g}], success in "
            f"[{b['success'][0]:g}, {b['success'][1]:g}]:\n"
            "    every success out-earns every timeout, and every timeout every crash."
        )

    search = (
        f"{step}: while searching, ``{loiter}``;\n    while tracking, "
        f"``{s.progress_weight:g} (1 - {s.standoff_weight:g} min(|e_xy| + |e_z|, {s.standoff_error_cap:g}))`` "
        f"with the standoff errors;\n    minus ``{effort}``.  Once: +{s.acquire_bonus:g} on acquisition, {ends(s)}"
    )
    traverse = f"{step}: ``{loiter} - {effort}``.\n    Once: {ends(t)}"
    return search, traverse


_SEARCH_REWARD, _TRAVERSE_REWARD = _reward_docs()
_CRASH = (
    "Termination: 1. collision with a tree, building, container, target or the ground; "
    "2. flip (tilt > 85 deg);\n    3. leaving the scene bounds or ceiling; 4. success."
    "  Truncation: the time limit."
)
_HOVER_START = "Hovering at (0, 0, {altitude:g} m), heading +x, motors at hover thrust."


def _success_doc(spec: TaskSpec) -> str:
    if spec.target_kind is not None:
        rule = f"{spec.hold_time:g} s cumulated within {spec.standoff_tolerance:g} m of the standoff after acquisition."
    else:
        rule = f"{spec.goal_distance:g} m travelled along +x."
    return f"{_CRASH}\n    Success: {rule} Limit {spec.time_limit:g} s."


class _TaskEnv(HuntEnv):
    """A registered ``Hunt*-v0`` environment: :class:`HuntEnv` with its task fixed.

    A subclass names its id (and, where the default does not say it, its starting state)
    as class keywords; its docstring is the Description section of the documentation
    built here from the task's :class:`~hunt_env.tasks.TaskSpec`.
    """

    env_id: str = ""

    def __init_subclass__(cls, env_id: str, start: str | None = None, **kwargs):
        super().__init_subclass__(**kwargs)
        spec = TASKS[env_id]
        cls.env_id = env_id
        cls.__doc__ = _doc(
            env_id,
            cls.__doc__ or "",
            _SEARCH_REWARD if spec.target_kind is not None else _TRAVERSE_REWARD,
            start or _HOVER_START.format(altitude=spec.altitude),
            _success_doc(spec),
        )

    def __init__(self, **kwargs):
        super().__init__(task=self.env_id, **kwargs)


class HuntForestEnv(
    _TaskEnv,
    env_id="HuntForest-v0",
    start="Hovering at (0, 0, 2 m), heading +x (R's yaw anchor), motors at hover thrust.",
):
    """Forest Search (paper): loiter below canopy at 2 m and 2 m/s with the camera facing
    forward through a Poisson-disk forest (trunks 0.1-0.4 m, ~3.5 m spacing), find a
    mannequin standing 25-40 m ahead and hold a 3 m standoff, 1.1 m above its centre."""


class HuntUrbanEnv(_TaskEnv, env_id="HuntUrban-v0"):
    """Urban Search (paper): loiter at 12 m and 5 m/s over city blocks and a container
    compound with the camera 45 deg down, acquire a stationary car wreckage 35-70 m
    ahead and hold a 10 m horizontal standoff, 10 m above it."""


class HuntPursuitEnv(
    _TaskEnv,
    env_id="HuntPursuit-v0",
    start="Hovering at (0, 0, 12 m), heading +x; the ATV is parked 20-30 m ahead on the\n"
    "    flight street and pulls away from rest after 5 s (``AtvPathConfig.start_delay``).",
):
    """Urban Pursuit (paper): as Urban Search, but the target is a mannequin on an ATV
    that drives an irregular path through the streets at up to 10 m/s; pursue it at
    an 8 m standoff, 9 m above it."""


class HuntTraverseEnv(_TaskEnv, env_id="HuntTraverse-v0"):
    """Dense-forest traversal (paper, Safely Traversing Dense Unknown Forests): no target;
    fly 60 m along the take-off heading at 2 m and 2 m/s through a denser forest
    (~2.75 m spacing) without touching anything."""


class HuntCanopyEnv(_TaskEnv, env_id="HuntCanopy-v0"):
    """Loitering transition flight (paper): no target; fly at 12 m and 4 m/s with the
    camera 45 deg down over a forest canopy that gives way to city blocks, holding
    speed and heading from onboard observables only."""


ENV_CLASSES = {cls.env_id: cls for cls in (HuntForestEnv, HuntUrbanEnv, HuntPursuitEnv, HuntTraverseEnv, HuntCanopyEnv)}
