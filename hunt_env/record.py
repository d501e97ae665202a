"""Record an episode to a GIF or MP4: chase view with the onboard depth image inset.

Usage::

    python -m hunt_env.record --env HuntForest-v0 --seed 0 --out forest.gif
    python -m hunt_env.record --env HuntUrban-v0 --policy controllers.cascade:CascadeController --out urban.mp4

``--policy`` takes ``module:Class`` with a ``for_env(env)`` constructor (or a no-argument
one) and an ``act(observation)`` method; the default holds hover thrust.
"""

from __future__ import annotations

import importlib
import os
import tempfile
from dataclasses import dataclass

import numpy as np

from hunt_env.actions import hover_action
from hunt_env.cli import parse_args
from hunt_env.validation import check_positive


def _depth_inset(depth: np.ndarray, far: float, height: int) -> np.ndarray:
    import cv2

    d = np.where(depth > 0, depth, far)
    grey = (255 * (1.0 - np.clip(d / far, 0, 1))).astype(np.uint8)
    colour = cv2.applyColorMap(grey, cv2.COLORMAP_INFERNO)[:, :, ::-1]
    w = int(round(height * depth.shape[1] / depth.shape[0]))
    return cv2.resize(colour, (w, height), interpolation=cv2.INTER_NEAREST)


def compose_frame(rgb: np.ndarray, obs: dict, far: float) -> np.ndarray:
    """Chase view with the depth image in the top-right corner and the detection box."""
    frame = rgb.copy()
    if "depth" in obs:
        inset = _depth_inset(obs["depth"], far, frame.shape[0] // 3)
        frame[: inset.shape[0], -inset.shape[1] :] = inset
    if obs["detection"][0] > 0:
        frame[:6, :6] = (255, 40, 40)  # a detection is being reported
    return frame


def write_video(frames: list[np.ndarray], path: str, fps: float) -> str:
    """Write frames atomically (temporary file, then rename); GIF or MP4 by extension."""
    import imageio.v2 as imageio

    ext = os.path.splitext(path)[1].lower()
    if ext not in (".gif", ".mp4"):
        raise ValueError(f"output must end in .gif or .mp4, got {path!r}")
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=ext, dir=d)
    os.close(fd)
    try:
        if ext == ".gif":
            imageio.mimsave(tmp, frames, duration=1.0 / fps, loop=0)
        else:
            imageio.mimsave(tmp, frames, fps=fps)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def record_episode(env, act, path: str, seed: int = 0, max_seconds: float | None = None, fps: float = 12.5):
    """Fly ``act(obs) -> action`` for one episode, write the video; return (frames, infos)."""
    base = env.unwrapped
    obs, info = env.reset(seed=seed)
    every = max(1, int(round(base.ctrl_freq / fps)))
    frames, infos = [], [info]
    limit = int((max_seconds or base.spec_task.time_limit) * base.ctrl_freq)
    for k in range(limit):
        if k % every == 0:
            frames.append(compose_frame(env.render(), obs, base.camera.far))
        obs, _, term, trunc, info = env.step(act(obs))
        infos.append(info)
        if term or trunc:
            break
    frames.append(compose_frame(env.render(), obs, base.camera.far))
    write_video(frames, path, fps)
    return frames, infos


def load_actor(spec: str | None, env):
    """``act(obs) -> action`` of the policy ``module:Class``, or the hover action for ``None``."""
    if spec is None:
        base = env.unwrapped
        hover = hover_action(base.action_type, base.vehicle)
        return lambda obs: hover
    if ":" not in spec:
        raise ValueError(f"--policy must be module:Class, got {spec!r}")
    mod, name = spec.split(":", 1)
    cls = getattr(importlib.import_module(mod), name)
    policy = cls.for_env(env) if hasattr(cls, "for_env") else cls()
    if hasattr(policy, "reset"):
        policy.reset(0)
    return policy.act


@dataclass
class Args:
    env: str = "HuntForest-v0"
    """environment id"""
    seed: int = 0
    """episode seed"""
    out: str = "episode.gif"
    """output video, .gif or .mp4"""
    policy: str | None = None
    """module:Class (default: hover thrust)"""
    seconds: float | None = None
    """cut the episode at this many seconds (default: the task's time limit)"""

    def __post_init__(self):
        if os.path.splitext(self.out)[1].lower() not in (".gif", ".mp4"):
            raise ValueError(f"--out must end in .gif or .mp4, got {self.out!r}")
        if self.seconds is not None:
            check_positive("--seconds", self.seconds)


def main(argv=None):
    import gymnasium as gym

    import hunt_env  # noqa: F401

    args = parse_args(Args, argv, description=__doc__, prog="python -m hunt_env.record")
    env = gym.make(args.env, render_mode="rgb_array")
    _, infos = record_episode(env, load_actor(args.policy, env), args.out, args.seed, args.seconds)
    last = infos[-1]
    print(f"{args.env} seed {args.seed}: {last['t']:.1f} s, termination={last['termination']}, wrote {args.out}")
    env.close()


if __name__ == "__main__":
    main()
