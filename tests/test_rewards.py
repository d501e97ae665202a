"""Rewards: every success out-earns every timeout, and every timeout every crash, on
scripted episodes of the environment and on synthetic search episodes of the task."""

import math

import gymnasium as gym
import numpy as np
import pytest

import hunt_env  # noqa: F401  (registers the environments)
from hunt_env.tasks import TASKS, SearchTask, TraverseTask, make_task


def _fly(env, seed: int, action) -> tuple[float, str]:
    env.reset(seed=seed)
    ret, reason = 0.0, None
    for _ in range(100_000):
        _, reward, terminated, truncated, info = env.step(action)
        ret += reward
        if terminated or truncated:
            reason = info["termination"]
            break
    return ret, reason


@pytest.mark.parametrize("task", [TraverseTask, SearchTask])
def test_the_weights_order_the_outcomes(task):
    b = task.return_bounds()
    assert b["crash"][1] < b["timeout"][0] and b["timeout"][1] < b["success"][0]
    assert b["timeout"] == pytest.approx((-2.4, 1.0) if task is TraverseTask else (-2.4, 2.0))


def test_scripted_traverse_episodes_crash_below_hover_below_success():
    """In a sparse forest (seeds 0 and 1 of density 0.01): flying straight at twice the
    commanded speed into the tree on seed 0's path, cutting the thrust (a floor strike),
    hovering to the time limit, and flying straight to the goal on seed 1."""
    kw = {"density": 0.01, "time_limit": 20.0, "speed": 4.0, "depth": False}
    straight = np.array([0.4, 0.0, 0.0, 0.0], np.float32)  # 4 m/s of the 10 m/s forward limit
    vel = gym.make("HuntTraverse-v0", action_type="velocity", **kw)
    ctbr = gym.make("HuntTraverse-v0", action_type="ctbr", **kw)
    episodes = {
        "tree": _fly(vel, 0, 2.0 * straight),
        "floor": _fly(ctbr, 1, np.array([-1.0, 0.0, 0.0, 0.0], np.float32)),
        "hover": _fly(vel, 1, np.zeros(4, np.float32)),
        "goal": _fly(vel, 1, straight),
    }
    reasons = {k: v[1] for k, v in episodes.items()}
    assert reasons == {"tree": "collision", "floor": "floor", "hover": "timeout", "goal": "success"}
    ret = {k: v[0] for k, v in episodes.items()}
    assert max(ret["tree"], ret["floor"]) < ret["hover"] < ret["goal"]
    bounds = TraverseTask.return_bounds()
    for name, outcome in (("tree", "crash"), ("floor", "crash"), ("hover", "timeout"), ("goal", "success")):
        lo, hi = bounds[outcome]
        assert lo <= ret[name] <= hi, (name, ret[name])
    assert ret["hover"] == pytest.approx(0.0, abs=0.05)  # no progress, at the loiter altitude
    assert ret["goal"] > 10.5  # the bonus plus most of the progress term (15.5 s of 20 s)


def _search_return(states, spec=TASKS["HuntForest-v0"], dt=0.02, crash_at=None):
    """Return of a synthetic search episode: ``states(t) -> (p_W, v_W, confidence)``,
    the target at the origin of the standoff, crashing at ``crash_at`` [s] if given."""
    task = make_task(spec, dt)

    class _Scene:
        start = (0.0, 0.0, spec.altitude)

    task.reset(_Scene, 0.0)
    target = np.array([30.0, 0.0, 0.0])
    ret, n = 0.0, int(round(spec.time_limit / dt))
    for k in range(1, n + 1):
        t = k * dt
        if crash_at is not None and t >= crash_at:
            return ret + task.crash().reward, "crash"
        p, v, conf = states(t, target)
        out = task.step(t, p, v, np.zeros(3), target, conf)
        ret += out.reward
        if out.terminated:
            return ret, "success"
    return ret, "timeout"


def test_search_episodes_order_whatever_the_flight():
    spec = TASKS["HuntForest-v0"]
    fast = lambda t, _: (np.array([8.0 * t, 0.0, spec.altitude]), np.array([8.0, 0.0, 0.0]), 0.0)  # noqa: E731
    hover = lambda t, _: (np.array([0.0, 0.0, spec.altitude]), np.zeros(3), 0.0)  # noqa: E731
    worst = lambda t, _: (np.array([-t, 0.0, 40.0]), np.array([-8.0, 0.0, 0.0]), 0.0)  # noqa: E731

    def finds(t, target):  # flies 10 s, sees the target, then sits at the standoff
        if t < 10.0:
            return np.array([2.0 * t, 0.0, spec.altitude]), np.array([2.0, 0.0, 0.0]), 0.0
        offset = np.array([-spec.standoff_xy, 0.0, spec.standoff_z])
        return target + offset, np.zeros(3), 1.0

    def tracks_badly(t, target):  # acquires at once and stays 5 m off for the whole limit
        return target + np.array([-spec.standoff_xy - 5.0, 0.0, spec.standoff_z]), np.zeros(3), 1.0

    b = SearchTask.return_bounds()
    crash_late, why = _search_return(fast, crash_at=spec.time_limit - 0.1)
    assert why == "crash"
    crash_early, _ = _search_return(fast, crash_at=1.0)
    timeouts = [_search_return(f)[0] for f in (hover, worst, tracks_badly)]
    success, why_success = _search_return(finds)
    assert why_success == "success"
    assert max(crash_early, crash_late) < min(timeouts) and max(timeouts) < success
    assert b["crash"][0] <= min(crash_early, crash_late) and b["success"][1] >= success
    assert min(timeouts) >= b["timeout"][0] and max(timeouts) <= b["timeout"][1]
    # Flying at the commanded speed for the whole limit earns the progress weight.
    cruise = lambda t, _: (np.array([2.0 * t, 0.0, spec.altitude]), np.array([2.0, 0.0, 0.0]), 0.0)  # noqa: E731
    assert _search_return(cruise)[0] == pytest.approx(SearchTask.progress_weight, rel=1e-6)
    assert math.isfinite(success)
