"""train.distill, the data step: the dataset format round-trips (and an interrupted write
leaves nothing), the expert's episodes land in it with their seeds and speeds, training
never draws a test seed, and ``--method bc|dagger`` stops naming ``train.student``."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from train.common import TrainSeeds, write_policy_zip
from train.distill import Args, _episodes_from_arrays, episode_kwargs, load_dataset, main, save_dataset


def test_dataset_round_trips(tmp_path):
    eps = [
        {
            "obs": np.full((3, 5), k, np.float32),
            "actions": np.full((3, 4), -k, np.float32),
            "expert_acted": np.ones(3, np.uint8),
            "seed": 10 + k,
            "round": k,
            "beta": 1.0,
            "return": 1.5,
            "success": k == 0,
            "termination": "timeout",
            "steps": 3,
            "rewards": np.array([0.25, -0.5, 1.75]) + k,
            "final_obs": np.full(5, 10.0 + k),
        }
        for k in range(2)
    ]
    path = str(tmp_path / "d.npz")
    save_dataset(path, eps, {"env_id": "HuntForest-v0", "action_type": "ctbr"})
    arrays, meta = load_dataset(path)
    assert arrays["rewards"].dtype == np.float32 and arrays["ep_final_obs"].dtype == np.float32
    np.testing.assert_array_equal(arrays["rewards"], [0.25, -0.5, 1.75, 1.25, 0.5, 2.75])
    np.testing.assert_array_equal(arrays["ep_final_obs"], [[10.0] * 5, [11.0] * 5])
    back = _episodes_from_arrays(arrays)
    np.testing.assert_array_equal(back[1]["rewards"], [1.25, 0.5, 2.75])
    np.testing.assert_array_equal(back[1]["final_obs"], [11.0] * 5)
    with pytest.raises(ValueError, match="episode seed 11: 2 rewards for 3 steps"):
        save_dataset(str(tmp_path / "bad.npz"), [eps[0], {**eps[1], "rewards": np.zeros(2)}], meta)
    assert meta["format"] == "hunt-gym-dataset/1" and meta["env_id"] == "HuntForest-v0"
    assert arrays["obs"].shape == (6, 5) and arrays["obs"].dtype == np.float32
    np.testing.assert_array_equal(arrays["episode"], [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(arrays["step"], [0, 1, 2, 0, 1, 2])
    np.testing.assert_array_equal(arrays["ep_seed"], [10, 11])
    assert list(arrays["ep_termination"]) == ["timeout", "timeout"]
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".")]  # no temp files left


def test_collect_writes_the_experts_episodes(tiny_expert_dataset):
    """Two 2 s expert episodes (the shared fixture): train seeds 0 and 1, round 0, the
    expert flying every step, ctbr labels and velocity labels of its plan on every row."""
    arrays, meta = load_dataset(tiny_expert_dataset)
    assert meta["env_id"] == "HuntForest-v0" and meta["action_type"] == "ctbr" and meta["expert"] == "hunt"
    assert meta["obs_dim"] == 218 and meta["depth_grid"] == [12, 16]
    np.testing.assert_array_equal(arrays["ep_seed"], [0, 1])
    np.testing.assert_array_equal(arrays["ep_round"], [0, 0])
    np.testing.assert_array_equal(arrays["ep_beta"], [1.0, 1.0])
    n = len(arrays["obs"])
    assert n == np.bincount(arrays["episode"]).sum() and 150 < n <= 2 * 100  # 2 s at 50 Hz each, at most
    assert arrays["obs"].shape == (n, 218) and arrays["actions"].shape == (n, 4)
    assert arrays["velocity_actions"].shape == (n, 4) and np.all(np.isfinite(arrays["velocity_actions"]))
    assert np.all(arrays["expert_acted"] == 1) and np.all(np.abs(arrays["actions"]) <= 1.0)
    assert np.all(np.isnan(arrays["ep_speed"]))  # no --speed-range: the task's own speed
    # The env's per-step rewards, summing to each episode's return, and the observation after the last step.
    assert arrays["rewards"].shape == (n,) and arrays["rewards"].dtype == np.float32
    sums = np.bincount(arrays["episode"], weights=arrays["rewards"].astype(np.float64))
    np.testing.assert_allclose(sums, arrays["ep_return"], rtol=1e-5, atol=1e-5)
    assert arrays["ep_final_obs"].shape == (2, 218) and np.all(np.isfinite(arrays["ep_final_obs"]))
    assert not np.array_equal(arrays["ep_final_obs"][0], arrays["obs"][arrays["episode"] == 0][-1])  # one step on


def test_speed_range_draws_a_seeded_speed_for_a_share_of_the_episodes():
    kwargs = {"action_type": "ctbr"}
    assert episode_kwargs(kwargs, 7) == kwargs
    drawn = [episode_kwargs(kwargs, s, (2.0, 8.0), 0.5).get("speed") for s in range(200)]
    speeds = [v for v in drawn if v is not None]
    assert 70 < len(speeds) < 130 and all(2.0 <= v <= 8.0 for v in speeds)
    assert drawn == [episode_kwargs(kwargs, s, (2.0, 8.0), 0.5).get("speed") for s in range(200)]  # seeded
    assert all(episode_kwargs(kwargs, s, (2.0, 8.0), 1.0) == kwargs for s in range(20))


def test_args_validation_is_a_usage_error():
    with pytest.raises(ValueError, match="method"):
        Args(method="gail")
    with pytest.raises(ValueError, match="action-type"):
        Args(action_type="rpm")
    with pytest.raises(ValueError, match="--episodes"):
        Args(episodes=0)


@pytest.mark.parametrize("method", ["bc", "dagger"])
def test_the_student_methods_name_the_commands_that_replace_them(method, tmp_path):
    """``--method bc|dagger`` with the training options that went with it stops before
    anything is written, naming the collect and train.student commands."""
    argv = ["--method", method, "--env", "HuntTraverse-v0", "--action-type", "ctbr", "--episodes", "20",
            "--epochs", "60", "--dagger-rounds", "3", "--out", str(tmp_path)]  # fmt: skip
    with pytest.raises(SystemExit) as stop:
        main(argv)
    message = str(stop.value.code)
    assert "python -m train.distill --method collect --env HuntTraverse-v0 --action-type ctbr --episodes 20" in message
    student = "python -m train.student --data runs/data/expert_traverse_data.npz --arch mlp --action-type ctbr"
    assert f"{student} --method {method}" in message
    assert os.listdir(tmp_path) == []
    with pytest.raises(ValueError, match=f"(?s)--method {method} is gone from train.distill.*python -m train.student"):
        Args(method=method)


def test_the_command_line_says_it_without_a_traceback():
    done = subprocess.run(
        [sys.executable, "-m", "train.distill", "--method=bc", "--epochs", "60"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 1
    assert "python -m train.distill: error: --method bc is gone from train.distill" in done.stderr
    assert "python -m train.student --data runs/data/expert_forest_data.npz" in done.stderr
    assert "Traceback" not in done.stderr


def test_training_refuses_test_seeds():
    import gymnasium as gym

    env = TrainSeeds(gym.make("HuntForest-v0", depth=False), rng_seed=0, caller="test")
    try:
        env.reset()
        assert 0 <= env.last_seed < 1_000_000
        with pytest.raises(ValueError, match="test seeds"):
            env.reset(seed=2_000_001)
    finally:
        env.close()


def _tiny_episodes():
    return [
        {
            "obs": np.zeros((2, 3), np.float32),
            "actions": np.zeros((2, 4), np.float32),
            "expert_acted": np.ones(2, np.uint8),
            "seed": 1,
            "round": 0,
            "beta": 1.0,
            "return": 0.0,
            "success": False,
            "termination": "timeout",
            "steps": 2,
        }
    ]


def test_an_interrupted_dataset_write_leaves_nothing(tmp_path, monkeypatch):
    def half_then_interrupted(f, **arrays):
        f.write(b"half")
        raise RuntimeError("interrupted")

    monkeypatch.setattr(np, "savez_compressed", half_then_interrupted)
    target = tmp_path / "d.npz"
    with pytest.raises(RuntimeError):
        save_dataset(str(target), _tiny_episodes(), {"env_id": "HuntForest-v0"})
    assert not target.exists() and os.listdir(tmp_path) == []


def test_an_interrupted_student_write_leaves_nothing(tmp_path):
    class Interrupted:
        def save(self, f):
            f.write(b"half")
            raise RuntimeError("interrupted")

    target = tmp_path / "s.zip"
    with pytest.raises(RuntimeError):
        write_policy_zip(Interrupted(), str(target), {})
    assert not target.exists() and os.listdir(tmp_path) == []


def test_training_and_evaluation_commands_share_the_task_checks():
    from train import evaluate, ppo

    for cls in (Args, ppo.Args, evaluate.Args):
        with pytest.raises(
            ValueError, match=re.escape("--action-type must be one of ('thrusts', 'ctbr', 'velocity'), got 'rpm'")
        ):
            cls(action_type="rpm")
        with pytest.raises(ValueError, match="not in --env-kwargs"):
            cls(env_kwargs={"action_type": "thrusts"})
        with pytest.raises(ValueError, match="--env must be one of HuntForest-v0"):
            cls(env="HuntJungle-v0")
        assert cls(env="HuntTraverse-v0", env_kwargs={"speed": 4.0}).gym_kwargs == {"speed": 4.0, "action_type": "ctbr"}


def test_collect_writes_its_config_and_history(tiny_expert_dataset):
    out = os.path.dirname(tiny_expert_dataset)
    config = json.load(open(os.path.join(out, "t_config.json")))
    assert config["method"] == "collect" and config["env_kwargs"] == {"time_limit": 2.0} and config["episodes"] == 2
    history = json.load(open(os.path.join(out, "t_history.json")))
    assert history["episodes"] == 2 and history["failed"] == 0 and history["dataset"] == tiny_expert_dataset
    assert history["samples"] == len(load_dataset(tiny_expert_dataset)[0]["obs"])
