"""policies.export: the students' ONNX graphs equal torch's StudentPolicy.step within 1e-5,
the command's checks and errors, and their timing in policies.bench."""

from __future__ import annotations

import io
import json
import sys
import zipfile

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

import torch as th

from policies import export
from policies.learned import FORMAT, META_NAME
from policies.students import STATE_DIM, StudentPolicy, build_student

OBS_DIM = STATE_DIM + 12 * 16
OFFSET = [0.1, -0.05, 0.0, 0.3]


def tiny_meta(recurrent: bool, action_type: str = "velocity") -> dict:
    """``hunt_gym.json`` of a small student (16 LSTM units, one 32-wide actor layer)."""
    kwargs = {
        "net_arch": {"pi": [32], "vf": [16]},
        "activation": "relu",
        "action_offset": OFFSET,
        "features_extractor_kwargs": {"encoder": "cnn" if recurrent else "flat", "far": 20.0},
    }
    if recurrent:
        kwargs["features_extractor_kwargs"].update(state_features=16, depth_features=16)
        kwargs["lstm_hidden_size"] = 16
    return {
        "format": FORMAT,
        "method": "bc",
        "env_id": "HuntForest-v0",
        "env_kwargs": {"action_type": action_type},
        "action_type": action_type,
        "obs_dim": OBS_DIM,
        "depth_grid": [12, 16],
        "action_dim": 4,
        "action_offset": OFFSET,
        "net_arch": kwargs["net_arch"],
        "activation": "relu",
        "obs_norm": None,
        "student": {
            "policy_class": "HuntRecurrentPolicy" if recurrent else "HuntMlpPolicy",
            "policy_kwargs": kwargs,
            "recurrent": recurrent,
        },
    }


def tiny_student(recurrent: bool, seed: int = 0) -> StudentPolicy:
    """A small student with non-trivial normalisation and weights."""
    th.manual_seed(seed)
    meta = tiny_meta(recurrent)
    policy = build_student(meta)
    rng = np.random.default_rng(seed)
    policy.features_extractor.set_normalization(rng.normal(0, 1, OBS_DIM), rng.uniform(0.5, 2.0, OBS_DIM))
    return StudentPolicy(policy, meta)


def flat_observations(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    state = rng.normal(0, 2, (n, STATE_DIM))
    depth = rng.uniform(0, 1, (n, 12 * 16))  # 1 - depth / far
    return np.concatenate([state, depth], axis=1).astype(np.float32)


def write_zip(path, meta: dict, state_dict: dict) -> str:
    """A policy zip as policies.learned reads it: ``policy.pth`` and ``hunt_gym.json``."""
    weights = io.BytesIO()
    th.save(state_dict, weights)
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("policy.pth", weights.getvalue())
        archive.writestr(META_NAME, json.dumps(meta))
    return str(path)


@pytest.mark.parametrize("recurrent", [True, False], ids=["recurrent", "mlp"])
def test_onnx_equals_torch_with_carried_state(recurrent):
    student = tiny_student(recurrent)
    ox = export.OnnxStudent(export.student_to_onnx(student.sb3_policy, student.meta))
    flats = flat_observations(20)
    diff = export.compare_onnx(ox, student, flats)
    assert diff["steps"] == 20
    assert diff["action_max_abs_diff"] <= 1e-5 and diff["state_max_abs_diff"] <= 1e-5, diff
    # The graph's interface, and the file's metadata.
    names = [i.name for i in ox.session.get_inputs()], [o.name for o in ox.session.get_outputs()]
    if recurrent:
        assert names == (["obs", "h", "c"], ["action", "h_out", "c_out"])
        assert ox.state_shape == (1, 1, 16)
    else:
        assert names == (["obs"], ["action"])
    assert ox.session.get_inputs()[0].shape == [1, OBS_DIM]
    assert ox.meta["student"] == student.meta["student"] and ox.meta["onnx"]["recurrent"] is recurrent
    # The outputs are the clipped, offset actions, and the state is carried, not reset.
    carried, state = [], None
    for f in flats:
        a, state = ox.step(f, state)
        carried.append(a[0])
    fresh = np.array([ox.step(f)[0][0] for f in flats])
    assert np.all(np.abs(carried) <= 1.0)
    assert (np.abs(np.array(carried) - fresh).max() > 1e-4) == recurrent


def test_torchscript_exporter_gives_the_same_numbers():
    student = tiny_student(True, seed=3)
    ox = export.OnnxStudent(export.student_to_onnx(student.sb3_policy, student.meta, exporter="torchscript"))
    diff = export.compare_onnx(ox, student, flat_observations(20), [i % 10 == 0 for i in range(20)])
    assert max(diff["action_max_abs_diff"], diff["state_max_abs_diff"]) <= 1e-5, diff


def test_predict_and_reset_follow_sb3():
    student = tiny_student(True)
    ox = export.OnnxStudent(export.student_to_onnx(student.sb3_policy, student.meta))
    flats = flat_observations(5)
    state_th = state_ox = None
    for f in flats:
        a_th, state_th = student.predict(f, state_th)
        a_ox, state_ox = ox.predict(f, state_ox)
        np.testing.assert_allclose(a_ox, a_th, atol=1e-5)
        np.testing.assert_allclose(state_ox[0], state_th[0], atol=1e-5)
    a_start, _ = ox.predict(flats[0][None], state_ox, episode_start=np.array([True]))
    np.testing.assert_allclose(a_start, student.predict(flats[0][None])[0], atol=1e-5)
    ox.act(flats[0])
    ox.reset()
    np.testing.assert_allclose(ox.act(flats[0]), student.step(flats[0])[0][0], atol=1e-5)


def test_command_writes_and_checks_a_student_zip(tmp_path):
    import gymnasium as gym

    import hunt_env  # noqa: F401

    student = tiny_student(True)
    path = write_zip(tmp_path / "stu.zip", student.meta, student.sb3_policy.state_dict())
    out = export.main(["--student", path, "--onnx", "--check-steps", "12"])
    assert out["onnx"] == str(tmp_path / "stu.onnx") and out["steps"] == 12 and out["recurrent"]
    assert max(out["action_max_abs_diff"], out["state_max_abs_diff"]) <= 1e-5, out
    # Flown from the file alone, on Dict observations, it acts as the zip's student.
    env = gym.make("HuntForest-v0", action_type="velocity")
    try:
        ox = export.OnnxStudent(out["onnx"], env)
        from policies.learned import load_learned

        torch_student = load_learned(path, env)
        obs, _ = env.reset(seed=5)
        for _ in range(3):
            a = ox.act(obs)
            np.testing.assert_allclose(a, torch_student.act(obs), atol=1e-5)
            obs, *_ = env.step(a)
        # Made for velocity actions: another action type is refused by name.
        with pytest.raises(ValueError, match="action_type='velocity'"):
            export.load_onnx(out["onnx"], gym.make("HuntForest-v0", action_type="ctbr"))
    finally:
        env.close()


def test_a_zip_that_is_not_a_student_is_named(tmp_path, capsys):
    meta = tiny_meta(False)
    del meta["student"]  # the older MLP format
    path = write_zip(tmp_path / "old.zip", meta, {})
    with pytest.raises(SystemExit, match="is not a student of policies.students.*no 'student' entry"):
        export.main(["--student", path, "--onnx"])
    with pytest.raises(SystemExit, match="no such file"):
        export.main(["--student", str(tmp_path / "missing.zip"), "--onnx"])
    with pytest.raises(SystemExit):  # a usage error
        export.main(["--student", path])
    assert "say which format to write: --onnx" in capsys.readouterr().err


def test_missing_onnxruntime_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails
    with pytest.raises(SystemExit, match=r"'onnxruntime'.*pip install -e \.\[onnx\]"):
        export.onnx_session(b"")


def test_bench_times_a_student_in_torch_and_onnxruntime(tmp_path):
    from policies.bench import run

    student = tiny_student(True)
    path = write_zip(tmp_path / "stu.zip", student.meta, student.sb3_policy.state_dict())
    threads = th.get_num_threads()
    try:
        out = run(student=path, steps=8)
    finally:
        th.set_num_threads(threads)
    for key in ("student_infer_ms", "student_eager_infer_ms", "student_act_ms", "onnx_infer_ms", "expert_step_ms"):
        assert out[key] > 0, key
    assert out["expert_to_student_ratio"] == pytest.approx(out["expert_step_ms"] / out["student_infer_ms"])
    assert out["onnx_max_abs_diff"] <= 1e-5
    assert out["action_type"] == "velocity" and out["filter_replay_by_action_type"]["velocity"]["steps"] == out["steps"]
    # The replay the filter's target is set on is the expert's own ctbr flight, flown apart.
    assert out["filter_replay"] is out["filter_replay_by_action_type"]["ctbr"]
    assert out["filter_replay"]["steps"] == 8 and sum(out["filter_replay"]["statuses"].values()) == 8
