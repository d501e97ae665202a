"""Learned policies: SB3 PPO zips from ``train.ppo`` and ``train.student``, as Policies.

Specs (registered by :mod:`policies` on import): ``ppo:<zip>``, ``bc:<zip>``, ``dagger:<zip>``.
All three are the same file format, a stable-baselines3 ``PPO`` zip (so a distilled
student can be fine-tuned by PPO) with one extra member, ``hunt_gym.json``:

==================  ==============================================================
key                 meaning
==================  ==============================================================
``format``          ``"hunt-gym-policy/1"``
``method``          ``ppo``, ``bc`` or ``dagger``
``env_id``          the environment it was trained on, e.g. ``HuntForest-v0``
``env_kwargs``      ``gym.make`` keywords of training (``action_type`` among them)
``action_type``     ``thrusts``, ``ctbr`` or ``velocity``
``obs_dim``         length of the :class:`hunt_env.FlattenHuntObservation` vector
``depth_grid``      its pooled depth grid (rows, cols); ``null`` without depth
``action_offset``   the policy outputs ``a_pol``; the env gets
                    ``clip(clip(a_pol, -1, 1) + action_offset, -1, 1)`` (hover-centred:
                    :func:`hunt_env.actions.hover_action`)
``net_arch``        ``{"pi": [...], "vf": [...]}`` and ``activation`` (``relu``/``tanh``)
``obs_norm``        ``{"mean", "var", "epsilon", "clip"}``: ``clip((x - mean) /
                    sqrt(var + epsilon), -clip, clip)`` (VecNormalize's statistics),
                    or ``null``
``train``           the training command's configuration
``student``         students of :mod:`policies.students` only: ``{"policy_class":
                    "HuntRecurrentPolicy" | "HuntMlpPolicy", "policy_kwargs": {...},
                    "recurrent": bool}``; their normalisation and offset are inside
                    the network (``obs_norm`` is ``null``, ``action_offset`` informative)
==================  ==============================================================

Loading reads ``hunt_gym.json`` and the weights (``policy.pth``, ``torch.load`` with
``weights_only=True`` through SB3's ``load_from_zip_file(load_data=False)``) and
rebuilds the SB3 ``ActorCriticPolicy``: nothing is unpickled.  A plain SB3 PPO zip
without ``hunt_gym.json`` falls back to ``PPO.load``, which unpickles (cloudpickle)
and so runs code: load only files from a source you trust; with it, the VecNormalize
statistics are read from ``vecnormalize.pkl`` (or ``<name>_vecnormalize.pkl``) beside
the zip, also a pickle.

A checkpoint that does not fit the environment fails with a message that says which:
the observation space (length, depth grid), the action space (``action_type``), or an
unreadable file.
"""

from __future__ import annotations

import json
import os
import zipfile

import numpy as np

from policies.base import PolicyBase

__all__ = [
    "META_NAME",
    "FORMAT",
    "CheckpointError",
    "LearnedPolicy",
    "read_meta",
    "check_compatible",
    "load_learned",
    "load_ppo",
    "load_bc",
    "load_dagger",
    "flat_observation_info",
]

META_NAME = "hunt_gym.json"
FORMAT = "hunt-gym-policy/1"
ACTIVATIONS = ("relu", "tanh")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: unreadable, or made for another observation or
    action space.  The message says which."""


# --------------------------------------------------------------------------- metadata
def read_meta(path: str) -> dict | None:
    """``hunt_gym.json`` of a policy zip, or ``None`` for a plain SB3 zip.

    :raises CheckpointError: missing, not a zip, corrupt, or unreadable metadata.
    """
    if not os.path.isfile(path):
        raise CheckpointError(f"unreadable checkpoint {path!r}: no such file")
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
            if bad is not None:
                raise CheckpointError(f"unreadable checkpoint {path!r}: member {bad!r} is corrupt (CRC mismatch)")
            names = archive.namelist()
            if "policy.pth" not in names:
                raise CheckpointError(f"unreadable checkpoint {path!r}: not an SB3 policy zip (no policy.pth)")
            if META_NAME not in names:
                return None
            meta = json.loads(archive.read(META_NAME).decode())
    except CheckpointError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"unreadable checkpoint {path!r}: {type(exc).__name__}: {exc}") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(
            f"unreadable checkpoint {path!r}: {META_NAME} has format {meta.get('format')!r}, expected {FORMAT!r}"
        )
    return meta


def flat_observation_info(env) -> tuple[int, tuple[int, int] | None, str]:
    """``(obs_dim, depth_grid, action_type)`` of ``env`` seen through
    :class:`hunt_env.FlattenHuntObservation` (default grid)."""
    from gymnasium import spaces

    from hunt_env import FlattenHuntObservation

    space = env.observation_space
    action_type = env.unwrapped.published.action_type
    if isinstance(space, spaces.Dict):
        flat = FlattenHuntObservation(env)
        grid = flat.depth_grid if flat.has_depth else None
        return int(flat.observation_space.shape[0]), grid, action_type
    return int(np.prod(space.shape)), None, action_type


def check_compatible(meta: dict, env, path: str = "checkpoint") -> None:
    """Raise :class:`CheckpointError` if ``meta`` was made for another observation or
    action space than ``env``'s."""
    obs_dim, grid, action_type = flat_observation_info(env)
    want_grid = tuple(meta["depth_grid"]) if meta.get("depth_grid") else None
    if int(meta["obs_dim"]) != obs_dim or (want_grid is not None and grid is not None and want_grid != tuple(grid)):
        raise CheckpointError(
            f"observation space mismatch: {path!r} was trained on {meta.get('env_id')} with {meta['obs_dim']}-long "
            f"flattened observations (depth grid {want_grid}), this environment gives {obs_dim} (depth grid {grid}); "
            "same depth setting and depth_grid needed"
        )
    act_dim = int(np.prod(env.action_space.shape))
    if int(meta.get("action_dim", 4)) != act_dim or meta["action_type"] != action_type:
        raise CheckpointError(
            f"action space mismatch: {path!r} outputs action_type={meta['action_type']!r} actions "
            f"({meta.get('action_dim', 4)}), this environment takes action_type={action_type!r} ({act_dim}); "
            f"make it with gym.make(..., action_type={meta['action_type']!r})"
        )


# --------------------------------------------------------------------------- the policy
def build_sb3_policy(meta: dict):
    """The SB3 ``ActorCriticPolicy`` described by ``meta`` (untrained weights)."""
    import torch as th
    from gymnasium import spaces
    from stable_baselines3.common.policies import ActorCriticPolicy

    act = meta.get("activation", "tanh")
    if act not in ACTIVATIONS:
        raise CheckpointError(f"unreadable checkpoint: activation {act!r} is not one of {ACTIVATIONS}")
    obs_space = spaces.Box(-np.inf, np.inf, (int(meta["obs_dim"]),), np.float32)
    act_space = spaces.Box(-1.0, 1.0, (int(meta.get("action_dim", 4)),), np.float32)
    return ActorCriticPolicy(
        obs_space,
        act_space,
        lambda _: 0.0,
        net_arch=dict(meta["net_arch"]),
        activation_fn={"relu": th.nn.ReLU, "tanh": th.nn.Tanh}[act],
        log_std_init=float(meta.get("log_std_init", 0.0)),
    )


class LearnedPolicy(PolicyBase):
    """A trained SB3 actor flying a ``Hunt*-v0`` environment from its Dict observation.

    ``act``: flatten (:class:`hunt_env.FlattenHuntObservation`), normalise with the
    saved statistics, the actor's deterministic (mean) action, plus ``action_offset``,
    clipped to ``[-1, 1]``.  Torch runs under ``inference_mode``; the thread count is
    the caller's (``torch.set_num_threads(1)`` for the 0.1 ms budget).

    :param sb3_policy: an SB3 ``ActorCriticPolicy`` on the flattened observation.
    :param meta: the checkpoint's metadata (module docstring).
    :param env: the environment (its spaces and published parameters).
    """

    def __init__(self, sb3_policy, meta: dict, env=None):
        import torch as th

        from hunt_env import FlattenHuntObservation

        self.sb3_policy = sb3_policy.eval()
        self.meta = meta
        self.published = getattr(env.unwrapped, "published", None) if env is not None else None
        self._flatten = None
        if env is not None and hasattr(env.observation_space, "spaces"):
            grid = tuple(meta["depth_grid"]) if meta.get("depth_grid") else (12, 16)
            self._flatten = FlattenHuntObservation(env, depth_grid=grid)
        norm = meta.get("obs_norm")
        if norm:
            self._mean = np.asarray(norm["mean"], dtype=np.float32)
            self._inv_std = (1.0 / np.sqrt(np.asarray(norm["var"], dtype=np.float64) + float(norm["epsilon"]))).astype(
                np.float32
            )
            self._clip = float(norm["clip"])
        else:
            self._mean = None
        self.offset = np.asarray(meta.get("action_offset", [0.0] * 4), dtype=np.float32)
        sb3 = self.sb3_policy
        # The deterministic action is the Gaussian mean: features -> actor MLP -> action_net.
        self._actor = th.nn.Sequential(sb3.mlp_extractor.policy_net, sb3.action_net)
        self._th = th

    def flatten(self, observation) -> np.ndarray:
        """The flattened (unnormalised) observation vector."""
        if isinstance(observation, dict):
            if self._flatten is None:
                raise ValueError("LearnedPolicy got a Dict observation but was built without a Dict env")
            return self._flatten.observation(observation)
        return np.asarray(observation, dtype=np.float32).reshape(-1)

    def normalize(self, flat: np.ndarray) -> np.ndarray:
        if self._mean is None:
            return flat.astype(np.float32)
        return np.clip((flat - self._mean) * self._inv_std, -self._clip, self._clip).astype(np.float32)

    def policy_action(self, flat: np.ndarray) -> np.ndarray:
        """The actor's mean output for flattened observations (N, D) or (D,) (no offset)."""
        x = self.normalize(np.asarray(flat, dtype=np.float32))
        with self._th.inference_mode():
            out = self._actor(self._th.from_numpy(np.atleast_2d(x)))
        out = out.numpy()
        return out if np.ndim(flat) == 2 else out[0]

    def act(self, observation) -> np.ndarray:
        # As in training: SB3 clips the policy's action to its Box, then the offset.
        a = np.clip(self.policy_action(self.flatten(observation)), -1.0, 1.0) + self.offset
        return np.clip(a, -1.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------- loading
def _vecnormalize_beside(path: str):
    base, _ = os.path.splitext(path)
    for cand in (f"{base}_vecnormalize.pkl", os.path.join(os.path.dirname(path), "vecnormalize.pkl")):
        if os.path.isfile(cand):
            return cand
    return None


def _load_plain_sb3(path: str, env) -> LearnedPolicy:
    """A PPO zip without ``hunt_gym.json`` (pickle: trusted files only)."""
    import pickle

    from stable_baselines3 import PPO

    try:
        model = PPO.load(path, device="cpu")
    except Exception as exc:  # SB3 raises many kinds for a bad file
        raise CheckpointError(f"unreadable checkpoint {path!r}: {type(exc).__name__}: {exc}") from None
    obs_dim = int(np.prod(model.observation_space.shape))
    policy = model.policy
    arch = {"pi": [], "vf": []}
    meta = {
        "format": FORMAT,
        "method": "ppo",
        "env_id": None,
        "action_type": env.unwrapped.published.action_type if env is not None else "thrusts",
        "obs_dim": obs_dim,
        "depth_grid": None,
        "action_dim": int(np.prod(model.action_space.shape)),
        "net_arch": arch,
        "obs_norm": None,
    }
    vn = _vecnormalize_beside(path)
    if vn is not None:
        with open(vn, "rb") as fh:
            stats = pickle.load(fh)
        meta["obs_norm"] = {
            "mean": stats.obs_rms.mean.tolist(),
            "var": stats.obs_rms.var.tolist(),
            "epsilon": float(stats.epsilon),
            "clip": float(stats.clip_obs),
        }
    if env is not None:
        obs_env, _, _ = flat_observation_info(env)
        if obs_env != obs_dim:
            raise CheckpointError(
                f"observation space mismatch: {path!r} expects {obs_dim}-long observations, "
                f"this environment gives {obs_env}"
            )
    return LearnedPolicy(policy, meta, env)


def load_learned(path: str, env=None) -> PolicyBase:
    """Load a policy zip (module docstring) for ``env``: a :class:`LearnedPolicy`, or for a
    self-contained zip (``student`` in its metadata) a
    :class:`policies.students.StudentPolicy`.

    :param path: the ``.zip``.
    :param env: the environment it will fly (checked against the checkpoint); ``None``
        skips the check (and ``act`` then needs flattened observations).
    :raises CheckpointError: unreadable file, or observation / action space mismatch.
    """
    from stable_baselines3.common.save_util import load_from_zip_file

    path = os.path.expanduser(path)
    meta = read_meta(path)
    if meta is None:
        return _load_plain_sb3(path, env)
    if env is not None:
        check_compatible(meta, env, path)
    try:
        _, params, _ = load_from_zip_file(path, load_data=False, device="cpu")
        if "student" in meta:
            from policies.students import StudentPolicy, build_student

            policy = build_student(meta)
            policy.load_state_dict(params["policy"])
            return StudentPolicy(policy, meta, env)
        policy = build_sb3_policy(meta)
        policy.load_state_dict(params["policy"])
    except CheckpointError:
        raise
    except Exception as exc:  # a truncated or mismatched state dict
        raise CheckpointError(f"unreadable checkpoint {path!r}: {type(exc).__name__}: {exc}") from None
    return LearnedPolicy(policy, meta, env)


def _load_spec(prefix: str, arg: str, env) -> LearnedPolicy:
    """``load_learned(arg, env)``; errors name the spec ``prefix:arg``.  Any method's zip
    loads under any of the three prefixes (a PPO fine-tuned student is still a policy)."""
    try:
        return load_learned(arg, env)
    except CheckpointError as exc:  # name the spec the user wrote
        raise CheckpointError(f"policy spec {prefix + ':' + arg!r}: {exc}") from None


def load_ppo(arg: str, env) -> LearnedPolicy:
    """Loader of ``ppo:<zip>``."""
    return _load_spec("ppo", arg, env)


def load_bc(arg: str, env) -> LearnedPolicy:
    """Loader of ``bc:<zip>``."""
    return _load_spec("bc", arg, env)


def load_dagger(arg: str, env) -> LearnedPolicy:
    """Loader of ``dagger:<zip>``."""
    return _load_spec("dagger", arg, env)
