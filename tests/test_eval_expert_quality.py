"""eval.expert_quality: one section and one folder set per realism preset."""

import json
import os

import pytest

from eval import expert_quality


def _summary(success: float) -> dict:
    rates = {k: {"rate": success if k == "success" else 0.0} for k in ("success", "crash", "timeout", "failed")}
    metrics = {k: {"mean": 1.0} for k in expert_quality.TABLE_I_COLUMNS}
    return {"summary": {"rates": rates, "episodes": 5, "terminations": {}, "metrics": metrics}}


def test_every_item_runs_under_each_realism_in_its_own_folder(tmp_path, monkeypatch):
    calls = []

    def fake_run(out, env, episodes, env_kwargs=None, workers=2):
        calls.append((os.path.relpath(out, tmp_path), env, episodes, env_kwargs))
        return _summary(0.5 if "field" in (env_kwargs or {}).get("realism", "") else 1.0)

    monkeypatch.setattr(expert_quality, "_run", fake_run)
    monkeypatch.setattr(expert_quality, "_collisions", lambda out: 0)
    for name in ("displacement_errors", "lateral_errors"):
        monkeypatch.setattr(expert_quality, name, lambda out: {"samples": 0})
    monkeypatch.setattr(expert_quality, "canopy_figures", lambda out: {"speed_mean": 4.0})
    res = expert_quality.main(["--out", str(tmp_path), "--quick"])
    assert list(res) == ["ideal", "field"]
    assert res["ideal"]["forest"]["rates"]["success"] == 1.0 and res["field"]["forest"]["rates"]["success"] == 0.5
    ideal = [c for c in calls if not c[0].startswith("field")]
    field = [c for c in calls if c[0].startswith("field")]
    assert len(ideal) == len(field) == 9  # forest, traverse, 4 sweep points, urban, pursuit, canopy
    assert ideal[0] == ("forest", "HuntForest-v0", 5, {})
    assert field[0] == (os.path.join("field", "forest"), "HuntForest-v0", 5, {"realism": "field"})
    assert (
        os.path.join("field", "urban"),
        "HuntUrban-v0",
        5,
        {**expert_quality.URBAN_KWARGS, "realism": "field"},
    ) in field
    with open(tmp_path / "quality.json") as f:
        assert json.load(f)["field"]["canopy"]["speed_mean"] == 4.0


def test_realism_must_name_presets():
    with pytest.raises(ValueError, match="realism"):
        expert_quality.Args(realism=("lab",))
    with pytest.raises(ValueError, match="at least one"):
        expert_quality.Args(realism=())


def test_collisions_count_collision_endings_only(tmp_path):
    ends = ["success", "collision", "flip", "floor", "collision", "out_of_bounds"]
    with open(tmp_path / "episodes.jsonl", "w") as f:
        for k, end in enumerate(ends):
            f.write(json.dumps({"seed": k, "metrics": {"termination": end, "crash": end != "success"}}) + "\n")
        f.write(json.dumps({"seed": 9, "metrics": None, "status": "error"}) + "\n")
    assert expert_quality._collisions(str(tmp_path)) == 2


def test_items_run_only_the_named_ones_and_keep_the_others_figures(tmp_path, monkeypatch):
    calls = []

    def fake_run(out, env, episodes, env_kwargs=None, workers=2):
        calls.append(env)
        return _summary(0.8)

    monkeypatch.setattr(expert_quality, "_run", fake_run)
    monkeypatch.setattr(expert_quality, "_collisions", lambda out: 1)
    monkeypatch.setattr(expert_quality, "canopy_figures", lambda out: {"speed_mean": 3.9})
    with open(tmp_path / "quality.json", "w") as f:
        json.dump({"field": {"urban": {"kept": 1}, "forest": {"old": 1}}, "ideal": {"pursuit": {"kept": 2}}}, f)
    expert_quality.main(["--out", str(tmp_path), "--realism", "field", "--items", "forest,canopy"])
    assert calls == ["HuntForest-v0", "HuntCanopy-v0"]
    with open(tmp_path / "quality.json") as f:
        q = json.load(f)
    assert q["field"]["forest"]["collisions"] == 1 and "old" not in q["field"]["forest"]
    assert q["field"]["canopy"]["speed_mean"] == 3.9 and q["field"]["urban"] == {"kept": 1}
    assert q["ideal"] == {"pursuit": {"kept": 2}}
    with pytest.raises(ValueError, match="items"):
        expert_quality.Args(items=("lake",))


def test_displacement_after_settling_starts_at_the_first_step_inside_the_tolerance():
    import numpy as np

    t = np.arange(0.0, 10.0, 0.5)  # 20 steps; tracking from t = 1 s
    mode = np.array(["loiter", "loiter"] + ["track"] * 18)
    # horizontal distance to the target: 20 m approaching to 10 m by t = 5 s, held after,
    # one excursion of 0.8 m at t = 8 s; the height holds d_z = 10 exactly.
    dist = np.where(t < 5.0, 20.0 - 2.0 * t, 10.0)
    dist[t == 8.0] = 10.8
    p_W = np.column_stack([dist, np.zeros_like(t), np.full_like(t, 10.0)])
    tr = {"t": t, "mode": mode, "p_W": p_W, "target_p_W": np.zeros_like(p_W), "command": [12.0, 5.0, 10.0, 10.0]}
    fig = expert_quality.displacement_figures([tr])
    # from 3 s after the switch (t >= 4): 12 steps, outside at t = 4 and 4.5 (2 and 1 m off) and 8
    assert fig["samples"] == 12 and fig["within_0.5m_fraction"] == pytest.approx(9 / 12)
    # settled from the first inside step, t = 5 (4 s after the switch): 10 steps, one out
    assert fig["settled_samples"] == 10 and fig["within_0.5m_fraction_settled"] == pytest.approx(0.9)
    assert fig["settle_time_mean_s"] == pytest.approx(4.0)
