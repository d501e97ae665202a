"""train.minari_data: the expert's data as Minari datasets.  A tiny collection (two 2 s
HuntForest-v0 episodes) goes to both the npz and Minari; ``minari.load_dataset`` reads
it, rewards and final observations included (checked by replaying the episodes); the
round trip gives back every npz array exactly; an older npz without rewards converts
with NaN there; BC on it trains the same student as BC on the npz; bad ids, existing
ids and interrupted writes are handled."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

minari = pytest.importorskip("minari")

from train import distill, minari_data, student  # noqa: E402

DATASET_ID = "hunt/forest-expert-v0"


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """``train.distill --method collect ... --minari hunt/forest-expert-v0``: the npz and
    the Minari dataset of the same two 2 s episodes, Minari's folder a temporary one."""
    root = str(tmp_path_factory.mktemp("minari_datasets"))
    out = str(tmp_path_factory.mktemp("expert_data"))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", root)
        distill.main(
            ["--method", "collect", "--env", "HuntForest-v0", "--episodes", "2", "--workers", "0", "--out", out,
             "--name", "t", "--env-kwargs", '{"time_limit": 2.0}', "--no-progress", "--minari", DATASET_ID]
        )  # fmt: skip
        yield {"npz": os.path.join(out, "t_data.npz"), "root": root, "out": out}


@pytest.fixture
def datasets_path(collected, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", collected["root"])
    return collected["root"]


def _assert_same_arrays(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # NaN equals NaN here


def test_minari_reads_the_collected_episodes(collected, datasets_path):
    import gymnasium as gym

    import hunt_env

    arrays, meta = distill.load_dataset(collected["npz"])
    dataset = minari.load_dataset(DATASET_ID)
    assert dataset.total_episodes == 2 and dataset.total_steps == len(arrays["obs"]) == 200
    env = gym.make("HuntForest-v0", action_type="ctbr")
    try:
        assert dataset.observation_space == hunt_env.FlattenHuntObservation(env).observation_space
        assert dataset.action_space == env.action_space
    finally:
        env.close()
    assert dataset.env_spec.id == "HuntForest-v0" and dataset.env_spec.kwargs["time_limit"] == 2.0
    for e, episode in enumerate(dataset.iterate_episodes()):
        rows = arrays["episode"] == e
        n = int(rows.sum())
        assert episode.observations.shape == (n + 1, 218) and episode.actions.shape == (n, 4)
        np.testing.assert_array_equal(episode.observations[:n], arrays["obs"][rows])
        np.testing.assert_array_equal(episode.observations[n], arrays["ep_final_obs"][e])  # the final observation
        assert np.all(np.isfinite(episode.observations)) and np.all(np.isfinite(episode.rewards))
        np.testing.assert_array_equal(episode.rewards, arrays["rewards"][rows])
        np.testing.assert_array_equal(episode.actions, arrays["actions"][rows])
        assert list(episode.truncations) == [False] * (n - 1) + [True] and not episode.terminations.any()  # timeout
        assert sorted(episode.infos) == ["expert_acted", "step", "tracking", "velocity_actions"]
        np.testing.assert_array_equal(episode.infos["step"][:, 0], np.arange(n + 1))
        np.testing.assert_array_equal(episode.infos["velocity_actions"][:n], arrays["velocity_actions"][rows])
    episode_meta = list(dataset.storage.get_episode_metadata(dataset.episode_indices))
    assert [m["seed"] for m in episode_meta] == [0, 1] and [m["round"] for m in episode_meta] == [0, 0]
    assert [m["speed"] for m in episode_meta] == [None, None]  # the task's own speed
    assert [m["return"] for m in episode_meta] == [float(r) for r in arrays["ep_return"]]
    for episode, m in zip(dataset.iterate_episodes(), episode_meta, strict=True):
        assert abs(float(np.sum(episode.rewards, dtype=np.float64)) - m["return"]) <= 1e-5 * max(1.0, abs(m["return"]))
    hunt = dataset.storage.metadata["hunt"]
    assert hunt["meta"] == meta and hunt["meta"]["obs_dim"] == 218 and hunt["meta"]["depth_grid"] == [12, 16]
    assert hunt["expert_config"]["spec"] == "hunt" and hunt["expert_config"]["config"]["heading"] == "takeoff"
    assert hunt["command"].startswith("python -m train.distill --method collect --env HuntForest-v0")
    assert f"--minari {DATASET_ID}" in hunt["command"] and hunt["collection_config"]["episodes"] == 2
    assert hunt["package_version"] == hunt_env.__version__
    history = json.load(open(os.path.join(collected["out"], "t_history.json")))
    assert history["minari"] == DATASET_ID and history["dataset"] == collected["npz"]


def test_the_rewards_and_final_observation_are_the_episodes_own(collected, datasets_path):
    """Replaying each collected episode (its seed, the labels the expert flew without
    noise) in a fresh environment gives the same observation rows, the dataset's
    per-step rewards exactly, and its last observation row: the flattened observation
    after the last step."""
    import gymnasium as gym

    import hunt_env

    arrays, _ = distill.load_dataset(collected["npz"])
    assert arrays["rewards"].dtype == np.float32 and arrays["rewards"].shape == arrays["episode"].shape
    assert arrays["ep_final_obs"].dtype == np.float32 and arrays["ep_final_obs"].shape == (2, 218)
    episodes = list(minari.load_dataset(DATASET_ID).iterate_episodes())
    env = gym.make("HuntForest-v0", time_limit=2.0, action_type="ctbr")
    flatten = hunt_env.FlattenHuntObservation(env)
    try:
        for e, seed in enumerate(arrays["ep_seed"]):
            rows = arrays["episode"] == e
            obs, _ = env.reset(seed=int(seed))
            seen, rewards, done = [], [], False
            for action in arrays["actions"][rows]:  # noise_std 0: the executed action is the label
                assert not done
                seen.append(flatten.observation(obs))
                obs, reward, terminated, truncated, _ = env.step(action)
                rewards.append(reward)
                done = terminated or truncated
            assert done
            np.testing.assert_array_equal(np.asarray(seen, np.float32), arrays["obs"][rows])
            np.testing.assert_array_equal(np.asarray(rewards, np.float32), arrays["rewards"][rows])
            final = np.asarray(flatten.observation(obs), np.float32)
            np.testing.assert_array_equal(arrays["ep_final_obs"][e], final)
            np.testing.assert_array_equal(episodes[e].observations[-1], final)
            assert abs(float(np.sum(rewards)) - float(arrays["ep_return"][e])) <= 1e-5 * max(1.0, abs(sum(rewards)))
    finally:
        env.close()


def test_the_round_trip_is_exact(collected, datasets_path, tmp_path):
    """npz -> Minari (collected) -> arrays, and on through both converter directions:
    every array equal, dtype and shape included, and the same meta."""
    arrays, meta = distill.load_dataset(collected["npz"])
    assert "rewards" in arrays and "ep_final_obs" in arrays
    back, back_meta = minari_data.read_minari(DATASET_ID)
    _assert_same_arrays(arrays, back)
    assert back_meta == meta
    npz = str(tmp_path / "back_data.npz")
    minari_data.main(["--source", f"minari:{DATASET_ID}", "--to", npz])
    _assert_same_arrays(arrays, distill.load_dataset(npz)[0])
    assert distill.load_dataset(npz)[1] == meta
    minari_data.main(["--source", npz, "--to", "hunt/forest-expert-v1"])
    _assert_same_arrays(arrays, minari_data.read_minari("hunt/forest-expert-v1")[0])
    minari.delete_dataset("hunt/forest-expert-v1")


def test_the_round_trip_keeps_what_an_older_dataset_lacks(datasets_path, tmp_path):
    """A dataset without ``tracking``, ``velocity_actions``, ``ep_speed``, ``rewards`` and
    ``ep_final_obs``, with a drawn speed, a crash termination and a DAgger round: NaN
    rewards and last observation rows in Minari, and back as it was."""
    episodes = [
        {"obs": np.random.default_rng(k).normal(size=(n, 218)).astype(np.float32),
         "actions": np.full((n, 4), 0.1 * k, np.float32), "expert_acted": np.arange(n) % 2, "seed": 5 + k, "round": k,
         "beta": 0.25, "return": -1.5 * k, "success": k == 1, "termination": term, "steps": n, "speed": speed}
        for k, (n, term, speed) in enumerate([(3, "collision", 4.5), (1, "success", float("nan")), (2, "None", 2.0)])
    ]  # fmt: skip
    path = str(tmp_path / "old_data.npz")
    distill.save_dataset(path, episodes, {"env_id": "HuntForest-v0", "action_type": "ctbr", "obs_dim": 218})
    with np.load(path) as f:
        kept = {k: f[k] for k in f.files if k not in ("ep_speed", "meta")}
        kept["meta"] = f["meta"]
    np.savez(path, **kept)  # an older layout, without ep_speed
    arrays, meta = distill.load_dataset(path)
    assert "tracking" not in arrays and "velocity_actions" not in arrays and "ep_speed" not in arrays
    assert "rewards" not in arrays and "ep_final_obs" not in arrays
    minari_data.write_minari("hunt/forest-expert-v7", arrays, meta)
    back, back_meta = minari_data.read_minari("hunt/forest-expert-v7")
    _assert_same_arrays(arrays, back)
    assert back_meta == meta
    dataset = minari.load_dataset("hunt/forest-expert-v7")
    ends = [(bool(e.terminations[-1]), bool(e.truncations[-1])) for e in dataset.iterate_episodes()]
    assert ends == [(True, False), (True, False), (False, False)]  # crash, success, no termination recorded
    for e, episode in enumerate(dataset.iterate_episodes()):
        assert len(episode.rewards) == len(episode.actions) == [3, 1, 2][e] and np.all(np.isnan(episode.rewards))
        assert np.all(np.isnan(episode.observations[-1])) and np.all(np.isfinite(episode.observations[:-1]))
    minari.delete_dataset("hunt/forest-expert-v7")


def _student_argv(data: str, out: str) -> list[str]:
    return ["--data", data, "--method", "bc", "--arch", "mlp", "--action-type", "velocity", "--epochs", "2",
            "--val-episodes", "0", "--out", out, "--no-progress", "--net-arch", "32", "--batch-size", "64"]  # fmt: skip


def test_bc_on_the_minari_dataset_equals_bc_on_the_npz(collected, datasets_path, tmp_path):
    """Same data, same seed: ``load_task_data`` gives equal episodes and
    ``python -m train.student --data minari:<id>`` trains bitwise the same weights."""
    import torch as th
    from stable_baselines3.common.save_util import load_from_zip_file

    a, metas_a = student.load_task_data([collected["npz"]], "velocity")
    b, metas_b = student.load_task_data([f"minari:{DATASET_ID}"], "velocity")
    assert metas_a == metas_b and len(a) == len(b) == 2
    for ea, eb in zip(a, b, strict=True):
        assert sorted(ea) == sorted(eb)
        for k in ea:
            np.testing.assert_array_equal(ea[k], eb[k], err_msg=k)
    zips = []
    for name, data in (("npz", collected["npz"]), ("minari", f"minari:{DATASET_ID}")):
        out = str(tmp_path / name)
        student.main(_student_argv(data, out))
        zips.append(load_from_zip_file(os.path.join(out, "bc_all_velocity_mlp.zip"), load_data=False)[1]["policy"])
    assert sorted(zips[0]) == sorted(zips[1])
    for k in zips[0]:
        assert th.equal(zips[0][k], zips[1][k]), k


def test_a_bad_id_is_refused_naming_the_argument(collected, datasets_path):
    with pytest.raises(ValueError, match=r"--minari 'forest-expert': a HUNT Minari dataset id reads hunt/<task>"):
        distill.Args(minari="forest-expert")
    with pytest.raises(ValueError, match=r"--minari 'hunt/jungle-expert-v0'.*one of forest, urban"):
        distill.Args(minari="hunt/jungle-expert-v0")
    with pytest.raises(ValueError, match=r"names the urban task but the data is HuntForest-v0's; use hunt/forest-exp"):
        distill.Args(env="HuntForest-v0", minari="hunt/urban-expert-v0")
    assert distill.Args(env="HuntUrban-v0", minari="hunt/urban-expert-v3").minari == "hunt/urban-expert-v3"
    with pytest.raises(ValueError, match=r"--data 'hunt/forest_expert-v0'"):
        student.load_task_data(["minari:hunt/forest_expert-v0"], "velocity")
    with pytest.raises(FileNotFoundError, match=r"--data minari:hunt/canopy-expert-v0: no such Minari dataset.*local"):
        student.load_task_data(["minari:hunt/canopy-expert-v0"], "velocity")
    with pytest.raises(FileNotFoundError, match=r"--data 'nowhere_data.npz': no such file .*minari:hunt/<task>"):
        student.load_task_data(["nowhere_data.npz"], "velocity")
    with pytest.raises(SystemExit):  # a usage error: both sides npz
        minari_data.main(["--source", "a_data.npz", "--to", "b_data.npz"])


def test_an_existing_id_is_refused_unless_overwriting(collected, datasets_path, tmp_path):
    arrays, meta = distill.load_dataset(collected["npz"])
    with pytest.raises(FileExistsError, match="a Minari dataset of that id exists.*pass --minari-overwrite"):
        minari_data.write_minari(DATASET_ID, arrays, meta)
    out = tmp_path / "refused"
    argv = ["--method", "collect", "--episodes", "1", "--workers", "0", "--out", str(out), "--minari", DATASET_ID]
    with pytest.raises(SystemExit, match="pass --minari-overwrite to replace it"):
        distill.main(argv)
    assert not out.exists()  # refused before anything was flown or written
    with pytest.raises(SystemExit, match="pass --overwrite to replace it"):
        minari_data.main(["--source", collected["npz"], "--to", DATASET_ID])
    # Overwriting replaces it: the first episode only, then the whole dataset back.
    first = {k: v[: 100 if len(v) == 200 else 1] for k, v in arrays.items()}
    minari_data.write_minari(DATASET_ID, first, meta, overwrite=True)
    assert minari.load_dataset(DATASET_ID).total_episodes == 1
    minari_data.write_minari(DATASET_ID, arrays, meta, overwrite=True)
    _assert_same_arrays(arrays, minari_data.read_minari(DATASET_ID)[0])
    assert not [d for d in os.listdir(datasets_path) if d.startswith(".staging-")]


def test_an_interrupted_write_leaves_no_dataset(collected, datasets_path, monkeypatch):
    """Interrupted after Minari wrote every episode, before the move into place: no
    dataset under the new id, an overwritten one intact, no staging folder left."""
    arrays, meta = distill.load_dataset(collected["npz"])

    def interrupted(namespace):
        raise KeyboardInterrupt

    monkeypatch.setattr(minari_data, "_ensure_namespace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        minari_data.write_minari("hunt/forest-expert-v9", arrays, meta)
    assert not os.path.exists(os.path.join(datasets_path, "hunt", "forest-expert-v9"))
    assert "hunt/forest-expert-v9" not in minari.list_local_datasets()
    with pytest.raises(KeyboardInterrupt):
        minari_data.write_minari(DATASET_ID, {k: v[:1] for k, v in arrays.items()}, meta, overwrite=True)
    _assert_same_arrays(arrays, minari_data.read_minari(DATASET_ID)[0])
    assert not [d for d in os.listdir(datasets_path) if d.startswith(".staging-")]
