"""The per-step trace of an episode and its scene as plain arrays, for the report's plots
(what :func:`eval.rollout.run_episode` returns under ``"trajectory"`` with
``record_trajectory``)."""

from __future__ import annotations

import numpy as np

from policies.base import unwrap_attr

__all__ = ["Trace", "scene_arrays", "policy_mode"]


def scene_arrays(scene) -> dict[str, np.ndarray]:
    """The scene as plain arrays: obstacles (kind code = index in
    ``hunt_env.scenes.base.OBSTACLE_KINDS``, centre, size padded with NaN, yaw), bounds,
    take-off pose and the target path."""
    from hunt_env.scenes.base import OBSTACLE_KINDS

    obs = scene.obstacles
    size = np.full((len(obs), 3), np.nan)
    for k, o in enumerate(obs):
        size[k, : len(o.size)] = o.size
    out = {
        "obstacle_kind": np.array([OBSTACLE_KINDS.index(o.kind) for o in obs], dtype=np.int8),
        "obstacle_position": np.array([o.position for o in obs], dtype=float).reshape(-1, 3),
        "obstacle_size": size,
        "obstacle_yaw": np.array([o.yaw for o in obs], dtype=float),
        "bounds": np.asarray(scene.bounds, dtype=float),
        "start_p_W": np.asarray(scene.start, dtype=float),
        "start_yaw": np.array(float(scene.start_yaw)),
    }
    if scene.target is not None:
        out["target_path_t"] = np.asarray(scene.target.path.times, dtype=float)
        out["target_path_p_W"] = np.asarray(scene.target.path.positions, dtype=float).reshape(-1, 3)
    return out


def policy_mode(policy, phase: str) -> str:
    """The policy's operating mode (``mode``, on it or on what it wraps), else the task phase."""
    mode = unwrap_attr(policy, "mode")
    if mode is None:
        return phase
    return str(getattr(mode, "value", mode))


class Trace:
    """Per-step trace for the report: ground truth, what the policy observed, its mode.

    Row 0 is the reset state; row k the state after step k, with the reward of step k,
    the action that led to it (NaN on row 0) and the policy's mode when it chose it.
    """

    def __init__(self):
        self.rows: dict[str, list] = {
            k: []
            for k in (
                "t",
                "p_W",
                "v_W",
                "q_W",
                "target_p_W",
                "clearance",
                "phase",
                "mode",
                "obs_yaw",
                "obs_speed",
                "reward",
                "action",
            )
        }

    def add(self, obs, info, mode: str, reward: float, action) -> None:
        from hunt_env.frames import quat_yaw

        r = self.rows
        r["t"].append(info["t"])
        r["p_W"].append(info["p_W"])
        r["v_W"].append(info["v_W"])
        r["q_W"].append(info["q_W"])
        tp = info.get("target_p_W")
        r["target_p_W"].append(tp if tp is not None else np.full(3, np.nan))
        r["clearance"].append(info["nearest_obstacle"])
        r["phase"].append(info["phase"])
        r["mode"].append(mode)
        r["obs_yaw"].append(quat_yaw(np.asarray(obs["attitude"], dtype=float)))
        r["obs_speed"].append(float(np.linalg.norm(obs["velocity"])))
        r["reward"].append(reward)
        r["action"].append(np.full(4, np.nan) if action is None else np.asarray(action, dtype=float).reshape(4))

    def arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for k, v in self.rows.items():
            out[k] = np.array(v, dtype=str) if k in ("phase", "mode") else np.asarray(v, dtype=float)
        return out
