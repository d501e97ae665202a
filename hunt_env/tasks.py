"""Tasks: per environment id, the commands, the scene, reward, success and termination.

Two task classes cover the five ids.  :class:`SearchTask` (Forest Search, Urban Search,
Urban Pursuit) loiters until the target is acquired and then scores standoff tracking;
:class:`TraverseTask` (dense-forest traversal, canopy-to-city loitering) scores safe
progress to a goal distance along the take-off heading.

Phases (``info["phase"]``): ``"search"`` until the target is acquired (the detector's
noise-free confidence on it reaches ``acquire_confidence``), then ``"track"``.  Traverse
tasks stay in ``"search"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from hunt_env.camera import MOUNTS
from hunt_env.scenes.base import Scene
from hunt_env.validation import check_choice, check_in_range
from hunt_env.vehicle import STANDARD_GRAVITY

__all__ = [
    "TaskSpec",
    "SearchTask",
    "TraverseTask",
    "TASKS",
    "TASK_VERSIONS",
    "task_version",
    "make_task",
    "StepOutcome",
    "SETPOINT_LIMITS",
    "check_setpoint",
]

SCENE_KINDS = ("forest", "urban", "canopy")

#: Accepted ``(min, max, unit)`` of the task set-points, as ``gym.make`` keywords and as
#: :class:`TaskSpec` fields.
SETPOINT_LIMITS = {
    "altitude": (0.5, 50.0, "m"),
    "speed": (0.1, 20.0, "m/s"),
    "time_limit": (1.0, 3600.0, "s"),
    "hold_time": (0.0, 3600.0, "s"),
}


def check_setpoint(name: str, value) -> float:
    """``float(value)`` when it lies in the set-point's :data:`SETPOINT_LIMITS`; a
    ``ValueError`` naming the set-point otherwise."""
    lo, hi, unit = SETPOINT_LIMITS[name]
    return check_in_range(name, value, lo, hi, unit=unit)


@dataclass(frozen=True)
class TaskSpec:
    """Set-points and scoring of one task (paper values where the paper gives them).

    :param name: environment id.
    :param scene: scene generator, one of ``forest``, ``urban``, ``canopy``.
    :param scene_options: keyword overrides of the scene generator's config.
    :param target_kind: ``mannequin``, ``car``, ``mannequin_atv`` or ``None``.
    :param camera_mount: ``forward`` or ``down45``.
    :param altitude: loiter altitude ``p_z^loiter`` [m].
    :param speed: loiter speed ``v^loiter`` [m/s].
    :param standoff_xy: tracking horizontal standoff ``d_xy^track`` [m].
    :param standoff_z: tracking vertical offset ``d_z^track`` above the target centre [m].
    :param time_limit: episode length before truncation [s].
    :param goal_distance: traverse tasks: distance along the take-off heading to succeed [m].
    :param hold_time: search tasks: time within the standoff tolerance to succeed [s].
    :param standoff_tolerance: accepted |horizontal distance - d_xy| and |height - d_z| [m].
    :param acquire_confidence: detector confidence at which the target counts as acquired.
    """

    name: str
    scene: str
    camera_mount: str
    altitude: float
    speed: float
    time_limit: float
    target_kind: str | None = None
    scene_options: dict = field(default_factory=dict)
    standoff_xy: float = 3.0
    standoff_z: float = 1.0
    goal_distance: float = 0.0
    hold_time: float = 3.0
    standoff_tolerance: float = 1.0
    acquire_confidence: float = 0.4

    def __post_init__(self):
        check_choice("TaskSpec.scene", self.scene, SCENE_KINDS)
        check_choice("camera_mount", self.camera_mount, tuple(MOUNTS))
        for name in SETPOINT_LIMITS:
            check_setpoint(name, getattr(self, name))
        if self.standoff_xy <= 0 or self.standoff_tolerance <= 0:
            raise ValueError(
                f"standoff_xy and standoff_tolerance must be > 0, got {self.standoff_xy!r}, {self.standoff_tolerance!r}"
            )

    @property
    def command(self) -> np.ndarray:
        """The ``command`` observation: ``[altitude, speed, standoff_xy, standoff_z]``."""
        return np.array([self.altitude, self.speed, self.standoff_xy, self.standoff_z], dtype=np.float32)


_URBAN_SEARCH = TaskSpec(
    "HuntUrban-v0",
    "urban",
    "down45",
    altitude=12.0,
    speed=5.0,
    time_limit=45.0,
    target_kind="car",
    standoff_xy=10.0,
    standoff_z=10.0,
    hold_time=3.0,
    standoff_tolerance=1.5,
)

#: The registered tasks.  Forest: 2 m and 2 m/s, forward camera (paper, Forest Search);
#: urban: 12 m and 5 m/s, camera 45 deg down (Urban Search / Pursuit); canopy: 12 m and
#: 4 m/s (loitering over canopy into the city).
TASKS = {
    "HuntForest-v0": TaskSpec(
        "HuntForest-v0",
        "forest",
        "forward",
        altitude=2.0,
        speed=2.0,
        time_limit=45.0,
        target_kind="mannequin",
        standoff_xy=3.0,
        standoff_z=1.1,
        hold_time=3.0,
    ),
    "HuntUrban-v0": _URBAN_SEARCH,
    # Urban Pursuit: the urban search's city and loiter, a moving target
    "HuntPursuit-v0": replace(
        _URBAN_SEARCH,
        name="HuntPursuit-v0",
        time_limit=60.0,
        target_kind="mannequin_atv",
        standoff_xy=8.0,
        standoff_z=9.0,
        hold_time=15.0,
        standoff_tolerance=2.0,
    ),
    "HuntTraverse-v0": TaskSpec(
        "HuntTraverse-v0",
        "forest",
        "forward",
        altitude=2.0,
        speed=2.0,
        time_limit=60.0,
        scene_options={"density": 1.0 / 2.75**2},
        goal_distance=60.0,
    ),
    "HuntCanopy-v0": TaskSpec(
        "HuntCanopy-v0",
        "canopy",
        "down45",
        altitude=12.0,
        speed=4.0,
        time_limit=60.0,
        goal_distance=150.0,
    ),
}


#: Behaviour version of each registered task: bumped whenever what decides an episode's
#: outcome changes (scene generation, dynamics, sensors, reward, scoring), so that a
#: board never reuses an episode flown under another behaviour (``eval.provenance``).
#: ``tests/test_task_fingerprints.py`` fails when a task's first steps move without a
#: bump.  The history of each is in ``CHANGELOG.md`` and in the environment's docstring.
TASK_VERSIONS = {
    "HuntForest-v0": 1,
    "HuntUrban-v0": 1,
    "HuntPursuit-v0": 1,
    "HuntTraverse-v0": 1,
    "HuntCanopy-v0": 1,
}
assert set(TASK_VERSIONS) == set(TASKS), "every registered task needs a version"


def task_version(env_id: str) -> int:
    """The behaviour version of the registered task ``env_id`` (:data:`TASK_VERSIONS`)."""
    check_choice("env_id", env_id, tuple(TASK_VERSIONS))
    return TASK_VERSIONS[env_id]


def build_scene(spec: TaskSpec, rng: np.random.Generator) -> Scene:
    """Generate the task's scene from ``rng`` (pure data)."""
    if spec.scene == "forest":
        from hunt_env.scenes.forest import ForestConfig, make_forest

        return make_forest(rng, ForestConfig(**spec.scene_options), target_kind=spec.target_kind)
    if spec.scene == "urban":
        from hunt_env.scenes.urban import UrbanConfig, make_urban

        return make_urban(rng, UrbanConfig(**spec.scene_options), target_kind=spec.target_kind)
    from hunt_env.scenes.canopy import CanopyConfig, make_canopy

    return make_canopy(rng, CanopyConfig(**spec.scene_options))


@dataclass
class StepOutcome:
    reward: float
    terminated: bool
    success: bool
    reason: str | None
    phase: str


#: Bumped whenever the reward changes, so that returns of different rewards are never
#: summarised together (``eval.summary``); 2: bounded shaping and one-off events.
REWARD_VERSION = 2


class _Task:
    """Shared reward terms; subclasses decide phases and success.

    The reward is built so that every success out-earns every timeout and every timeout
    out-earns every crash, whatever the policy does and however long it flies:

    * shaping terms are paid per second of flight as a share of the time limit (each step
      ``weight * term * dt / time_limit``), so that each one's episode total is bounded
      by its weight: the progress (or tracking) term by ``+1`` (flying at the commanded
      speed for the whole time limit), the penalties by their weights;
    * events are one-off: ``+acquire_bonus`` on acquiring the target, ``+success_bonus`` on
      success, ``-crash_penalty`` on a crash (collision, floor, flip, leaving the area);
    * ``crash_penalty`` and ``success_bonus`` each exceed the spread of everything else
      (the highest minus the lowest return of a timeout), :meth:`return_bounds`.
    """

    #: One-off rewards.
    crash_penalty = 10.0
    success_bonus = 10.0
    acquire_bonus = 1.0
    #: Shaping weights (each term's episode total is bounded by its weight).
    progress_weight = 1.0
    effort_weight = 0.02
    effort_cap = 25.0
    #: Loiter: penalty per metre of altitude error, the error capped at ``altitude_error_cap`` [m].
    altitude_weight = 0.3
    altitude_error_cap = 3.0
    #: Tracking: penalty per metre of standoff error, the error capped at ``standoff_error_cap`` [m].
    standoff_weight = 0.3
    standoff_error_cap = 5.0

    def __init__(self, spec: TaskSpec, ctrl_dt: float):
        self.spec = spec
        self.dt = ctrl_dt
        self.share = ctrl_dt / spec.time_limit
        self.phase = "search"

    @classmethod
    def return_bounds(cls) -> dict[str, tuple[float, float]]:
        """``{"crash" | "timeout" | "success": (lowest, highest)}`` episode return, from the
        weights (each shaping term's per-step value bounded, times the ``share``)."""
        per_step_max = cls.progress_weight  # progress (search) or tracking (track): <= weight
        per_step_min = (
            min(
                -cls.progress_weight - cls.altitude_weight * cls.altitude_error_cap,
                cls.progress_weight * (1.0 - cls.standoff_weight * cls.standoff_error_cap),
            )
            - cls.effort_weight * cls.effort_cap
        )
        low, high = per_step_min, per_step_max + cls.acquire_bonus
        return {
            "crash": (low - cls.crash_penalty, high - cls.crash_penalty),
            "timeout": (low, high),
            "success": (low + cls.success_bonus, high + cls.success_bonus),
        }

    def reset(self, scene: Scene, start_yaw: float) -> None:
        self.phase = "search"
        self.heading = np.array([math.cos(start_yaw), math.sin(start_yaw), 0.0])
        self.start = np.asarray(scene.start, dtype=float)
        self.scene = scene

    def _loiter_reward(self, p_W, v_W) -> float:
        s = self.spec
        progress = float(np.clip(v_W @ self.heading / s.speed, -1.0, 1.0))
        altitude = min(abs(p_W[2] - s.altitude), self.altitude_error_cap)
        return self.progress_weight * progress - self.altitude_weight * altitude

    def _effort(self, a_W) -> float:
        return self.effort_weight * min(float(a_W @ a_W) / STANDARD_GRAVITY**2, self.effort_cap)

    def _end(self, reward: float, success: bool) -> StepOutcome:
        if success:
            reward += self.success_bonus
        return StepOutcome(reward, success, success, "success" if success else None, self.phase)

    def crash(self) -> StepOutcome:
        return StepOutcome(-self.crash_penalty, True, False, None, self.phase)


class SearchTask(_Task):
    """Loiter, acquire the target, hold the standoff for ``hold_time`` seconds.

    Reward per step (times ``dt / time_limit``): loiter progress and altitude terms
    while searching; ``1 - standoff_weight * min(|d_xy error| + |d_z error|,
    standoff_error_cap)`` while tracking; minus an effort term.  Once: ``acquire_bonus``
    on acquisition, ``success_bonus`` on success, ``-crash_penalty`` on a crash.
    """

    def reset(self, scene: Scene, start_yaw: float) -> None:
        super().reset(scene, start_yaw)
        self.held = 0.0
        self.acquired_at: float | None = None

    def standoff_errors(self, p_W, target_W) -> tuple[float, float]:
        d = p_W - target_W
        return float(math.hypot(d[0], d[1]) - self.spec.standoff_xy), float(d[2] - self.spec.standoff_z)

    def step(self, t, p_W, v_W, a_W, target_W, target_confidence) -> StepOutcome:
        s = self.spec
        reward = 0.0
        if self.phase == "search" and target_confidence >= s.acquire_confidence:
            self.phase = "track"
            self.acquired_at = t
            reward += self.acquire_bonus
        if self.phase == "search":
            shaping = self._loiter_reward(p_W, v_W)
        else:
            e_xy, e_z = self.standoff_errors(p_W, target_W)
            error = min(abs(e_xy) + abs(e_z), self.standoff_error_cap)
            shaping = self.progress_weight * (1.0 - self.standoff_weight * error)
            if abs(e_xy) <= s.standoff_tolerance and abs(e_z) <= s.standoff_tolerance:
                self.held += self.dt
        reward += (shaping - self._effort(a_W)) * self.share
        return self._end(reward, self.held >= s.hold_time - 1e-9)


class TraverseTask(_Task):
    """Fly ``goal_distance`` metres along the take-off heading without a collision.

    Reward per step (times ``dt / time_limit``): loiter progress and altitude terms,
    minus an effort term.  Once: ``success_bonus`` on success, ``-crash_penalty`` on a
    crash.
    """

    acquire_bonus = 0.0  # nothing to acquire

    def step(self, t, p_W, v_W, a_W, target_W, target_confidence) -> StepOutcome:
        reward = (self._loiter_reward(p_W, v_W) - self._effort(a_W)) * self.share
        travelled = float((p_W - self.start) @ self.heading)
        return self._end(reward, travelled >= self.spec.goal_distance)


def make_task(spec: TaskSpec, ctrl_dt: float):
    return (SearchTask if spec.target_kind is not None else TraverseTask)(spec, ctrl_dt)


def with_overrides(spec: TaskSpec, **kw) -> TaskSpec:
    """A copy of ``spec`` with the non-None keyword overrides applied (validated)."""
    kw = {k: v for k, v in kw.items() if v is not None}
    return replace(spec, **kw) if kw else spec
