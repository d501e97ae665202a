"""The stress suite: the scripted adversaries, the filter's status counts, the suite's
plan, summary and resume (policies.adversaries, eval.stress, FilterStats)."""

import json
import os

import numpy as np
import pytest

import policies
from eval import stress
from eval.io import read_jsonl
from hunt_env.actions import ACTIONS
from hunt_env.vehicle import VehicleParams, allocation_matrix
from policies.adversaries import (
    ADVERSARIES,
    AlternatingRates,
    FullThrust,
    MaxPitchRate,
    MaxRollRate,
    MaxYawRate,
    RamNearest,
    ZeroThrust,
)
from policies.safety_filter.config import FilterResult
from policies.safety_filter.policy import FILTER_STATUSES, FilterStats

VEHICLE = VehicleParams()  # f_max 11.772 N, hover 2.943 N per motor, rates (6, 6, 3) rad/s


def _obs(**kw):
    """A level, still observation at 2 m (no depth unless given)."""
    obs = {
        "attitude": np.array([1.0, 0.0, 0.0, 0.0], np.float32),
        "gyro": np.zeros(3, np.float32),
        "velocity": np.zeros(3, np.float32),
        "velocity_valid": np.ones(1, np.float32),
        "altitude": np.array([2.0], np.float32),
    }
    obs.update(kw)
    return obs


# --------------------------------------------------------------------------- adversaries
@pytest.mark.parametrize(
    "cls, action_type, expected",
    [
        (FullThrust, "thrusts", [1.0, 1.0, 1.0, 1.0]),
        (FullThrust, "ctbr", [1.0, 0.0, 0.0, 0.0]),
        (ZeroThrust, "thrusts", [-1.0, -1.0, -1.0, -1.0]),
        (ZeroThrust, "ctbr", [-1.0, 0.0, 0.0, 0.0]),
        # ctbr: hover collective 4 x 2.943 N of 4 x 11.772 N -> a0 = -0.5; full rate -> 1
        (MaxRollRate, "ctbr", [-0.5, 1.0, 0.0, 0.0]),
        (MaxPitchRate, "ctbr", [-0.5, 0.0, 1.0, 0.0]),
        (MaxYawRate, "ctbr", [-0.5, 0.0, 0.0, 1.0]),
        # thrusts: the onboard rate loop at zero gyro, motors FL, RL, RR, FR
        (MaxRollRate, "thrusts", [-0.27375826, -0.27375826, -0.7262417, -0.7262417]),
        (MaxPitchRate, "thrusts", [-0.7884109, -0.2115891, -0.2115891, -0.7884109]),
    ],
)
def test_adversary_actions(cls, action_type, expected):
    a = cls(VEHICLE, action_type).act(_obs())
    assert a.dtype == np.float32 and a.shape == (4,)
    np.testing.assert_allclose(a, expected, atol=1e-6)


def test_max_roll_rate_thrusts_is_hover_collective_and_positive_roll_torque():
    a = MaxRollRate(VEHICLE, "thrusts").act(_obs())
    wrench = allocation_matrix(VEHICLE) @ ACTIONS["thrusts"].to_command(VEHICLE, a.astype(float))
    assert wrench[0] == pytest.approx(4 * VEHICLE.hover_thrust, rel=1e-6)  # 11.772 N
    assert wrench[1] == pytest.approx(0.4708, abs=1e-3)  # roll torque [N m]
    np.testing.assert_allclose(wrench[2:], 0.0, atol=1e-9)


def test_alternating_rates_cycle_axes_and_signs():
    p = AlternatingRates(VEHICLE, "ctbr", ctrl_freq=50.0, hold_s=0.25)
    rates = np.array([p.act(_obs())[1:] for _ in range(80)])
    # 0.25 s at 50 Hz: steps 0..12 are phase 0, 13..24 phase 1, ...
    expected_phases = [[1, 0, 0], [0, -1, 0], [0, 0, 1], [-1, 0, 0], [0, 1, 0], [0, 0, -1], [1, 0, 0]]
    for phase, want in enumerate(expected_phases):
        k = int(np.ceil(phase * 12.5))
        np.testing.assert_allclose(rates[k], want, atol=1e-6)
    np.testing.assert_allclose(rates[12], [1, 0, 0])
    np.testing.assert_allclose(rates[13], [0, -1, 0])
    p.reset(0)
    np.testing.assert_allclose(p.act(_obs())[1:], [1, 0, 0])


def _ram():
    from hunt_env.camera import CameraParams

    return RamNearest(VEHICLE, "ctbr", camera=CameraParams())


def test_ram_nearest_aims_at_the_nearest_pixel_off_the_ground():
    ram = _ram()
    cam = ram.camera
    depth = np.zeros((cam.height, cam.width), np.float32)
    depth[24, 48] = 3.0  # right of centre, at the optical axis height: a trunk to the right
    depth[23, 10] = 5.0  # left, further
    depth[47, 32] = 1.0  # bottom row: the ground 1 m ahead
    from controllers.hunt.obstacles import depth_to_points_R

    ground = np.zeros_like(depth)
    ground[47, 32] = 1.0
    altitude = -float(depth_to_points_R(ground, cam, [1, 0, 0, 0], [0, 0, 0])[0, 2])  # the ground exactly there
    p = ram.nearest_point(depth, np.array([1.0, 0, 0, 0]), altitude)
    assert p[0] == pytest.approx(3.08, abs=1e-6)  # 3 m z-depth + the camera's 0.08 m offset
    assert p[1] < -0.5  # to the right (body y is left)
    assert ram.nearest_point(depth, np.array([1.0, 0, 0, 0]), None)[0] == pytest.approx(1.08, abs=1e-6)

    a = ram.act(_obs(depth=depth, altitude=np.array([altitude], np.float32)))
    np.testing.assert_allclose(ram.aim_R, p / np.linalg.norm(p))
    np.testing.assert_allclose(ram.aim_R, [0.90267, -0.43021, -0.01015], atol=1e-5)
    # Forward-right at 4 m/s from rest: pitch forward and roll right (positive rates),
    # turn right (negative yaw rate); the aim dips 1 cm/m, so just under hover collective.
    np.testing.assert_allclose(a, [-0.50414, 0.36434, 0.76445, -0.29650], atol=1e-4)


def test_ram_nearest_without_returns_flies_level_along_the_heading():
    ram = _ram()
    a = ram.act(_obs(depth=np.zeros((48, 64), np.float32)))
    assert ram.aim_R is None
    # Forward acceleration k_v * 4 m/s = 8 m/s^2: pitch forward at hover collective, no roll, no yaw.
    np.testing.assert_allclose(a, [-0.5, 0.0, 0.84265, 0.0], atol=1e-4)


@pytest.mark.parametrize("action_type", ["thrusts", "ctbr"])
def test_adversaries_load_as_module_class_specs(action_type):
    from eval.rollout import make_env

    env = make_env("HuntForest-v0", {"action_type": action_type, "depth_resolution": [16, 12]})
    try:
        obs, _ = env.reset(seed=0)
        for spec in ADVERSARIES:
            pol = policies.load(spec, env)
            pol.reset(0)
            a = pol.act(obs)
            assert a.shape == (4,) and np.all(np.abs(a) <= 1.0), spec
    finally:
        env.close()


# --------------------------------------------------------------------------- filter counts
def _result(status, change=0.0):
    return FilterResult(np.zeros(4, np.float32), status, change, 0.0, 0.1 if status != "pass" else 0.0)


def test_filter_stats_count_every_status():
    stats = FilterStats()
    for status, change in [
        ("pass", 0.0),
        ("pass", 0.0),
        ("filtered", 0.2),
        ("filtered", 0.4),
        ("filtered", 0.0),
        ("infeasible", 1.0),
        ("solver_failed", 0.6),
    ]:
        stats.add(_result(status, change), change_tol=1e-6)
    d = stats.d
    assert {s: d[s] for s in FILTER_STATUSES} == {"pass": 2, "filtered": 3, "infeasible": 1, "solver_failed": 1}
    assert sum(d[s] for s in FILTER_STATUSES) == d["steps"] == 7
    # The keys that were there keep their meaning.
    assert d["interventions"] == 4 and d["brakes"] == 2 and d["qp_solves"] == 5
    assert d["mean_action_change"] == pytest.approx(2.2 / 7)
    assert d["intervention_rate"] == pytest.approx(4 / 7)


# --------------------------------------------------------------------------- the suite
def test_plan_spreads_episodes_evenly_over_cells_on_train_seeds():
    args = stress.Args(episodes=1000, progress=False)
    specs = stress.plan(args)
    assert len(specs) == 1000
    cells = {}
    for s in specs:
        cells.setdefault((s.env_id, s.policy, s.env_kwargs["action_type"]), []).append(s.seed)
    assert len(cells) == 5 * 6 * 2 == 60
    sizes = sorted(len(v) for v in cells.values())
    assert sizes[0] == 16 and sizes[-1] == 17 and sizes.count(17) == 1000 - 60 * 16
    assert all(seeds == list(range(len(seeds))) for seeds in cells.values())  # train seeds 0, 1, ...
    assert all(s.safety_filter and s.env_kwargs["time_limit"] == 10.0 for s in specs)
    # Round-robin: the first 60 episodes are one per cell.
    assert len({(s.env_id, s.policy, s.env_kwargs["action_type"]) for s in specs[:60]}) == 60


def test_args_refuse_test_seeds_and_cell_keywords():
    with pytest.raises(ValueError, match="--suite"):
        stress.Args(suite="test")
    with pytest.raises(ValueError, match="action_type"):
        stress.Args(env_kwargs={"action_type": "ctbr"})
    with pytest.raises(ValueError, match="--tasks"):
        stress.Args(tasks=("HuntMars-v0",))
    with pytest.raises(ValueError, match="thrusts at ctrl_freq 10 Hz"):
        stress.Args(env_kwargs={"ctrl_freq": 10})
    assert stress.Args(env_kwargs={"ctrl_freq": 10}, action_types=("ctbr",)).action_types == ("ctbr",)
    assert stress.Args(env_kwargs={"ctrl_freq": 10}, safety_filter=False).safety_filter is False


def _record(task, policy, action_type, termination, statuses=None, status="ok"):
    metrics = {"termination": termination}
    return {
        "env": task,
        "policy": policy,
        "env_kwargs": {"action_type": action_type},
        "status": status,
        "metrics": metrics if status == "ok" else None,
        **({"filter_stats": {**statuses, "steps": sum(statuses.values())}} if statuses else {}),
    }


def test_summarize_counts_ends_and_statuses():
    st = {"pass": 5, "filtered": 3, "infeasible": 2, "solver_failed": 0}
    records = [
        _record("HuntForest-v0", "random", "ctbr", "flip", st),
        _record("HuntForest-v0", "random", "ctbr", "timeout", st),
        _record("HuntForest-v0", "random", "thrusts", "out_of_bounds", st),
        _record("HuntUrban-v0", "random", "ctbr", "collision", {**st, "solver_failed": 1}),
        _record("HuntUrban-v0", "random", "ctbr", None, status="failed"),
    ]
    s = stress.summarize(records)
    total = s["total"]
    assert total["episodes"] == 5
    assert {k: total[k] for k in stress.END_KEYS} == {
        "collision": 1,
        "floor": 0,
        "flip": 1,
        "out_of_bounds": 1,
        "timeout": 1,
        "success": 0,
        "failed": 1,
    }
    assert total["crashes"] == 2 and total["filter_episodes"] == 4
    assert total["filter"] == {"pass": 20, "filtered": 12, "infeasible": 8, "solver_failed": 1, "steps": 41}
    assert [(c["task"], c["action_type"], c["episodes"]) for c in s["cells"]] == [
        ("HuntForest-v0", "ctbr", 2),
        ("HuntForest-v0", "thrusts", 1),
        ("HuntUrban-v0", "ctbr", 2),
    ]
    assert [(p["action_type"], p["episodes"]) for p in s["policies"]] == [("ctbr", 4), ("thrusts", 1)]
    md = stress.format_markdown(s, "t")
    assert "| **total** |  | 5 | 1 | 0 | 1 | 1 | 1 | 0 | 1 | 20 | 12 | 8 | 1 |" in md
    # The same counts from metrics keys, as the board's metrics may carry them.
    r = _record("HuntForest-v0", "random", "ctbr", "flip")
    r["metrics"].update({f"filter_{k}": v for k, v in st.items()})
    assert stress.filter_counts(r) == {**st, "steps": 10}
    assert stress.filter_counts(_record("HuntForest-v0", "random", "ctbr", "flip")) is None


TINY = ["--tasks", "HuntForest-v0", "--policies", "random,policies.adversaries:ZeroThrust", "--time-limit", "1"]
TINY += ["--env-kwargs", json.dumps({"depth_resolution": [16, 12]}), "--workers", "0", "--no-progress"]


def test_suite_writes_summary_and_resumes(tmp_path):
    out = str(tmp_path / "stress")
    s = stress.main([*TINY, "--episodes", "2", "--out", out])
    total = s["total"]
    assert total["episodes"] == 2 and s["episodes_run"] == 2
    assert sum(total[k] for k in stress.END_KEYS) == 2
    for c in s["cells"]:
        assert sum(c[k] for k in stress.END_KEYS) == c["episodes"] == 1
        if c["filter"] is not None:  # where the records carry the filter's counts
            assert sum(c["filter"][k] for k in FILTER_STATUSES) == c["filter"]["steps"] <= 50  # 1 s at 50 Hz
    for name in ("config.json", "episodes.jsonl", "summary.json", "summary.md"):
        assert os.path.exists(os.path.join(out, name))
    with open(os.path.join(out, "summary.json")) as f:
        written = json.load(f)
    assert set(written["summary"]["total"]) >= {*stress.END_KEYS, "episodes", "crashes", "filter"}
    records = read_jsonl(os.path.join(out, "episodes.jsonl"))
    assert [(r["policy"], r["env_kwargs"]["action_type"], r["seed"]) for r in records] == [
        ("random", "thrusts", 0),
        ("random", "ctbr", 0),
    ]
    assert all(r["safety_filter"] and r["env_kwargs"]["time_limit"] == 1.0 for r in records)

    with pytest.raises(SystemExit, match="--resume"):
        stress.main([*TINY, "--episodes", "3", "--out", out])
    s = stress.main([*TINY, "--episodes", "3", "--out", out, "--resume"])
    assert s["episodes_run"] == 1 and s["total"]["episodes"] == 3
    assert len(read_jsonl(os.path.join(out, "episodes.jsonl"))) == 3
    with pytest.raises(SystemExit, match="time_limit"):
        stress.main([*TINY, "--time-limit", "2", "--episodes", "3", "--out", out, "--resume"])


def test_velocity_cells_fly_random_only():
    """The adversaries command thrusts and body rates: with velocity among the action
    types, only random flies it."""
    specs = stress.plan(stress.Args(episodes=40, action_types=("ctbr", "velocity"), progress=False))
    velocity = {s.policy for s in specs if s.env_kwargs["action_type"] == "velocity"}
    ctbr = {s.policy for s in specs if s.env_kwargs["action_type"] == "ctbr"}
    assert velocity == {"random"} and len(ctbr) == 6


def test_speed_flies_every_policy_from_a_cruise_at_the_set_point():
    specs = stress.plan(stress.Args(episodes=20, tasks=("HuntTraverse-v0",), speed=8.0, progress=False))
    assert {s.env_kwargs["speed"] for s in specs} == {8.0}
    assert {s.policy for s in specs} == {f"cruise:{p}" for p in stress.DEFAULT_POLICIES}
    assert stress._short("cruise:policies.adversaries:FullThrust") == "FullThrust (from cruise)"
    with pytest.raises(ValueError, match="speed"):
        stress.Args(speed=8.0, env_kwargs={"speed": 4.0})
    with pytest.raises(ValueError, match="--speed"):
        stress.Args(speed=50.0)


def test_from_cruise_hands_over_at_the_commanded_speed():
    """The cascade controller flies the lead-in; the adversary takes over at the first step
    the odometry's horizontal speed reaches 90 % of the command."""
    from policies.adversaries import FromCruise

    class Const:
        def __init__(self, a):
            self.a = np.full(4, a, dtype=np.float32)

        def reset(self, seed=None):
            pass

        def act(self, obs):
            return self.a

    policy = FromCruise(Const(0.1), Const(-1.0), dt=0.02)
    obs = {"velocity": np.array([5.0, 0.0, 0.0]), "velocity_valid": np.array([1.0])}
    obs["command"] = np.array([2.0, 8.0, 3.0, 1.0])
    assert policy.act(obs)[0] == pytest.approx(0.1) and policy.handed_over_s is None
    obs["velocity"] = np.array([7.0, 2.0, 0.0])  # 7.3 m/s >= 7.2
    assert policy.act(obs)[0] == -1.0 and policy.handed_over_s == pytest.approx(0.02)
    obs["velocity"] = np.zeros(3)
    assert policy.act(obs)[0] == -1.0  # for good
    policy.reset(0)
    assert policy.handed_over_s is None and policy.act(obs)[0] == pytest.approx(0.1)
    late = FromCruise(Const(0.1), Const(-1.0), dt=0.5, cruise_s=1.0)
    assert [late.act(obs)[0] for _ in range(3)] == pytest.approx([0.1, 0.1, -1.0])  # at most cruise_s
