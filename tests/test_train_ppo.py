"""train.ppo: a 256-step run completes with its outputs, resume continues the step
count, the saved policy reloads and predicts as SB3 does, and bad checkpoints fail
saying which part is bad."""

from __future__ import annotations

import json
import os

import gymnasium as gym
import numpy as np
import pytest
from conftest import assert_sb3_agrees, tiny_ppo_argv

import hunt_env
from policies.learned import load_learned
from train.ppo import main

COMMON = tiny_ppo_argv("HuntForest-v0", "ctbr", time_limit=2, checkpoint_freq=128, n_envs=None)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("ppo"))
    result = main([*COMMON, "--total-timesteps", "256", "--n-envs", "2", "--out", out])
    return out, result


def test_256_step_run_completes_with_its_outputs(run_dir):
    out, result = run_dir
    assert result["num_timesteps"] == 256
    for name in (
        "model.zip",
        "model_vecnormalize.pkl",
        "config.json",
        "episodes.csv",
        "learning_curve.csv",
        "result.json",
    ):
        assert os.path.exists(os.path.join(out, name)), name
    assert sorted(os.listdir(os.path.join(out, "checkpoints"))) == [
        "ppo_128_steps.zip",
        "ppo_128_steps_vecnormalize.pkl",
        "ppo_256_steps.zip",
        "ppo_256_steps_vecnormalize.pkl",
    ]
    assert json.load(open(os.path.join(out, "config.json")))["total_timesteps"] == 256
    assert not [f for f in os.listdir(out) if f.startswith(".")]  # no temp files


def test_resume_continues_the_step_count(run_dir, tmp_path):
    out, _ = run_dir
    ckpt = os.path.join(out, "checkpoints", "ppo_128_steps.zip")
    argv = ["--total-timesteps", "320", "--n-envs", "1", "--out", str(tmp_path), "--resume", ckpt]
    result = main([*COMMON, *argv, "--learning-rate", "1e-5", "--n-epochs", "2", "--clip-range", "0.1"])
    assert result["num_timesteps"] >= 320
    assert os.path.exists(os.path.join(tmp_path, "checkpoints", "ppo_256_steps.zip"))
    from stable_baselines3 import PPO

    # the command's keywords, not the checkpoint's
    resumed = PPO.load(os.path.join(tmp_path, "model.zip"), device="cpu")
    assert (resumed.learning_rate, resumed.n_epochs, resumed.clip_range(1.0)) == (1e-5, 2, 0.1)
    assert resumed.lr_schedule(1.0) == pytest.approx(1e-5)


def test_resumed_anneal_starts_at_the_checkpoint_step(run_dir, tmp_path):
    """--lr-final anneals over this command's steps: 1e-3 at the checkpoint's step 128,
    5.5e-4 half way to 384, 1e-4 at the end, in the schedule SB3 saved with the model."""
    from stable_baselines3 import PPO

    out, _ = run_dir
    ckpt = os.path.join(out, "checkpoints", "ppo_128_steps.zip")
    argv = ["--total-timesteps", "384", "--n-envs", "1", "--out", str(tmp_path), "--resume", ckpt]
    main([*COMMON, *argv, "--learning-rate", "1e-3", "--lr-final", "1e-4"])
    schedule = PPO.load(os.path.join(tmp_path, "model.zip"), device="cpu").lr_schedule
    for step, rate in ((128, 1e-3), (256, 5.5e-4), (384, 1e-4)):
        assert schedule(1.0 - step / 384) == pytest.approx(rate), step
    # a fresh run's anneal starts at step 0 (progress remaining 1)
    from train.ppo import Args, learning_rate

    fresh = learning_rate(Args(learning_rate=1e-3, lr_final=0.0, total_timesteps=1000))
    assert (fresh(1.0), fresh(0.25)) == (pytest.approx(1e-3), pytest.approx(2.5e-4))
    assert learning_rate(Args(learning_rate=1e-3)) == 1e-3  # constant without --lr-final
    with pytest.raises(ValueError, match="--lr-final must lie in"):
        Args(learning_rate=1e-4, lr_final=1e-3)


def test_saved_policy_reloads_and_predicts_like_sb3(run_dir):
    _assert_flies_like_sb3(run_dir[0])


def _assert_flies_like_sb3(out: str) -> None:
    """``out``'s model.zip through policies.load acts as SB3's PPO.load on the
    VecNormalize-normalised observation (plus the hover offset), and reloads the same."""
    import pickle

    from stable_baselines3 import PPO

    env = gym.make("HuntForest-v0", action_type="ctbr")
    try:
        pol = load_learned(os.path.join(out, "model.zip"), env)
        sb3 = PPO.load(os.path.join(out, "model.zip"), device="cpu")
        with open(os.path.join(out, "model_vecnormalize.pkl"), "rb") as fh:
            vn = pickle.load(fh)
        obs, _ = env.reset(seed=1_000_001)
        flat = hunt_env.FlattenHuntObservation(env).observation(obs)
        a, _ = sb3.predict(vn.normalize_obs(flat), deterministic=True)
        np.testing.assert_allclose(pol.act(obs), np.clip(np.clip(a, -1, 1) + pol.offset, -1, 1), atol=1e-5)
        again = load_learned(os.path.join(out, "model.zip"), env)
        np.testing.assert_array_equal(pol.act(obs), again.act(obs))
    finally:
        env.close()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--action-type", "thrusts"], "action space mismatch"),
        (["--env-kwargs", json.dumps({"time_limit": 2, "depth": False})], "observation space mismatch"),
    ],
)
def test_mismatched_checkpoint_fails_saying_which(run_dir, tmp_path, extra, message):
    out, _ = run_dir
    ckpt = os.path.join(out, "checkpoints", "ppo_128_steps.zip")
    with pytest.raises(SystemExit, match=message):
        main([*COMMON, *extra, "--total-timesteps", "320", "--out", str(tmp_path), "--resume", ckpt])


def test_corrupt_checkpoint_fails_saying_unreadable(run_dir, tmp_path):
    out, _ = run_dir
    bad = tmp_path / "bad.zip"
    data = open(os.path.join(out, "model.zip"), "rb").read()
    bad.write_bytes(data[:1000])
    with pytest.raises(SystemExit, match="unreadable"):
        main([*COMMON, "--total-timesteps", "320", "--out", str(tmp_path / "o"), "--resume", str(bad)])
    with pytest.raises(SystemExit, match="unreadable"):
        main(
            [
                *COMMON,
                "--total-timesteps",
                "320",
                "--out",
                str(tmp_path / "o"),
                "--init-from",
                str(tmp_path / "none.zip"),
            ]
        )


@pytest.fixture(scope="module")
def recurrent_student(tiny_expert_dataset, tmp_path_factory):
    """A tiny recurrent velocity student of train.student (BC on two 2 s expert episodes)."""
    from train import student

    out = str(tmp_path_factory.mktemp("ppo_student"))
    student.main(
        ["--data", tiny_expert_dataset, "--method", "bc", "--epochs", "2", "--val-episodes", "0",
         "--out", out, "--no-progress", "--lstm-hidden", "16", "--net-arch", "32", "--seq-len", "16"]
    )  # fmt: skip
    return os.path.join(out, "bc_all_velocity_recurrent.zip")


def _fine_tune(student_zip, out, warmup):
    argv = [*COMMON, "--action-type", "velocity", "--init-from", student_zip, "--critic-warmup-steps", str(warmup),
            "--total-timesteps", "128", "--n-envs", "1", "--out", out]  # fmt: skip
    main(argv)
    return os.path.join(out, "model.zip")


def test_recurrent_student_fine_tunes_with_recurrent_ppo(recurrent_student, tmp_path):
    """--init-from a recurrent student trains RecurrentPPO on its network; SB3's loader and
    policies.load fly the result alike; with the actor frozen (critic warm-up) the actions
    stay the student's while the critic learns, and without it the actor moves."""
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.save_util import load_from_zip_file

    import policies

    frozen = _fine_tune(recurrent_student, str(tmp_path / "warm"), warmup=10_000)
    free = _fine_tune(recurrent_student, str(tmp_path / "free"), warmup=0)
    _, s0, _ = load_from_zip_file(recurrent_student, load_data=False)
    _, s1, _ = load_from_zip_file(frozen, load_data=False)
    _, s2, _ = load_from_zip_file(free, load_data=False)
    actor = [k for k in s0["policy"] if k.startswith(("lstm_actor", "action_net", "mlp_extractor.policy_net"))]
    assert actor and all(th_equal(s0["policy"][k], s1["policy"][k]) for k in actor)
    assert not th_equal(s0["policy"]["value_net.weight"], s1["policy"]["value_net.weight"])
    assert not all(th_equal(s0["policy"][k], s2["policy"][k]) for k in actor)
    with open(os.path.join(os.path.dirname(frozen), "config.json")) as fh:
        assert json.load(fh)["rollouts"] == "lockstep"  # --rollouts auto, a recurrent student

    env = gym.make("HuntForest-v0", action_type="velocity")
    tuned, original = policies.load(f"ppo:{frozen}", env), policies.load(f"dagger:{recurrent_student}", env)
    sb3 = RecurrentPPO.load(frozen, device="cpu")
    original.reset()
    assert assert_sb3_agrees(tuned, sb3, env, seed=1_000_002, steps=10, also=(original,)) == 10


def th_equal(a, b) -> bool:
    import torch

    return bool(torch.equal(a, b))


def test_fine_tuned_ctbr_student_flies_its_own_action(tiny_expert_dataset, tmp_path, monkeypatch):
    """A self-contained student adds the hover action in its head: the fine-tune's
    environments must take its output as it is.  With the Gaussian's spread at ~0 and the
    actor frozen, the first action the environment receives is policies.load's action on
    the first observation (an extra hover offset would halve the thrust and drop it)."""
    import policies
    from hunt_env.env import HuntEnv
    from train import student

    out = str(tmp_path / "s")
    student.main(
        ["--data", tiny_expert_dataset, "--method", "bc", "--epochs", "1", "--val-episodes", "0", "--out", out,
         "--no-progress", "--lstm-hidden", "8", "--net-arch", "16", "--seq-len", "8", "--action-type", "ctbr"]
    )  # fmt: skip
    student_zip = os.path.join(out, "bc_all_ctbr_recurrent.zip")
    seen: list = []
    reset, step = HuntEnv.reset, HuntEnv.step

    def spy_reset(self, *, seed=None, options=None):
        obs, info = reset(self, seed=seed, options=options)
        seen.append(("obs", obs))
        return obs, info

    def spy_step(self, action):
        seen.append(("action", np.array(action, dtype=np.float32)))
        return step(self, action)

    monkeypatch.setattr(HuntEnv, "reset", spy_reset)
    monkeypatch.setattr(HuntEnv, "step", spy_step)
    argv = [*COMMON, "--init-from", student_zip, "--critic-warmup-steps", "10000", "--log-std-init", "-20",
            "--total-timesteps", "64", "--n-envs", "1", "--out", str(tmp_path / "ft")]  # fmt: skip
    main(argv)
    monkeypatch.undo()
    first_obs = next(v for k, v in seen if k == "obs")
    first_action = next(v for k, v in seen if k == "action")
    env = gym.make("HuntForest-v0", action_type="ctbr")
    try:
        expected = policies.load(f"dagger:{student_zip}", env).act(first_obs)
    finally:
        env.close()
    np.testing.assert_allclose(first_action, expected, atol=1e-4)


def _forward_speed(centre: str, seconds: float = 3.0) -> float:
    """Velocity along the take-off heading [m/s] after ``seconds`` of zero actions through
    the training stack."""
    from train.common import training_env

    env = training_env("HuntTraverse-v0", {"action_type": "velocity", "time_limit": 10}, centre=centre)
    try:
        env.reset(seed=1_000_003)
        for _ in range(int(seconds / env.unwrapped.ctrl_dt)):
            env.step(np.zeros(4, np.float32))
        return float(env.unwrapped._state.v_WB @ env.unwrapped.task.heading)
    finally:
        env.close()


def test_cruise_centre_flies_ahead_at_the_task_speed():
    """--action-centre cruise: the zero action is ahead at the commanded speed (2 m/s on
    HuntTraverse-v0, 0.2 of the velocity action's 10 m/s), the hover centre's stays put."""
    from train.common import centre_action

    env = gym.make("HuntTraverse-v0", action_type="velocity", speed=4.0)
    try:
        np.testing.assert_allclose(centre_action(env, "cruise"), [0.4, 0.0, 0.0, 0.0], atol=1e-7)
        np.testing.assert_array_equal(centre_action(env, "hover"), np.zeros(4))
        with pytest.raises(ValueError, match="action centre must be one of"):
            centre_action(env, "glide")
    finally:
        env.close()
    ctbr = gym.make("HuntTraverse-v0", action_type="ctbr")
    try:
        with pytest.raises(ValueError, match="cruise action centre needs the velocity action type"):
            centre_action(ctbr, "cruise")
    finally:
        ctbr.close()
    assert 1.8 < _forward_speed("cruise") < 2.2
    assert abs(_forward_speed("hover")) < 0.2


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--action-type", "ctbr"], "--action-centre cruise needs --action-type velocity"),
        (["--action-type", "velocity", "--init-from", "s.zip"], "exclude each other"),
    ],
)
def test_cruise_centre_refuses_what_it_cannot_centre(extra, message, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([*COMMON, *extra, "--action-centre", "cruise", "--out", str(tmp_path)])
    assert message in capsys.readouterr().err


def test_cruise_centred_policy_carries_its_offset(tmp_path):
    """A cruise-centred run saves the offset in hunt_gym.json; converted, SB3's loader
    gives policies.load's action in closed loop; resuming it hover-centred is refused."""
    from stable_baselines3 import PPO

    from policies import load
    from policies.learned import read_meta
    from train.convert import convert

    kwargs = {"time_limit": 2}
    argv = ["--env", "HuntTraverse-v0", "--action-type", "velocity", "--env-kwargs", json.dumps(kwargs),
            "--n-steps", "64", "--batch-size", "64", "--n-epochs", "1", "--checkpoint-freq", "0",
            "--no-progress-bar", "--no-tensorboard", "--total-timesteps", "64", "--n-envs", "1"]  # fmt: skip
    out = str(tmp_path / "run")
    main([*argv, "--action-centre", "cruise", "--out", out])
    zip_path = os.path.join(out, "model.zip")
    meta = read_meta(zip_path)
    np.testing.assert_allclose(meta["action_offset"], [0.2, 0.0, 0.0, 0.0], atol=1e-7)
    assert meta["train"]["action_centre"] == "cruise"
    converted = str(tmp_path / "converted.zip")
    convert(zip_path, converted)
    env = gym.make("HuntTraverse-v0", action_type="velocity", **kwargs)
    try:
        ours = load(f"ppo:{converted}", env)
        assert assert_sb3_agrees(ours, PPO.load(converted, device="cpu"), env, seed=1_000_004, steps=40) > 10
        original = load(f"ppo:{zip_path}", env)
        obs, _ = env.reset(seed=1_000_004)
        np.testing.assert_allclose(original.act(obs), ours.act(obs), atol=1e-6)
        assert original.act(obs)[0] > 0.1  # the offset is in the action flown
    finally:
        env.close()
    with pytest.raises(SystemExit, match="trained with --action-centre cruise"):
        main([*argv, "--total-timesteps", "128", "--out", str(tmp_path / "r"), "--resume", zip_path])
    # the converted zip resumes, its step count (kept in hunt_gym.json) continued
    resumed = main([*argv, "--action-centre", "cruise", "--total-timesteps", "128", "--out", str(tmp_path / "c"),
                    "--resume", converted])  # fmt: skip
    assert resumed["num_timesteps"] == 128
    assert read_meta(resumed["model"])["student"]["policy_class"] == "HuntNormalizedMlpPolicy"


def test_ppo_figure_bins_the_runs_and_reads_their_curricula(tmp_path):
    """train.figures --ppo: each run's episodes in bins (success, crash) and its curriculum
    levels; a PNG is written; a folder without episodes.csv is refused by name."""
    from train import figures

    run = tmp_path / "run"
    run.mkdir()
    (run / "episodes.csv").write_text(
        "timesteps,return,length,is_success,termination,wall_s\n"
        "40,-10,40,0,collision,1\n90,11,50,1,success,2\n150,-10,60,0,floor,3\n190,0.2,40,0,timeout,4\n"
    )
    (run / "curriculum.csv").write_text("timesteps,level,density,speed,success\n0,0,0.02,2,\n120,1,0.05,2,0.700\n")
    series = figures.ppo_series(str(run), 100)
    assert [(b["timesteps"], b["episodes"], b["success_rate"], b["crash_rate"]) for b in series["bins"]] == [
        (100, 2, 0.5, 0.5),
        (190, 2, 0.0, 0.5),
    ]
    assert series["curriculum"] == [(0, 0.02), (120, 0.05)]
    out = tmp_path / "cmp.png"
    figures.main(["--ppo", f"a={run},b={run}", "--bin", "100", "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(SystemExit, match="no episodes.csv"):
        figures.ppo_series(str(tmp_path), 100)


def test_ppo_figure_in_flight_time_uses_each_runs_control_rate(tmp_path):
    """train.figures --ppo --x flight: a 10 Hz run's bins span ctrl_freq * bin seconds of
    steps and its axis is hours of flight (steps / 10 / 3600); a run without a config
    is taken at the environments' 50 Hz; an unknown axis is refused by name."""
    from train import figures

    episodes = (
        "timesteps,return,length,is_success,termination,wall_s\n"
        "40,-10,40,0,collision,1\n90,11,50,1,success,2\n150,-10,60,0,floor,3\n190,0.2,40,0,timeout,4\n"
    )
    slow, default = tmp_path / "slow", tmp_path / "default"
    for run in (slow, default):
        run.mkdir()
        (run / "episodes.csv").write_text(episodes)
    (slow / "config.json").write_text(json.dumps({"env_kwargs": {"action_type": "velocity", "ctrl_freq": 10}}))
    assert figures.run_ctrl_freq(str(slow)) == 10.0 and figures.run_ctrl_freq(str(default)) == 50.0
    series = figures.ppo_series(str(slow), 10, x="flight")  # 10 s of flight = 100 steps at 10 Hz
    assert [(b["timesteps"], b["episodes"]) for b in series["bins"]] == [(100, 2), (190, 2)]
    np.testing.assert_allclose(series["x"], [100 / 10 / 3600, 190 / 10 / 3600])
    series = figures.ppo_series(str(default), 2, x="flight")  # 2 s = 100 steps at 50 Hz
    np.testing.assert_allclose(series["x"], [100 / 50 / 3600, 190 / 50 / 3600])
    out = tmp_path / "rate.png"
    figures.main(["--ppo", f"10 Hz={slow},50 Hz={default}", "--x", "flight", "--bin", "10", "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="--x must be one of"):
        figures.Args(ppo=(f"a={slow}",), x="wall")


def test_training_keywords_reach_the_environments_and_the_saved_policy(tmp_path):
    """--env-kwargs ctrl_freq=10 (depth_rate=10): the environments decide at 10 Hz (a 2 s
    episode of hover-centred velocity, which holds its place, times out after 20 steps,
    not 100), the saved zip's hunt_gym.json records the keywords, and the flight-time
    figure reads the run's rate from its config.json."""
    from policies.learned import read_meta
    from train import figures

    out = tmp_path / "slow"
    slow = json.dumps({"time_limit": 2, "ctrl_freq": 10, "depth_rate": 10})
    argv = [{"ctbr": "velocity", json.dumps({"time_limit": 2}): slow}.get(a, a) for a in COMMON]
    main([*argv, "--total-timesteps", "64", "--n-envs", "1", "--log-std-init", "-3", "--out", str(out)])
    rows = [r.split(",") for r in (out / "episodes.csv").read_text().splitlines()[1:]]
    assert [(r[2], r[4]) for r in rows] == [("20", "timeout")] * 3
    meta = read_meta(str(out / "model.zip"))
    assert meta["env_kwargs"] == {"time_limit": 2, "ctrl_freq": 10, "depth_rate": 10, "action_type": "velocity"}
    assert figures.run_ctrl_freq(str(out)) == 10.0


def test_learning_curve_bins_join_a_short_last_bin(tmp_path):
    """Bins of 100 steps by each episode's end: a last bin shorter than half a bin (200 to
    205) joins the one before; one of 60 steps (200 to 260) stands alone."""
    import csv

    from train.ppo import binned_episodes

    def curve(ends, successes):
        path = tmp_path / "episodes.csv"
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["timesteps", "return", "length", "is_success", "termination", "wall_s"])
            for t, ok in zip(ends, successes):
                w.writerow([t, 10.0 if ok else -10.0, 10, int(ok), "success" if ok else "collision", 0.0])
        return [
            (b["timesteps"], b["episodes"], b["success_rate"], b["crash_rate"]) for b in binned_episodes(str(path), 100)
        ]

    assert curve([10, 90, 110, 190, 205], [0, 1, 1, 1, 0]) == [(100, 2, 0.5, 0.5), (205, 3, 2 / 3, 1 / 3)]
    assert curve([10, 90, 110, 190, 260], [0, 1, 1, 1, 0]) == [
        (100, 2, 0.5, 0.5),
        (200, 2, 1.0, 0.0),
        (260, 1, 0.0, 1.0),
    ]
    assert curve([50, 100], [1, 1]) == [(100, 2, 1.0, 0.0)]  # a run ending on a bin's edge


def test_lockstep_rollouts_train_and_save_an_ordinary_ppo_zip(run_dir, tmp_path):
    """--rollouts lockstep (SB3's own collection; the default run_dir flies workers) trains
    to the step count, logs its episodes, saves a zip that SB3's PPO.load and
    policies.load fly alike, and a workers run resumes a lock-step checkpoint."""
    import csv

    with open(os.path.join(run_dir[0], "config.json")) as fh:
        assert json.load(fh)["rollouts"] == "workers"  # --rollouts auto, a feed-forward policy
    out = str(tmp_path / "lockstep")
    result = main([*COMMON, "--total-timesteps", "256", "--n-envs", "2", "--rollouts", "lockstep", "--out", out])
    with open(os.path.join(out, "config.json")) as fh:
        assert json.load(fh)["rollouts"] == "lockstep"
    assert result["num_timesteps"] == 256
    with open(os.path.join(out, "episodes.csv")) as fh:
        rows = list(csv.DictReader(fh))
    assert rows and all(r["termination"] for r in rows)  # 2 s episodes end within 256 steps
    assert max(int(r["length"]) for r in rows) <= 100  # 2 s at 50 Hz
    _assert_flies_like_sb3(out)
    lock_ckpt = os.path.join(out, "checkpoints", "ppo_128_steps.zip")
    again = main([*COMMON, "--total-timesteps", "256", "--n-envs", "2", "--rollouts", "workers",
                  "--out", str(tmp_path / "resumed"), "--resume", lock_ckpt])  # fmt: skip
    assert again["num_timesteps"] == 256


def test_worker_rollouts_refuse_what_they_cannot_fly(recurrent_student, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([*COMMON, "--rollouts", "async", "--out", str(tmp_path)])
    assert "--rollouts must be one of auto, lockstep, workers, got 'async'" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="recurrent student needs lockstep"):
        main(
            [*COMMON, "--action-type", "velocity", "--init-from", recurrent_student, "--rollouts", "workers"]
            + ["--out", str(tmp_path)]
        )
