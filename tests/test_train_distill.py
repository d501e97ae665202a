"""train.distill: BC drives its loss down on a synthetic dataset, the dataset format
round-trips (and an interrupted write leaves nothing), one tiny DAgger round completes
with expert-shadowed labels, and training never draws a test seed."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

from train.common import TrainSeeds, write_policy_zip
from train.distill import Args, load_dataset, main, make_student, save_dataset, train_bc


def test_bc_drives_the_loss_down_on_a_synthetic_dataset():
    rng = np.random.default_rng(0)
    X = rng.normal(0, 1, (512, 20)).astype(np.float32)
    W = rng.normal(0, 0.4, (20, 4))
    Y = np.tanh(X @ W).astype(np.float32)
    model = make_student(20, (64, 64), (16,), "relu")
    losses = train_bc(model.policy, X, Y, epochs=60, batch_size=64, lr=3e-3, seed=0)
    assert losses[-1] < 0.2 * losses[0], losses
    assert losses[-1] < 0.02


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
        }
        for k in range(2)
    ]
    path = str(tmp_path / "d.npz")
    save_dataset(path, eps, {"env_id": "HuntForest-v0", "action_type": "ctbr"})
    arrays, meta = load_dataset(path)
    assert meta["format"] == "hunt-gym-dataset/1" and meta["env_id"] == "HuntForest-v0"
    assert arrays["obs"].shape == (6, 5) and arrays["obs"].dtype == np.float32
    np.testing.assert_array_equal(arrays["episode"], [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(arrays["step"], [0, 1, 2, 0, 1, 2])
    np.testing.assert_array_equal(arrays["ep_seed"], [10, 11])
    assert list(arrays["ep_termination"]) == ["timeout", "timeout"]
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".")]  # no temp files left


def test_one_dagger_round_completes(tmp_path):
    out = str(tmp_path)
    hist = main(
        [
            "--method", "dagger", "--env", "HuntForest-v0", "--expert", "hunt", "--action-type", "ctbr",
            "--env-kwargs", json.dumps({"time_limit": 2}), "--episodes", "1", "--dagger-rounds", "1",
            "--dagger-episodes", "1", "--epochs", "2", "--dagger-epochs", "1", "--workers", "0",
            "--out", out, "--name", "tiny", "--no-progress",
        ]
    )  # fmt: skip
    assert [r["round"] for r in hist["rounds"]] == [0, 1]
    assert os.path.exists(os.path.join(out, "tiny.zip"))
    cfg = json.load(open(os.path.join(out, "tiny_config.json")))
    assert cfg["method"] == "dagger" and cfg["env_kwargs"] == {"time_limit": 2}
    arrays, meta = load_dataset(os.path.join(out, "tiny_data.npz"))
    assert meta["action_type"] == "ctbr"
    np.testing.assert_array_equal(arrays["ep_round"], [0, 1])
    assert arrays["ep_beta"][1] == pytest.approx(0.5)
    r1 = arrays["episode"] == 1
    # The expert labelled every step of the student's round, and the student acted on some.
    assert r1.sum() > 10 and np.all(np.isfinite(arrays["actions"][r1]))
    assert 0 < arrays["expert_acted"][r1].sum() < r1.sum()
    assert np.all(arrays["ep_seed"] < 1_000_000)  # train suite


def test_args_validation_is_a_usage_error():
    with pytest.raises(ValueError, match="method"):
        Args(method="gail")
    with pytest.raises(ValueError, match="action-type"):
        Args(action_type="rpm")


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


def test_gate_shrinks_with_the_commanded_speed(monkeypatch):
    """--gate-speed-ref: an episode commanded above the reference speed has its gate
    scaled by ref / speed; one at the task's own speed or slower keeps the round's gate."""
    from train import distill

    assert distill.speed_gate(0.6, None, 2.0) == 0.6  # the task's own speed
    assert distill.speed_gate(0.6, 1.5, 2.0) == 0.6
    assert distill.speed_gate(0.6, 8.0, 2.0) == pytest.approx(0.15)
    assert distill.speed_gate(None, 8.0, 2.0) is None and distill.speed_gate(0.6, 8.0, None) == 0.6
    args = distill.Args(method="dagger", env="HuntForest-v0", gate=0.4, gate_growth=1.0, gate_speed_ref=2.0,
                        speed_range=(2.0, 8.0), default_speed_share=0.5, workers=0)  # fmt: skip
    seen = []
    monkeypatch.setattr(distill.Args, "run", lambda self, specs, desc="": seen.extend(specs) or [])
    monkeypatch.setattr(distill, "_dataset_episode", lambda *a: None)
    seeds = list(range(12))
    with pytest.raises(KeyError):  # no records come back from the stub: only the specs matter
        distill.collect(args, seeds, 1, 0.0, "hover")
    gates = {s.seed: s.policy_factory.gate for s in seen}
    speeds = {s.seed: s.env_kwargs.get("speed") for s in seen}
    assert any(v is None for v in speeds.values()) and any(v is not None for v in speeds.values())
    for seed in seeds:
        v = speeds[seed]
        assert gates[seed] == pytest.approx(0.4 if v is None or v <= 2.0 else 0.4 * 2.0 / v)
    with pytest.raises(ValueError, match="--gate-speed-ref"):
        distill.Args(gate=0.4, gate_speed_ref=0.0)
