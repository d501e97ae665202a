"""The curriculum: per-episode and sticky task overrides of HuntEnv (tree count, command
observation, checks), CurriculumConfig's checks, the callback's promotions, demotions,
CSV and env_method calls on a stub VecEnv, and a short ``train.ppo --curriculum`` run."""

from __future__ import annotations

import csv
import json
import os
import zipfile
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from hunt_env.env import HuntEnv
from hunt_env.scenes.forest import ForestConfig
from hunt_env.tasks import TASKS
from train.curriculum import DEFAULT_LEVELS, CurriculumCallback, CurriculumConfig

_FOREST = ForestConfig()
#: Ground area of the default forest [m^2] (80 m x 34 m).
_AREA = (_FOREST.x_range[1] - _FOREST.x_range[0]) * 2 * _FOREST.half_width


def _trunks(env) -> int:
    return sum(o.kind == "cylinder" for o in env.scene.obstacles)


def _speed(obs) -> float:
    return float(obs["command"][1])  # [altitude, speed, d_xy, d_z]


# --------------------------------------------------------------------------- HuntEnv
@pytest.fixture
def forest():
    env = HuntEnv("HuntForest-v0", depth=False, noise_scale=0.0)
    yield env
    env.close()


def test_reset_options_set_this_episode_only(forest):
    obs, _ = forest.reset(seed=7)
    default_trunks = _trunks(forest)
    assert _speed(obs) == 2.0 and abs(default_trunks / (_FOREST.density * _AREA) - 1) < 0.2

    obs, _ = forest.reset(seed=7, options={"speed": 3.0, "density": 0.02})
    assert _speed(obs) == 3.0
    assert abs(_trunks(forest) / (0.02 * _AREA) - 1) < 0.2  # ~54 trunks instead of ~222
    assert forest.spec_task.speed == forest.task.spec.speed == forest.published.task.speed == 3.0
    assert forest.spec_task.scene_options == {"density": 0.02}

    obs, _ = forest.reset(seed=7)  # back to the task made, the very same scene
    assert _speed(obs) == 2.0 and _trunks(forest) == default_trunks
    assert forest.spec_task == TASKS["HuntForest-v0"]


def test_an_overridden_episode_leaves_the_next_one_bit_for_bit(forest):
    fresh = HuntEnv("HuntForest-v0", depth=False, noise_scale=0.0)
    try:
        forest.reset(seed=3, options={"speed": 4.0, "density": 0.13})
        a, _ = forest.reset(seed=11)
        b, _ = fresh.reset(seed=11)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        assert forest.scene.obstacles == fresh.scene.obstacles
    finally:
        fresh.close()


def test_set_curriculum_is_sticky_from_the_next_reset(forest):
    obs, _ = forest.reset(seed=5)
    spec = forest.set_curriculum(speed=1.0, density=0.13)
    assert (spec.speed, spec.scene_options["density"]) == (1.0, 0.13)
    assert forest.spec_task.speed == 2.0  # the episode in flight keeps its task
    for seed in (5, 6):
        obs, _ = forest.reset(seed=seed)
        assert _speed(obs) == 1.0 and abs(_trunks(forest) / (0.13 * _AREA) - 1) < 0.2  # ~354 trunks
    obs, _ = forest.reset(seed=5, options={"speed": 2.5})  # an option overrides it for one episode
    assert _speed(obs) == 2.5 and forest.spec_task.scene_options["density"] == 0.13
    forest.set_curriculum()  # None: the values the environment was made with
    obs, _ = forest.reset(seed=5)
    assert _speed(obs) == 2.0 and forest.spec_task == TASKS["HuntForest-v0"]


def test_set_curriculum_none_restores_the_constructor_keywords():
    env = HuntEnv("HuntForest-v0", depth=False, speed=3.5, density=0.05)
    try:
        env.set_curriculum(speed=1.0)
        obs, _ = env.reset(seed=1)
        assert _speed(obs) == 1.0 and env.spec_task.scene_options["density"] == 0.05
        env.set_curriculum()
        obs, _ = env.reset(seed=1)
        assert _speed(obs) == 3.5
    finally:
        env.close()


@pytest.mark.parametrize(
    "options, match",
    [
        ({"speed": -1}, r"^speed must be in \[0.1, 20.0\] m/s, got -1$"),
        ({"speed": "fast"}, r"^speed must be in \[0.1, 20.0\] m/s, got 'fast'$"),
        ({"density": 2.0}, r"^density must be in \[0.001, 1.0\], got 2.0$"),
        ({"sped": 1.0}, r"^unknown reset option\(s\) \['sped'\]; supported: \['density', 'scene', 'speed'\]$"),
    ],
)
def test_bad_reset_options_name_the_value(forest, options, match):
    with pytest.raises(ValueError, match=match):
        forest.reset(seed=0, options=options)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"speed": 25.0}, r"^speed must be in \[0.1, 20.0\] m/s, got 25.0$"),
        ({"density": 0.0}, r"^density must be in \[0.001, 1.0\], got 0.0$"),
        ({"density": float("nan")}, r"^density must be in \[0.001, 1.0\], got nan$"),
    ],
)
def test_bad_set_curriculum_names_the_value_and_changes_nothing(forest, kwargs, match):
    with pytest.raises(ValueError, match=match):
        forest.set_curriculum(**kwargs)
    obs, _ = forest.reset(seed=0)
    assert _speed(obs) == 2.0 and forest.spec_task == TASKS["HuntForest-v0"]


def test_density_refused_on_a_non_forest_task_and_a_hand_made_scene(forest):
    from tests.conftest import open_scene

    urban = HuntEnv("HuntUrban-v0", depth=False)
    try:
        with pytest.raises(ValueError, match=r"^density applies to forest tasks only, HuntUrban-v0 has a urban scene$"):
            urban.set_curriculum(density=0.05)
        with pytest.raises(ValueError, match="density applies to forest tasks only"):
            urban.reset(seed=0, options={"density": 0.05})
        obs, _ = urban.reset(seed=0, options={"speed": 7.0})  # speed applies to any task
        assert _speed(obs) == 7.0
    finally:
        urban.close()
    with pytest.raises(ValueError, match="cannot apply to a hand-made 'scene'"):
        forest.reset(seed=0, options={"scene": open_scene(), "density": 0.05})
    obs, _ = forest.reset(seed=0, options={"scene": open_scene(), "speed": 1.5})
    assert _speed(obs) == 1.5 and len(forest.scene.obstacles) == 0


# --------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"levels": ()}, "at least one"),
        ({"levels": ((0.02, 1.0), (0.05, 30.0))}, r"levels\[1\]: speed must be in \[0.1, 20.0\] m/s, got 30.0"),
        ({"levels": ((0.5, 1.0),)}, r"levels\[0\]: density must be in \[0.01, 0.25\], got 0.5"),
        ({"levels": ((0.05, 1.0), (0.02, 2.0))}, "easy to hard"),
        ({"levels": ((0.05, 2.0), (0.05, 1.0))}, "easy to hard"),
        ({"levels": ((0.05, 1.0), (0.05, 1.0))}, "easy to hard"),
        ({"levels": ((None, 1.0), (0.05, 2.0))}, "every level or on none"),
        ({"levels": ((0.05,),)}, r"levels\[0\] must be a \(density, speed\) pair"),
        ({"promote": 0.3, "demote": 0.3}, r"demote \(0.3\) must be below promote \(0.3\)"),
        ({"promote": 1.5}, r"promote must be in \[0.0, 1.0\], got 1.5"),
        ({"window": 0}, "window must be >= 1, got 0"),
        ({"start_level": 5}, r"start_level must be in \[0, 4\], got 5"),
    ],
)
def test_bad_config_names_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CurriculumConfig(**kwargs)


def test_default_levels_and_speeds_only():
    c = CurriculumConfig()
    assert c.levels == DEFAULT_LEVELS and c.levels[0] == (0.02, 1.0) and c.levels[-1] == (0.13, 4.0)
    assert (c.promote, c.demote, c.window, c.uses_density) == (0.7, 0.3, 50, True)
    s = CurriculumConfig(start_level=3).speeds_only()
    assert s.levels == ((None, 1.0), (None, 1.5), (None, 2.0), (None, 3.0), (None, 4.0))
    assert s.start_level == 3 and not s.uses_density


# --------------------------------------------------------------------------- callback
class _StubTask(gym.Env):
    """No physics: spaces, a task spec, and a record of ``set_curriculum`` calls."""

    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, task: str):
        self.spec_task = TASKS[task]
        self.calls: list[dict] = []

    def set_curriculum(self, speed=None, density=None):
        self.calls.append({"speed": speed, "density": density})

    def reset(self, *, seed=None, options=None):
        return np.zeros(2, np.float32), {}

    def step(self, action):  # pragma: no cover - the tests script the callback's locals
        raise RuntimeError("stub")


def _driven(tmp_path, task="HuntForest-v0", between=False, **config):
    """A callback on VecNormalize(DummyVecEnv(2 stubs)), started as SB3's learn starts it
    (``between``: levels_between_rollouts)."""
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: _StubTask(task)] * 2))
    model = SimpleNamespace(num_timesteps=0, logger=Logger(None, []), get_env=lambda: venv)
    cb = CurriculumCallback(
        CurriculumConfig(window=4, **config), csv_path=str(tmp_path / "curriculum.csv"), levels_between_rollouts=between
    )
    cb.init_callback(model)
    cb.on_training_start({}, {})
    return cb, venv, model


def _finish(cb, model, terminations: list[str | None]) -> None:
    """One vector step in which env ``i`` finishes with ``terminations[i]`` (None: still flying)."""
    model.num_timesteps += len(terminations)
    dones = np.array([t is not None for t in terminations])
    cb.update_locals({"dones": dones, "infos": [{"termination": t} for t in terminations]})
    cb.on_step()


def _calls(venv) -> list[list[dict]]:
    return venv.get_attr("calls")


def test_callback_promotes_after_a_window_of_successes_and_demotes_after_failures(tmp_path):
    cb, venv, model = _driven(tmp_path)
    # the start level reached every env through VecNormalize (the episodes in flight began before it)
    assert _calls(venv) == [[{"speed": 1.0, "density": 0.02}]] * 2
    _finish(cb, model, ["timeout", "collision"])  # in flight at the start: not counted
    assert len(cb.window) == 0
    _finish(cb, model, ["success", "success"])
    _finish(cb, model, ["success", None])
    assert cb.level == 0 and list(cb.window) == [True, True, True]
    _finish(cb, model, ["timeout", "success"])  # 3 of 4: 0.75 >= 0.7; env 1's flew level 0: dropped
    assert (cb.level, cb.density, cb.speed, len(cb.window)) == (1, 0.05, 1.5, 0)
    assert _calls(venv)[0][-1] == _calls(venv)[1][-1] == {"speed": 1.5, "density": 0.05}

    _finish(cb, model, ["success", "success"])  # began at level 0: left out
    assert len(cb.window) == 0
    _finish(cb, model, ["collision", "timeout"])
    _finish(cb, model, ["success", "floor"])  # 1 of 4: 0.25 < 0.3
    assert (cb.level, cb.density, cb.speed) == (0, 0.02, 1.0)
    assert _calls(venv)[0][-1] == {"speed": 1.0, "density": 0.02} and len(_calls(venv)[0]) == 3

    _finish(cb, model, ["timeout", "timeout"])  # in flight
    _finish(cb, model, ["timeout", "timeout"])
    _finish(cb, model, ["timeout", "timeout"])  # 0 of 4 at level 0: nowhere lower
    assert cb.level == 0 and len(cb.window) == 4 and cb.changes == 2

    cb.on_rollout_end()
    logged = cb.logger.name_to_value
    assert (logged["curriculum/level"], logged["curriculum/density"], logged["curriculum/speed"]) == (0, 0.02, 1.0)
    assert (logged["curriculum/window_success"], logged["curriculum/window_episodes"]) == (0.0, 4)
    with open(tmp_path / "curriculum.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows == [
        ["timesteps", "level", "density", "speed", "success"],
        ["0", "0", "0.02", "1", ""],
        ["8", "1", "0.05", "1.5", "0.750"],
        ["14", "0", "0.02", "1", "0.250"],
    ]
    assert cb.state() == {
        "level": 0,
        "density": 0.02,
        "speed": 1.0,
        "levels": [list(lv) for lv in DEFAULT_LEVELS],
        "changes": 2,
        "window_episodes": 4,
        "window_success": 0.0,
    }


def test_levels_between_rollouts_leave_out_the_rest_of_the_rollout(tmp_path):
    """With rollouts replayed after they were flown (train.rollouts.WorkerPPO), a level
    reaches the environments at the next rollout: after a promotion the rollout's later
    episodes and those in flight at its end count for no level; the next ones do."""
    cb, venv, model = _driven(tmp_path, between=True)
    _finish(cb, model, ["timeout", "timeout"])  # in flight at the start
    _finish(cb, model, ["success", "success"])
    _finish(cb, model, ["success", "success"])  # 4 of 4: up
    assert cb.level == 1 and len(cb.window) == 0
    _finish(cb, model, ["collision", "collision"])  # the same rollout: flown at level 0
    _finish(cb, model, ["collision", None])
    assert len(cb.window) == 0 and cb.level == 1
    cb.on_rollout_end()
    _finish(cb, model, ["success", "success"])  # in flight at the rollout's end: level 0
    _finish(cb, model, ["timeout", None])  # env 0 began in the new rollout: counted
    assert list(cb.window) == [False] and cb.level == 1
    _finish(cb, model, [None, "success"])  # env 1's in-flight episode ended above; this one counts
    assert list(cb.window) == [False, True]


def test_callback_stays_at_the_top_level_and_skips_a_set_level(tmp_path):
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: _StubTask("HuntTraverse-v0")] * 2)
    cb = CurriculumCallback(CurriculumConfig(window=2, start_level=4))
    cb.apply(venv, episodes_in_flight=False)  # as train.ppo does before learn's first reset
    model = SimpleNamespace(num_timesteps=0, logger=Logger(None, []), get_env=lambda: venv)
    cb.init_callback(model)
    cb.on_training_start({}, {})
    assert _calls(venv) == [[{"speed": 4.0, "density": 0.13}]] * 2  # not set twice
    _finish(cb, model, ["success", "success"])  # counted: they began at the level set
    _finish(cb, model, ["success", "success"])
    assert cb.level == 4 and cb.changes == 0 and list(cb.window) == [True, True]


def test_callback_refuses_density_levels_on_a_non_forest_task(tmp_path):
    with pytest.raises(ValueError, match=r"environment 0 \(HuntUrban-v0\) has a urban scene.*speeds_only"):
        _driven(tmp_path, task="HuntUrban-v0")
    cb, venv, model = _driven(tmp_path, task="HuntUrban-v0", levels=((None, 3.0), (None, 6.0)))
    assert _calls(venv) == [[{"speed": 3.0, "density": None}]] * 2
    cb.on_rollout_end()
    assert "curriculum/density" not in cb.logger.name_to_value


def test_resume_continues_at_the_checkpoints_level(tmp_path):
    from train.ppo import Args, _curriculum

    args = Args(curriculum=True, out=str(tmp_path))
    probe = SimpleNamespace(unwrapped=SimpleNamespace(spec_task=TASKS["HuntForest-v0"]))
    saved = {"train": {"curriculum": {"level": 3, "levels": [list(lv) for lv in DEFAULT_LEVELS]}}}
    cb = _curriculum(args, probe, saved)
    assert (cb.level, cb.density, cb.speed, cb.csv_path) == (3, 0.105, 3.0, str(tmp_path / "curriculum.csv"))
    saved["train"]["curriculum"]["levels"] = [[None, 1.0]]
    with pytest.raises(SystemExit, match="curriculum levels"):
        _curriculum(args, probe, saved)
    probe.unwrapped.spec_task = TASKS["HuntCanopy-v0"]
    assert _curriculum(args, probe, None).config.levels[0] == (None, 1.0)  # speed only without a forest


def test_curriculum_levels_from_the_command_line(tmp_path):
    """--curriculum-levels gives the callback its density:speed levels, checked as the
    config checks them, and is refused without --curriculum or in another form."""
    from train.ppo import Args, _curriculum, curriculum_levels

    assert curriculum_levels(("0.02:2", "0.08:2", "0.132:2.5")) == ((0.02, 2.0), (0.08, 2.0), (0.132, 2.5))
    args = Args(curriculum=True, curriculum_levels=("0.02:2", "0.132:2"), out=str(tmp_path))
    probe = SimpleNamespace(unwrapped=SimpleNamespace(spec_task=TASKS["HuntTraverse-v0"]))
    cb = _curriculum(args, probe, None)
    assert cb.config.levels == ((0.02, 2.0), (0.132, 2.0)) and (cb.density, cb.speed) == (0.02, 2.0)
    with pytest.raises(ValueError, match="needs --curriculum"):
        Args(curriculum_levels=("0.02:2",))
    with pytest.raises(ValueError, match="'0.02' is not density:speed"):
        Args(curriculum=True, curriculum_levels=("0.02",))
    with pytest.raises(ValueError, match="'a:2' is not density:speed"):
        Args(curriculum=True, curriculum_levels=("a:2",))
    with pytest.raises(ValueError, match="easy to hard"):
        Args(curriculum=True, curriculum_levels=("0.08:2", "0.02:2"))


def test_curriculum_demotion_threshold_from_the_command_line(tmp_path):
    """--curriculum-demote sets the callback's demotion threshold (0: never down) and is
    checked as CurriculumConfig checks it, before any environment starts."""
    from train.ppo import Args, _curriculum

    probe = SimpleNamespace(unwrapped=SimpleNamespace(spec_task=TASKS["HuntTraverse-v0"]))
    assert _curriculum(Args(curriculum=True, out=str(tmp_path)), probe, None).config.demote == 0.3
    never = _curriculum(Args(curriculum=True, curriculum_demote=0.0, out=str(tmp_path)), probe, None)
    assert never.config.demote == 0.0
    with pytest.raises(ValueError, match="--curriculum-demote: .*demote"):
        Args(curriculum=True, curriculum_demote=0.8)


def test_curriculum_promotion_threshold_from_the_command_line(tmp_path):
    """--curriculum-promote sets the callback's promotion threshold, checked against the
    demotion threshold before any environment starts."""
    from train.ppo import Args, _curriculum

    probe = SimpleNamespace(unwrapped=SimpleNamespace(spec_task=TASKS["HuntForest-v0"]))
    assert _curriculum(Args(curriculum=True, out=str(tmp_path)), probe, None).config.promote == 0.7
    args = Args(curriculum=True, curriculum_promote=0.4, curriculum_demote=0.0, out=str(tmp_path))
    low = _curriculum(args, probe, None)
    assert (low.config.promote, low.config.demote) == (0.4, 0.0)
    with pytest.raises(ValueError, match=r"--curriculum-promote.*demote \(0.3\) must be below promote \(0.2\)"):
        Args(curriculum=True, curriculum_promote=0.2)
    with pytest.raises(ValueError, match="--curriculum-promote.*promote"):
        Args(curriculum=True, curriculum_promote=1.5)


# --------------------------------------------------------------------------- train.ppo
def test_ppo_curriculum_run_records_its_level(tmp_path):
    from train.ppo import main

    argv = [
        "--env", "HuntForest-v0", "--action-type", "ctbr",
        "--env-kwargs", json.dumps({"time_limit": 1, "depth": False}),
        "--n-steps", "64", "--batch-size", "64", "--n-epochs", "1", "--checkpoint-freq", "0", "--n-envs", "1",
        "--total-timesteps", "128", "--no-progress-bar", "--no-tensorboard", "--out", str(tmp_path),
        "--curriculum", "--curriculum-window", "2",
    ]  # fmt: skip
    result = main(argv)
    assert result["curriculum"]["level"] == 0 and result["curriculum"]["speed"] == 1.0
    assert json.load(open(tmp_path / "result.json"))["curriculum"]["density"] == 0.02
    assert json.load(open(tmp_path / "config.json"))["curriculum"] is True
    with open(tmp_path / "curriculum.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[:2] == [["timesteps", "level", "density", "speed", "success"], ["0", "0", "0.02", "1", ""]]
    with zipfile.ZipFile(tmp_path / "model.zip") as z:
        meta = json.loads(z.read("hunt_gym.json"))
    assert meta["train"]["curriculum"]["level"] == 0
    assert os.path.exists(tmp_path / "episodes.csv")
