"""train.bench: PPO's training throughput beside the single-environment rate."""

import json

import pytest

from train import bench


def test_bench_reports_throughput_and_its_split(capsys):
    out = bench.main(
        ["--env", "HuntForest-v0", "--action-type", "ctbr", "--env-kwargs", json.dumps({"time_limit": 1.0}),
         "--steps", "128", "--n-steps", "64", "--batch-size", "64", "--n-epochs", "1", "--n-envs", "1",
         "--single-steps", "20", "--rollouts", "lockstep", "--json"]
    )  # fmt: skip
    assert out["ppo_steps"] == 128 and out["single_env_steps_per_s"] > 0
    assert out["ppo_steps_per_s"] == pytest.approx(out["ppo_steps"] / out["ppo_wall_s"])
    assert out["ratio_to_ideal"] == pytest.approx(out["ppo_steps_per_s"] / out["single_env_steps_per_s"])
    assert 0 < out["rollout_s"] + out["update_s"] <= out["ppo_wall_s"] * 1.01
    assert out["single_actions"] == "policy" and out["learner_rollout_cpu_s"] > 0
    assert out["rollouts"] == "lockstep" and list(out["by_rollouts"]) == ["lockstep"]
    assert json.loads(capsys.readouterr().out) == out


def test_bench_times_both_rollout_collections_in_one_run():
    out = bench.main(
        ["--env", "HuntForest-v0", "--action-type", "ctbr", "--env-kwargs", json.dumps({"time_limit": 1.0}),
         "--steps", "128", "--n-steps", "64", "--batch-size", "64", "--n-epochs", "1", "--n-envs", "2",
         "--single-steps", "20", "--rollouts", "workers,lockstep", "--json"]
    )  # fmt: skip
    assert out["rollouts"] == "workers" and list(out["by_rollouts"]) == ["workers", "lockstep"]
    for mode, rate in out["by_rollouts"].items():
        assert rate["ppo_steps"] == 128, mode
        assert rate["ratio_to_ideal"] == pytest.approx(rate["ppo_steps_per_s"] / (2 * out["single_env_steps_per_s"]))
    assert out["ppo_steps_per_s"] == out["by_rollouts"]["workers"]["ppo_steps_per_s"]


def test_bad_bench_arguments_name_themselves(capsys):
    with pytest.raises(SystemExit):
        bench.main(["--steps", "0"])
    assert "--steps" in capsys.readouterr().err


def test_single_env_rate_draws_the_initial_policy_or_uniform_actions():
    kwargs = {"action_type": "ctbr", "time_limit": 1.0}
    for actions in ("policy", "uniform"):
        assert bench.single_env_rate("HuntForest-v0", kwargs, 10, actions=actions) > 0
    with pytest.raises(ValueError, match="policy or uniform"):
        bench.single_env_rate("HuntForest-v0", kwargs, 10, actions="gaussian")


def test_bad_rollouts_name_the_option(capsys):
    with pytest.raises(SystemExit):
        bench.main(["--rollouts", "lockstep,async"])
    assert "--rollouts must be lockstep and/or workers, got 'async'" in capsys.readouterr().err


def test_bad_single_actions_name_the_option(capsys):
    with pytest.raises(SystemExit):
        bench.main(["--single-actions", "gaussian"])
    assert "--single-actions" in capsys.readouterr().err
