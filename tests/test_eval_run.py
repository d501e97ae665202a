"""eval.run end to end: outputs, resume, failing policies, the report, the Ray backend."""

import json
import os
import time

import numpy as np
import pytest

from eval import report as eval_report
from eval import run as eval_run
from eval.io import read_jsonl
from eval.metrics import TIMING_KEYS
from eval.rollout import EpisodeSpec, run_episodes
from policies.baselines import HoverPolicy

SMALL = {"time_limit": 2.0, "depth_resolution": [16, 12]}


def _run(tmp_path, name, *extra, policy="hover", episodes=2, env="HuntForest-v0", kwargs=SMALL):
    out = str(tmp_path / name)
    argv = [
        "--env",
        env,
        "--policy",
        policy,
        "--episodes",
        str(episodes),
        "--out",
        out,
        "--env-kwargs",
        json.dumps(kwargs),
        "--workers",
        "2",
        "--no-progress",
        *extra,
    ]
    return out, eval_run.main(argv)


class MisbehavingPolicy:
    """Hovers, or fails in the way its seed picks (seed % 5): 0 raises, 1 returns NaN,
    2 kills its process, 3 hangs, 4 flies properly."""

    def __init__(self, hover):
        self.hover = hover

    @classmethod
    def for_env(cls, env):
        return cls(HoverPolicy.for_env(env))

    def reset(self, seed=None):
        self.kind = seed % 5
        self.steps = 0
        self.hover.reset(seed)

    def act(self, observation):
        self.steps += 1
        if self.steps == 5:
            if self.kind == 0:
                raise RuntimeError("policy bug at step 5")
            if self.kind == 1:
                return np.array([0.0, np.nan, 0.0, 0.0], np.float32)
            if self.kind == 2:
                os._exit(3)
            if self.kind == 3:
                time.sleep(60.0)
        return self.hover.act(observation)


def test_run_writes_records_summary_config_and_resumes(tmp_path, capsys):
    out, summary = _run(tmp_path, "hover")
    records = read_jsonl(os.path.join(out, "episodes.jsonl"))
    assert sorted(r["seed"] for r in records) == [2_000_000, 2_000_001]
    assert all(r["status"] == "ok" and r["metrics"]["outcome"] == "timeout" for r in records)
    with open(os.path.join(out, "summary.json")) as f:
        written = json.load(f)
    assert written["summary"]["episodes"] == 2 and written["summary"]["rates"]["timeout"]["rate"] == 1.0
    assert written["summary"] == json.loads(json.dumps(summary))
    with open(os.path.join(out, "config.json")) as f:
        config = json.load(f)
    assert config["policy"] == "hover" and config["seeds"] == [2_000_000, 2_000_001]
    assert os.path.exists(os.path.join(out, "trajectories", "seed-2000000.npz"))
    assert "timeout" in capsys.readouterr().out  # the printed table

    # Resume: nothing left to run; a longer run runs only the new seed.
    _run(tmp_path, "hover", "--resume")
    assert len(read_jsonl(os.path.join(out, "episodes.jsonl"))) == 2
    _, summary = _run(tmp_path, "hover", "--resume", episodes=3)
    assert [r["seed"] for r in read_jsonl(os.path.join(out, "episodes.jsonl"))][2:] == [2_000_002]
    assert summary["episodes"] == 3
    with pytest.raises(SystemExit, match="already holds a run"):
        _run(tmp_path, "hover")
    with pytest.raises(SystemExit, match="holds a different run .*policy"):
        _run(tmp_path, "hover", "--resume", policy="random")

    # A partial last line (an interrupted write) is dropped and repaired on resume.
    path = os.path.join(out, "episodes.jsonl")
    with open(path, "a") as f:
        f.write('{"seed": 2000003, "stat')
    _run(tmp_path, "hover", "--resume", episodes=3)
    assert len(read_jsonl(path)) == 3

    # The report: one PNG per episode.
    pngs = eval_report.main([out, "--seeds", "2000000,2000001"])
    assert [os.path.basename(p) for p in pngs] == ["seed-2000000.png", "seed-2000001.png"]
    with open(pngs[0], "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_run_with_the_expert(tmp_path):
    out, summary = _run(tmp_path, "hunt", policy="hunt")
    records = read_jsonl(os.path.join(out, "episodes.jsonl"))
    assert len(records) == 2 and all(r["status"] == "ok" for r in records)
    m = records[0]["metrics"]
    assert m["nmpc_failed"] is not None and m["policy_ms_mean"] > 0 and m["velocity_max"] > 0.5
    assert summary["rates"]["failed"]["count"] == 0


def test_failing_policies_are_failed_episodes_and_the_run_goes_on(tmp_path):
    out, summary = _run(tmp_path, "bad", "--episode-timeout", "10", policy=f"{__name__}:MisbehavingPolicy", episodes=5)
    records = {r["seed"] % 5: r for r in read_jsonl(os.path.join(out, "episodes.jsonl"))}
    assert len(records) == 5
    assert (
        records[0]["status"] == "failed"
        and "policy.act at step 4: RuntimeError: policy bug at step 5" in records[0]["error"]
    )
    assert "Traceback" in records[0]["traceback"]
    assert records[1]["status"] == "failed" and "non-finite action at step 4: action[1]" in records[1]["error"]
    assert records[2]["status"] == "failed" and "worker process died (exit code 3)" in records[2]["error"]
    assert records[3]["status"] == "failed" and "wall-time limit of 10 s" in records[3]["error"]
    assert records[4]["status"] == "ok" and records[4]["metrics"]["outcome"] == "timeout"
    assert records[0]["metrics"]["steps"] == 4 and records[0]["metrics"]["outcome"] is None  # partial metrics kept
    assert summary["rates"]["failed"]["count"] == 4 and summary["rates"]["timeout"]["count"] == 1
    assert len(summary["errors"]) == 4


def test_bad_arguments_are_clear(tmp_path, capsys):
    with pytest.raises(SystemExit, match=r"unknown policy spec 'expert'; known: .*hunt"):
        _run(tmp_path, "x", policy="expert")
    with pytest.raises(SystemExit, match="speed must be in"):
        _run(tmp_path, "x", kwargs={"speed": -1})
    with pytest.raises(SystemExit) as exc:  # a usage error: status 2, the message on stderr
        _run(tmp_path, "x", episodes=0)
    assert exc.value.code == 2 and "--episodes must be >= 1, got 0" in capsys.readouterr().err


def test_safety_filter_flag(tmp_path):
    out, summary = _run(tmp_path, "safe", "--safety-filter", policy="hunt", episodes=1)
    (record,) = read_jsonl(os.path.join(out, "episodes.jsonl"))
    assert record["status"] == "ok" and record["safety_filter"]
    m = record["metrics"]
    assert 0.0 <= m["filter_intervention_rate"] <= 1.0 and m["filter_mean_action_change"] >= 0.0
    assert m["nmpc_failed"] is not None  # the wrapped expert's counters reach the metrics


def test_ray_backend_gives_the_process_backend_results():
    pytest.importorskip("ray", reason="ray is not installed (pip install 'hunt-gym[ray]')")
    specs = [EpisodeSpec("HuntForest-v0", p, s, SMALL) for p, s in (("hunt", 2_000_000), ("random", 2_000_001))]

    def by_key(backend):
        return {r["key"]: r for r in run_episodes(specs, workers=2, backend=backend, progress=False)}

    proc, ray_ = by_key("process"), by_key("ray")
    assert proc.keys() == ray_.keys()
    for key in proc:
        a, b = proc[key]["metrics"], ray_[key]["metrics"]
        assert proc[key]["status"] == ray_[key]["status"] == "ok"
        for k in a:
            if k not in TIMING_KEYS:
                assert a[k] == b[k], (key, k)


class ObservingHover:
    """Hovers and keeps what the loop hands it after the last step (``observe_final``),
    counting the calls; no ``episode_data``."""

    def __init__(self, hover):
        self.hover = hover

    def reset(self, seed=None):
        self.hover.reset(seed)
        self.actions, self.final, self.final_calls = [], None, 0

    def act(self, observation):
        action = np.asarray(self.hover.act(observation), np.float32)
        self.actions.append(action)
        return action

    def observe_final(self, observation):
        self.final, self.final_calls = observation, self.final_calls + 1


class GatheringHover(ObservingHover):
    """:class:`ObservingHover` that gathers its executed actions (``episode_data``)."""

    def episode_data(self):
        return {"actions": np.asarray(self.actions)}


def test_a_gathering_policy_gets_the_rewards_and_the_final_observation():
    """The loop adds the per-step rewards to a data-gathering policy's episode data and
    hands it the observation after the last step, which a replay of its actions in a
    fresh environment reproduces; a policy without ``episode_data`` gets neither."""
    import gymnasium as gym

    from eval.rollout import run_episode

    kwargs = {"time_limit": 1.0, "depth": False}
    holder = {}

    def factory(env):
        holder["policy"] = GatheringHover(HoverPolicy.for_env(env))  # the loop wraps it (PolicyAdapter)
        return holder["policy"]

    record = run_episode(EpisodeSpec("HuntForest-v0", "gathering", 3, kwargs, policy_factory=factory))
    assert record["status"] == "ok", record["error"]
    data, n = record["episode_data"], record["metrics"]["steps"]
    assert sorted(data) == ["actions", "rewards"] and data["actions"].shape == (n, 4)
    assert data["rewards"].dtype == np.float32 and data["rewards"].shape == (n,)
    assert abs(float(np.sum(data["rewards"], dtype=np.float64)) - record["metrics"]["return"]) <= 1e-5 * max(
        1.0, abs(record["metrics"]["return"])
    )
    policy = holder["policy"]
    assert policy.final_calls == 1
    env = gym.make("HuntForest-v0", **kwargs)
    try:
        obs, _ = env.reset(seed=3)
        rewards = []
        for action in data["actions"]:
            obs, reward, terminated, truncated, _ = env.step(action)
            rewards.append(reward)
        assert terminated or truncated
    finally:
        env.close()
    np.testing.assert_array_equal(np.asarray(rewards, np.float32), data["rewards"])
    assert sorted(obs) == sorted(policy.final)
    for key in obs:
        np.testing.assert_array_equal(policy.final[key], obs[key], err_msg=key)

    holder.clear()

    def plain_factory(env):
        holder["policy"] = ObservingHover(HoverPolicy.for_env(env))
        return holder["policy"]

    plain = run_episode(EpisodeSpec("HuntForest-v0", "plain", 3, kwargs, policy_factory=plain_factory))
    assert plain["status"] == "ok" and "episode_data" not in plain and holder["policy"].final_calls == 0
