"""Students: the network (normalisation and offset inside), SB3's loaders agree with
``policies.load``, recurrent state, and ``train.student`` end to end on a tiny dataset."""

import os

import gymnasium as gym
import numpy as np
import pytest
import torch as th

import hunt_env
import policies
from hunt_env.actions import hover_action
from policies.learned import CheckpointError
from policies.students import STATE_DIM, HuntExtractor, StudentPolicy
from train import student

SHORT = {"time_limit": 2.0}


@pytest.fixture(scope="module")
def dataset(tiny_expert_dataset):
    """Two 2 s expert episodes of HuntForest-v0 (ctbr data with velocity labels)."""
    return tiny_expert_dataset


def _train(dataset, out, *extra):
    argv = ["--data", dataset, "--method", "bc", "--epochs", "3", "--val-episodes", "0", "--out", out]
    student.main(argv + ["--no-progress", "--lstm-hidden", "16", "--net-arch", "32", "--seq-len", "16", *extra])


@pytest.fixture(scope="module")
def recurrent_zip(dataset, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("student_rec"))
    _train(dataset, out)
    return os.path.join(out, "bc_all_velocity_recurrent.zip")


@pytest.fixture(scope="module")
def mlp_zip(dataset, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("student_mlp"))
    _train(dataset, out, "--arch", "mlp", "--action-type", "ctbr")
    return os.path.join(out, "bc_all_ctbr_mlp.zip")


def test_extractor_normalises_the_state_and_inverts_the_depth():
    ext = HuntExtractor(gym.spaces.Box(-np.inf, np.inf, (STATE_DIM + 12 * 16,)), encoder="flat", far=20.0)
    mean, std = np.full(STATE_DIM, 2.0), np.full(STATE_DIM, 4.0)
    ext.set_normalization(mean, std)
    x = np.zeros((1, STATE_DIM + 192), np.float32)
    x[0, :STATE_DIM] = 6.0  # (6 - 2) / 4 = 1
    x[0, STATE_DIM] = 0.0  # nothing within range: depth 20 m -> 0.5 / 20
    x[0, STATE_DIM + 1] = 1.0 - 5.0 / 20.0  # 5 m -> 0.1
    x[0, STATE_DIM + 2] = 1.0 - 0.1 / 20.0  # 0.1 m -> clipped to 1
    x[0, 3] = 1000.0  # normalised entries are clipped to +-10
    out = ext(th.as_tensor(x)).numpy()[0]
    assert out[0] == pytest.approx(1.0) and out[3] == pytest.approx(10.0)
    np.testing.assert_allclose(out[STATE_DIM : STATE_DIM + 3], [0.025, 0.1, 1.0], rtol=1e-5)


def test_recurrent_student_equals_sb3_recurrent_ppo_step_by_step(recurrent_zip):
    from sb3_contrib import RecurrentPPO

    env = gym.make("HuntForest-v0", action_type="velocity")
    pol = policies.load(f"dagger:{recurrent_zip}", env)
    assert isinstance(pol, StudentPolicy) and pol.recurrent
    sb3 = RecurrentPPO.load(recurrent_zip, device="cpu")
    flat = hunt_env.FlattenHuntObservation(env)
    obs, _ = env.reset(seed=1_000_003)
    pol.reset()
    state, start, first = None, np.array([True]), None
    for k in range(25):
        a = pol.act(obs)
        b, state = sb3.predict(flat.observation(obs)[None], state=state, episode_start=start, deterministic=True)
        start = np.array([False])
        np.testing.assert_allclose(a, b[0], atol=1e-6)
        first = a if k == 0 else first
        obs, *_ = env.step(a)
    # The state is carried: the same observation twice gives two different actions;
    # reset clears it, so the episode's first action comes back.
    o = flat.observation(obs)
    assert not np.allclose(pol.step(o, None)[0], pol.step(o, pol._state)[0])
    obs0, _ = env.reset(seed=1_000_003)
    pol.reset()
    np.testing.assert_array_equal(pol.act(obs0), first)


@pytest.mark.parametrize("which", ["recurrent_zip", "mlp_zip"])
def test_traced_action_path_equals_the_eager_modules_at_any_batch(which, request):
    """The traced path (batch 1 at tracing) gives the eager modules' numbers for 3 lanes
    over 5 steps, the LSTM state carried."""
    from policies.learned import read_meta

    path = request.getfixturevalue(which)
    traced = policies.load(f"bc:{path}", None)
    eager = StudentPolicy(traced.sb3_policy, read_meta(path), traced=False)
    assert isinstance(traced._path, th.jit.ScriptModule) and not isinstance(eager._path, th.jit.ScriptModule)
    x = np.random.default_rng(0).uniform(0.0, 1.0, (3, STATE_DIM + 192)).astype(np.float32)
    s_traced = s_eager = None
    for _ in range(5):
        a_traced, s_traced = traced.step(x, s_traced)
        a_eager, s_eager = eager.step(x, s_eager)
        assert a_traced.shape == (3, 4)
        np.testing.assert_allclose(a_traced, a_eager, atol=1e-6)
        x = x + 0.1
    if traced.recurrent:
        np.testing.assert_allclose(s_traced[0].numpy(), s_eager[0].numpy(), atol=1e-6)


def test_sb3_shaped_predict_takes_and_returns_the_lstm_state(recurrent_zip):
    env = gym.make("HuntForest-v0", action_type="velocity")
    pol = policies.load(f"bc:{recurrent_zip}", env)
    obs, _ = env.reset(seed=1_000_004)
    a1, s1 = pol.predict(obs, None, np.array([True]))
    a2, s2 = pol.predict(obs, s1, np.array([False]))
    a3, _ = pol.predict(obs, s1, np.array([True]))  # episode start: the state is zeroed
    assert s1[0].shape == (1, 1, 16) and not np.allclose(a1, a2)
    np.testing.assert_allclose(a3, a1, atol=1e-7)


def test_mlp_student_equals_sb3_ppo_and_hovers_at_zero_output(mlp_zip):
    from stable_baselines3 import PPO

    env = gym.make("HuntForest-v0", action_type="ctbr")
    pol = policies.load(f"bc:{mlp_zip}", env)
    assert not pol.recurrent
    sb3 = PPO.load(mlp_zip, device="cpu")
    flat = hunt_env.FlattenHuntObservation(env)
    obs, _ = env.reset(seed=1_000_005)
    for _ in range(10):
        a = pol.act(obs)
        b, _ = sb3.predict(flat.observation(obs), deterministic=True)
        np.testing.assert_allclose(a, b, atol=1e-6)
        obs, *_ = env.step(a)
    offset = pol.sb3_policy.action_net.offset.numpy()
    np.testing.assert_allclose(offset, hover_action("ctbr", env.unwrapped.published.vehicle), atol=1e-7)


def test_a_student_for_another_action_type_is_refused_by_name(recurrent_zip):
    env = gym.make("HuntForest-v0", action_type="ctbr")
    with pytest.raises(CheckpointError, match="action_type='velocity'"):
        policies.load(f"dagger:{recurrent_zip}", env)


def test_training_windows_equal_flight_steps(recurrent_zip):
    """Truncated BPTT's windowed forward (state carried) gives the actions the student
    flies step by step."""
    env = gym.make("HuntForest-v0", action_type="velocity")
    pol = policies.load(f"dagger:{recurrent_zip}", env)
    x = th.as_tensor(np.random.default_rng(0).uniform(0, 1, (1, 40, pol.meta["obs_dim"])).astype(np.float32))
    with th.no_grad():
        first, state = student.window_means(pol.sb3_policy, x[:, :16])
        second, _ = student.window_means(pol.sb3_policy, x[:, 16:], state)
    windowed = np.clip(np.concatenate([first.numpy(), second.numpy()]), -1, 1)
    stepped, s = [], None
    for t in range(40):
        a, s = pol.step(x[0, t].numpy(), s)
        stepped.append(a[0])
    np.testing.assert_allclose(windowed, np.asarray(stepped), atol=1e-5)


def test_fit_learns_the_labels(dataset, capsys):
    import json

    episodes, metas = student.load_task_data([dataset], "velocity")
    args = student.Args(data=(dataset,), lstm_hidden=16, net_arch=(32,), seq_len=16, progress=False, lr=3e-3)
    model, _ = student.make_student(args, metas[0]["obs_dim"], np.zeros(4), 20.0)
    student.set_normalization(model.policy, episodes)
    losses = student.fit(model.policy, episodes, args, 40, "test")
    assert losses[-1] < 0.3 * losses[0]
    # Without a progress bar, one log line per epoch with that epoch's loss.
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines() if x.startswith('{"fit"')]
    assert [x["epoch"] for x in lines] == list(range(1, 41))
    assert [x["loss"] for x in lines] == pytest.approx(losses, abs=1e-6)
    assert {x["lr"] for x in lines} == {3e-3}
    # --lr-anneal: the epochs' rates are epoch_lr's cosine.
    annealed = student.Args(data=(dataset,), lstm_hidden=16, net_arch=(32,), seq_len=16, progress=False, lr_anneal=True)
    student.fit(model.policy, episodes, annealed, 3, "test", lr=2e-3)
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines() if x.startswith('{"fit"')]
    assert [x["lr"] for x in lines] == pytest.approx([student.epoch_lr(2e-3, e, 3, True) for e in range(3)])


def test_velocity_labels_of_ctbr_data_are_the_experts_own(dataset):
    """A velocity student of ctbr data learns the expert's inverse label, derived from
    each ctbr label and its observation: it equals what the expert recorded while
    flying (float32 observations: to 2e-3 of full scale)."""
    from train.distill import load_dataset

    arrays, _ = load_dataset(dataset)
    derived = student.velocity_labels_from_ctbr(arrays["obs"], arrays["actions"])
    np.testing.assert_allclose(derived, arrays["velocity_actions"], atol=2e-3)
    episodes, _ = student.load_task_data([dataset], "velocity")
    np.testing.assert_allclose(np.concatenate([e["labels"] for e in episodes]), derived, atol=1e-6)


def test_dataset_without_the_labels_is_refused(dataset, tmp_path):
    with pytest.raises(SystemExit, match="without thrusts labels"):
        student.load_task_data([dataset], "thrusts")
    with pytest.raises(ValueError, match="--data needs at least one dataset"):
        student.Args()


def test_data_efficiency_points_come_from_the_selected_round(tmp_path):
    import json

    from train import figures

    paths = []
    for n, rates in ((25, (0.1, 0.3)), (100, (0.5, 0.4))):
        rounds = [{"validation": {"tasks": {"HuntForest-v0": {"episodes": 20, "success_rate": r}}}} for r in rates]
        path = tmp_path / f"h{n}.json"
        path.write_text(json.dumps({"rounds": rounds, "selected_round": 1 if n == 25 else 0,
                                    "expert_episodes": {"HuntForest-v0": n}}))  # fmt: skip
        paths.append(str(path))
    points = figures.curve_points(paths[::-1], "HuntForest-v0")
    assert [(p[0], p[1]) for p in points] == [(25, 0.3), (100, 0.5)]
    lo, hi = points[0][2]
    assert lo < 0.3 < hi
    out = figures.main(["--curve", f"bc={paths[0]}+{paths[1]}", "--reference", "expert=1.0", "--out",
                        str(tmp_path / "f.png")])  # fmt: skip
    assert open(out, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_rounds_figure_reads_every_validated_round(tmp_path):
    import json

    from train import figures

    def val(f, u):
        tasks = {"HuntForest-v0": {"success_rate": f}, "HuntUrban-v0": {"success_rate": u}}
        return {"mean_success": (f + u) / 2, "tasks": tasks}

    rounds = [{"round": 0, "expert_share": None, "validation": val(0.25, 0.0)},
              {"round": 1, "expert_share": 0.31, "validation": val(0.5, 0.75)},
              {"round": 2, "expert_share": 0.2, "validation": None}]  # fmt: skip
    path = tmp_path / "h.json"
    path.write_text(json.dumps({"rounds": rounds, "selected_round": 1}))
    series = figures.round_series(str(path))
    assert series["round"] == [0, 1]  # round 2 has no validation
    assert series["mean"] == [0.125, 0.625]
    assert series["tasks"]["HuntUrban-v0"] == [0.0, 0.75]
    assert series["expert_share"] == [None, 0.31] and series["selected"] == 1
    out = figures.main(["--rounds", str(path), "--out", str(tmp_path / "r.png")])
    assert open(out, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="give one of --curve"):
        figures.Args(curve=("a=b",), rounds=str(path))
    (tmp_path / "empty.json").write_text(json.dumps({"rounds": [{"round": 0, "validation": None}]}))
    with pytest.raises(SystemExit, match="no validated rounds"):
        figures.round_series(str(tmp_path / "empty.json"))


def test_dagger_rounds_are_saved_and_a_run_resumes(dataset, tmp_path):
    """A one-round DAgger run writes its round's data and progress; --resume with one more
    round continues from them (the first round is not flown again)."""
    import json

    out = str(tmp_path)
    argv = ["--data", dataset, "--method", "dagger", "--epochs", "1", "--dagger-epochs", "1", "--dagger-episodes",
            "1", "--val-episodes", "1", "--workers", "0", "--env-kwargs", '{"time_limit": 2.0}', "--out", out,
            "--no-progress", "--lstm-hidden", "8", "--net-arch", "16"]  # fmt: skip
    student.main(argv + ["--dagger-rounds", "1"])
    rounds = os.path.join(out, "dagger_all_velocity_recurrent_rounds")
    assert os.path.exists(os.path.join(rounds, "round1_HuntForest-v0_data.npz"))
    first = json.load(open(os.path.join(rounds, "progress.json")))
    assert [r["round"] for r in first["rounds"]] == [0, 1] and first["rounds"][1]["episodes"] == 1
    history = student.main(argv + ["--dagger-rounds", "2", "--resume"])
    assert [r["round"] for r in history["rounds"]] == [0, 1, 2]
    assert history["rounds"][1] == first["rounds"][1]  # kept, not flown again
    assert (
        history["rounds"][2]["total_samples"] == first["rounds"][1]["total_samples"] + history["rounds"][2]["samples"]
    )
    assert os.path.exists(os.path.join(rounds, "round2_HuntForest-v0_data.npz"))


def test_a_run_starts_from_another_runs_student(dataset, recurrent_zip, tmp_path, capsys):
    """--init-from takes a finished student's weights as round --init-round (validated, not
    refitted) and flies the next round with that round's gate; a student of other widths
    is refused by name."""
    from stable_baselines3.common.save_util import load_from_zip_file

    out = str(tmp_path)
    argv = ["--data", dataset, "--method", "dagger", "--dagger-epochs", "1", "--dagger-episodes", "1",
            "--val-episodes", "1", "--workers", "0", "--env-kwargs", '{"time_limit": 2.0}', "--out", out,
            "--no-progress", "--lstm-hidden", "16", "--net-arch", "32", "--seq-len", "16"]  # fmt: skip
    history = student.main(argv + ["--init-from", recurrent_zip, "--init-round", "3", "--dagger-rounds", "4"])
    assert [r["round"] for r in history["rounds"]] == [3, 4]
    assert history["rounds"][0]["episodes"] == 0 and history["rounds"][1]["episodes"] == 1
    assert history["rounds"][1]["gate"] == pytest.approx(0.3 * 1.5**3)
    assert history["init_from"] == {"path": recurrent_zip, "round": 3}
    rounds = os.path.join(out, "dagger_all_velocity_recurrent_rounds")
    _, given, _ = load_from_zip_file(recurrent_zip, load_data=False)
    _, kept, _ = load_from_zip_file(os.path.join(rounds, "round3.zip"), load_data=False)
    for key, value in given["policy"].items():
        assert th.equal(kept["policy"][key], value), key
    with pytest.raises(SystemExit, match="policy_kwargs"):
        student.main(argv[:-4] + ["--lstm-hidden", "8", "--init-from", recurrent_zip])
    with pytest.raises(SystemExit):
        student.main(argv + ["--init-round", "2"])
    assert "--init-round needs --init-from" in capsys.readouterr().err


def test_round_schedules_and_task_weights(dataset):
    """The gate grows to --gate-max, the refit's learning rate decays per round, and the
    task weights give every task the same total weight."""
    args = student.Args(data=(dataset,), gate=0.5, gate_growth=1.2, gate_max=0.7, lr=1e-3, lr_decay=0.5)
    assert [student.round_gate(args, r) for r in (1, 2, 3, 9)] == pytest.approx([0.5, 0.6, 0.7, 0.7])
    assert [student.round_lr(args, r) for r in (0, 1, 2, 4)] == pytest.approx([1e-3, 1e-3, 5e-4, 1.25e-4])
    # Within a fit: constant, or a cosine from the fit's rate to 5 % of it (epoch middles).
    assert [student.epoch_lr(1e-3, e, 4, False) for e in range(4)] == [1e-3] * 4
    annealed = [student.epoch_lr(1e-3, e, 4, True) for e in range(4)]
    assert annealed == pytest.approx([9.638e-4, 7.068e-4, 3.432e-4, 0.862e-4], abs=1e-7)
    assert student.epoch_lr(1e-3, 0, 1, True) == pytest.approx(5.25e-4)
    episodes = [{"env_id": "A", "obs": np.zeros((30, 2))}, {"env_id": "A", "obs": np.zeros((10, 2))},
                {"env_id": "B", "obs": np.zeros((10, 2))}]  # fmt: skip
    w = student.task_weights(episodes)
    assert w == pytest.approx({"A": 50 / 80, "B": 50 / 20})
    assert 40 * w["A"] == pytest.approx(10 * w["B"])  # each task's total weight
    assert sum(len(e["obs"]) * w[e["env_id"]] for e in episodes) == pytest.approx(50)  # mean 1
    for bad in ({"lr_decay": 0.0}, {"lr_decay": 1.5}, {"gate_max": 0.0}, {"gate_speed_ref": -1.0}):
        with pytest.raises(ValueError, match="--lr-decay|--gate-max|--gate-speed-ref"):
            student.Args(data=(dataset,), **bad)


def test_task_balance_scales_the_loss_by_the_task_weight(dataset):
    """One task: its weight is 1 and the balanced fit is the plain one, loss for loss."""
    episodes, metas = student.load_task_data([dataset], "velocity")
    losses = []
    for balance in (False, True):
        args = student.Args(data=(dataset,), lstm_hidden=8, net_arch=(16,), seq_len=16, progress=False,
                            task_balance=balance)  # fmt: skip
        model, _ = student.make_student(args, metas[0]["obs_dim"], np.zeros(4), 20.0)
        student.set_normalization(model.policy, episodes)
        losses.append(student.fit(model.policy, episodes, args, 2, "test"))
    assert student.task_weights(episodes) == {"HuntForest-v0": pytest.approx(1.0)}
    assert losses[0] == pytest.approx(losses[1], rel=1e-6)


def test_dagger_round_passes_the_speed_gate_to_the_collection(dataset, monkeypatch, tmp_path):
    """Every task's round flies the student expert-gated (beta 0) on DAgger seeds; with
    --gate-speed-ref an episode commanded above the reference speed has its gate scaled by
    ref / speed, one at the task's own speed or slower keeps the round's gate."""
    from types import SimpleNamespace

    from train import distill

    assert student.speed_gate(0.6, None, 2.0) == 0.6  # the task's own speed
    assert student.speed_gate(0.6, 1.5, 2.0) == 0.6
    assert student.speed_gate(0.6, 8.0, 2.0) == pytest.approx(0.15)
    assert student.speed_gate(0.6, 8.0, None) == 0.6
    seen = []

    def fly_labelled(options, env_id, flights, rnd, desc=""):
        seen.append((env_id, rnd, list(flights)))
        return [], []

    monkeypatch.setattr(distill, "fly_labelled", fly_labelled)
    args = student.Args(data=(dataset,), gate=0.5, gate_growth=1.0, gate_speed_ref=3.0, dagger_episodes=12, seed=2,
                        workers=0)  # fmt: skip
    run = SimpleNamespace(args=args, env_ids=["HuntForest-v0", "HuntUrban-v0"], obs_dim=218, candidates=str(tmp_path))
    assert student._dagger_round(run, [], 2, str(tmp_path / "s.zip")) == ([], [])
    assert [(env_id, rnd) for env_id, rnd, _ in seen] == [("HuntForest-v0", 2), ("HuntUrban-v0", 2)]
    for _, _, flights in seen:
        seeds = [s for s, _, _ in flights]
        assert seeds == list(range(student.DAGGER_SEED_OFFSET + 12, student.DAGGER_SEED_OFFSET + 24))
        speeds = [kw.get("speed") for _, kw, _ in flights]
        assert any(v is None for v in speeds) and any(v is not None and v > 3.0 for v in speeds)
        for s, kw, lab in flights:
            v = kw.get("speed")
            assert kw["action_type"] == "velocity" and lab.student == f"dagger:{tmp_path / 's.zip'}"
            assert lab.beta == 0.0 and lab.coin_seed == 2 * student.COIN_SEED_STRIDE + s and lab.noise_std == 0.0
            assert lab.gate == pytest.approx(0.5 if v is None or v <= 3.0 else 0.5 * 3.0 / v)


def test_mlp_fit_drives_the_loss_down_on_a_synthetic_dataset():
    """The MLP student (flat features, no depth) regresses a smooth function of its inputs:
    the per-entry squared error of the fitted network ends below 0.01."""
    rng = np.random.default_rng(0)
    X = rng.normal(0, 1, (512, STATE_DIM)).astype(np.float32)
    Y = np.tanh(X @ rng.normal(0, 0.4, (STATE_DIM, 4))).astype(np.float32)
    episodes = [{"env_id": "HuntForest-v0", "obs": X[i : i + 64], "labels": Y[i : i + 64],
                 "tracking": np.zeros(64, np.uint8)} for i in range(0, 512, 64)]  # fmt: skip
    args = student.Args(data=("d.npz",), arch="mlp", net_arch=(64, 64), batch_size=64, lr=3e-3, tracking_weight=1.0,
                        progress=False)  # fmt: skip
    model, kwargs = student.make_student(args, STATE_DIM, np.zeros(4), 20.0)
    assert kwargs["features_extractor_kwargs"]["encoder"] == "flat"
    student.set_normalization(model.policy, episodes)
    losses = student.fit(model.policy, episodes, args, 60, "test")
    assert losses[-1] < 0.2 * losses[0], losses
    with th.no_grad():
        latent = model.policy.mlp_extractor.forward_actor(model.policy.features_extractor(th.as_tensor(X)))
        pred = model.policy.action_net(latent).numpy()
    assert np.mean((pred - Y) ** 2) < 0.01  # the labels' own mean square is 0.66
    assert losses[-1] == pytest.approx(4 * np.mean((pred - Y) ** 2), rel=0.25)  # summed over the 4 entries


def test_one_mlp_ctbr_dagger_round_completes(dataset, tmp_path):
    """The MLP ctbr student through BC and one expert-gated round: the expert labelled
    every step of the student's episode, both flew, the seeds are DAgger's train seeds,
    and the student is an MLP zip that policies.load flies."""
    import json

    from train.distill import load_dataset

    out = str(tmp_path)
    history = student.main(
        ["--data", dataset, "--arch", "mlp", "--action-type", "ctbr", "--method", "dagger", "--epochs", "2",
         "--dagger-epochs", "1", "--dagger-rounds", "1", "--dagger-episodes", "1", "--val-episodes", "0",
         "--workers", "0", "--env-kwargs", '{"time_limit": 2.0}', "--net-arch", "32", "--out", out, "--name", "tiny",
         "--no-progress"]
    )  # fmt: skip
    assert [r["round"] for r in history["rounds"]] == [0, 1] and history["selected_round"] == 1
    assert history["rounds"][1]["episodes"] == 1 and 0.0 < history["rounds"][1]["expert_share"] < 1.0
    config = json.load(open(os.path.join(out, "tiny_config.json")))
    assert config["method"] == "dagger" and config["arch"] == "mlp" and config["env_kwargs"] == {"time_limit": 2.0}
    arrays, meta = load_dataset(os.path.join(out, "tiny_rounds", "round1_HuntForest-v0_data.npz"))
    assert meta["action_type"] == "ctbr"
    np.testing.assert_array_equal(arrays["ep_round"], [1])
    np.testing.assert_array_equal(arrays["ep_beta"], [0.0])
    n = len(arrays["obs"])
    assert n > 10 and np.all(np.isfinite(arrays["actions"]))
    assert 0 < arrays["expert_acted"].sum() < n
    assert arrays["rewards"].shape == (n,) and arrays["rewards"].dtype == np.float32  # the round's writer is distill's
    np.testing.assert_allclose(arrays["rewards"].sum(dtype=np.float64), arrays["ep_return"][0], rtol=1e-5, atol=1e-5)
    assert arrays["ep_final_obs"].shape == (1, meta["obs_dim"]) and np.all(np.isfinite(arrays["ep_final_obs"]))
    assert arrays["ep_seed"][0] == student.DAGGER_SEED_OFFSET  # train suite, clear of the expert data's
    env = gym.make("HuntForest-v0", action_type="ctbr")
    try:
        pol = policies.load(f"dagger:{os.path.join(out, 'tiny.zip')}", env)
        assert type(pol.sb3_policy).__name__ == "HuntMlpPolicy" and not pol.recurrent
        obs, _ = env.reset(seed=1_000_002)
        assert pol.act(obs).shape == (4,)
    finally:
        env.close()


def test_validation_flies_every_task_at_every_val_speed(dataset, tmp_path, monkeypatch):
    """--val-speeds: each task is validated at each speed (a cell keyed "<env>@<speed>"),
    and the selection's mean is over the cells; a speed in --env-kwargs as well is refused."""
    flown = []

    def fake_evaluate(spec, env_id, kwargs, n, options=None):
        flown.append((env_id, kwargs.get("speed"), n))
        ok = kwargs.get("speed") == 2.0  # success at 2 m/s only
        metrics = {"termination": "success" if ok else "collision", "return": 1.0, "duration_s": 9.0}
        return [{"status": "ok", "seed": i, "metrics": metrics} for i in range(n)]

    monkeypatch.setattr(student, "evaluate", fake_evaluate)
    args = student.Args(data=(dataset,), val_episodes=3, val_speeds=(2.0, 6.0), lstm_hidden=8, net_arch=(16,),
                        out=str(tmp_path), progress=False)  # fmt: skip
    episodes, metas = student.load_task_data([dataset], "velocity")
    run = student._StudentRun(args, metas)
    try:
        result = run.validate("x.zip", "bc")
    finally:
        run.probe.close()
    assert flown == [("HuntForest-v0", 2.0, 3), ("HuntForest-v0", 6.0, 3)]
    assert list(result["tasks"]) == ["HuntForest-v0@2", "HuntForest-v0@6"]
    assert result["mean_success"] == 0.5 and result["crashes"] == 3
    with pytest.raises(ValueError, match="--val-speeds"):
        student.Args(data=(dataset,), val_speeds=(25.0,))
    with pytest.raises(ValueError, match="not both"):
        student.Args(data=(dataset,), val_speeds=(4.0,), env_kwargs={"speed": 4.0})
