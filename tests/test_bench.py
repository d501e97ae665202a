"""``python -m hunt_env.bench``: the ``--anchor`` option's arguments and errors, and the
PyFlyt row (where PyFlyt is installed).  No timed assertion: figures live in
docs/benchmarks.md."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from hunt_env import bench


def test_anchor_names_are_checked(capsys):
    with pytest.raises(SystemExit):
        bench.main(["--anchor", "gym-pybullet-drones"])
    assert "--anchor must name anchors of ('pyflyt',), got ['gym-pybullet-drones']" in capsys.readouterr().err


def test_anchor_is_parsed_comma_separated():
    args = bench.parse_args(bench.Args, ["--anchor", "pyflyt", "--env", "HuntForest-v0"])
    assert args.anchor == ("pyflyt",)
    assert bench.parse_args(bench.Args, []).anchor == ()


def test_missing_pyflyt_fails_before_timing_and_says_how_to_install(monkeypatch):
    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "PyFlyt" else real_find_spec(name, *a)
    )
    timed = []
    monkeypatch.setattr(bench, "_in_process", lambda *a: timed.append(a))
    with pytest.raises(RuntimeError) as err:
        bench.main(["--anchor", "pyflyt", "--env", "HuntForest-v0"])
    message = str(err.value)
    assert "PyFlyt/QuadX-Hover-v4" in message and "PyFlyt package" in message
    assert "pip install numba && pip install --no-deps pyflyt==0.29.0" in message
    assert timed == []  # nothing was timed


def test_hunt_rows_carry_the_ratio_to_the_anchor(monkeypatch, capsys):
    monkeypatch.setattr(bench, "check_anchor_available", lambda anchor: None)

    def fake(target, args):  # the rows without their processes
        if target is bench._anchor_worker:
            return {"env": "PyFlyt/QuadX-Hover-v4", "anchor": "pyflyt", "real_time_factor": 20.0}
        env_id, depth, seconds, resets, rate, realism = args
        return {"env": env_id, "depth": depth, "realism": realism, "steps_per_s": 1.0, "real_time_factor": 30.0}

    monkeypatch.setattr(bench, "_in_process", fake)
    bench.main(["--anchor", "pyflyt", "--env", "HuntForest-v0", "--json"])
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert rows[0]["anchor"] == "pyflyt"  # the anchor runs first
    assert [(r["depth"], r["real_time_factor_ratio_to_pyflyt"]) for r in rows[1:]] == [(True, 1.5), (False, 1.5)]


needs_pyflyt = pytest.mark.skipif(
    importlib.util.find_spec("PyFlyt") is None, reason=f"PyFlyt not installed ({bench.ANCHOR_INSTALL['pyflyt']})"
)


@needs_pyflyt
def test_pyflyt_row_times_its_hover_env():
    row = bench.measure_pyflyt(0.5)
    assert row["env"] == "PyFlyt/QuadX-Hover-v4" and row["anchor"] == "pyflyt"
    assert row["version"].startswith("0.29")
    assert row["ctrl_freq"] == pytest.approx(40.0)  # the env's default agent rate
    assert row["physics_freq"] == 240.0
    assert row["steps"] == 20
    # simulated seconds per wall second, from its agent rate
    assert row["real_time_factor"] == pytest.approx(row["steps_per_s"] / 40.0)


def _pyflyt_vertical_acceleration(thrust: float) -> float:
    """Mean vertical acceleration [m/s^2] of PyFlyt's QuadX from 0.5 s to 1.5 s after its
    reset under zero body rates and ``thrust``."""
    import gymnasium as gym
    import PyFlyt.gym_envs  # noqa: F401

    env = gym.make(bench.ANCHORS["pyflyt"])
    try:
        env.reset(seed=0)
        u = env.unwrapped
        velocities = []
        for k in range(60):  # 1.5 s at 40 Hz
            _, _, term, trunc, _ = env.step(np.array([0.0, 0.0, 0.0, thrust]))
            assert not (term or trunc), f"ended at step {k}"
            velocities.append(u.env.state(0)[2][2])
        return (velocities[59] - velocities[19]) / 1.0
    finally:
        env.close()


@needs_pyflyt
def test_pyflyt_hover_action_nearly_holds_the_weight():
    # g = 9.81: under 1 m/s^2 is a thrust within about 5 % of the weight
    assert abs(_pyflyt_vertical_acceleration(bench.PYFLYT_HOVER_THRUST)) < 1.0
    # while the nominal "zero" action of the thrust mode is no thrust: it falls
    with pytest.raises(AssertionError, match="ended at step"):
        _pyflyt_vertical_acceleration(0.0)


def test_paired_ratio_steps_both_presets_alike():
    """Both presets fly the same number of timed steps (the warm-up chunk left out), each
    with a positive CPU cost, and the ratio is ideal's cost over field's."""
    from hunt_env.bench import PAIR_CHUNK, paired_ratio

    out = paired_ratio("HuntTraverse-v0", depth=False, seconds=2 * PAIR_CHUNK / 50.0)
    assert out["steps"] == 2 * PAIR_CHUNK
    us = out["cpu_us_per_step"]
    assert set(us) == {"ideal", "field"} and us["ideal"] > 0.0 and us["field"] > 0.0
    assert out["ratio"] == us["ideal"] / us["field"]
