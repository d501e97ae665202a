"""Student networks: SB3 policies whose input normalisation and action offset are inside.

The students read the :class:`hunt_env.FlattenHuntObservation` vector (the 26 onboard
state entries, then the min-pooled depth grid as ``1 - depth / far``) and output an
action of their action type.  Everything between that vector and the action lives in
the torch module, so an SB3 loader gives the same action as :func:`policies.load`:

* :class:`HuntExtractor` (an SB3 ``BaseFeaturesExtractor``): the state entries
  normalised with the training data's mean and standard deviation (buffers, clipped to
  +-10), the depth grid turned into inverse depth ``min(1, INVERSE_DEPTH_SCALE /
  depth)`` (near obstacles large, open space near 0) and encoded by a small
  convolutional network, two stride-2 layers and a linear layer (``encoder="cnn"``), or
  passed flat (``encoder="flat"``, the MLP ablation);
* :class:`HuntRecurrentPolicy`: sb3-contrib's ``RecurrentActorCriticPolicy`` (an LSTM
  over the features, then the actor MLP) on that extractor, so ``RecurrentPPO`` loads and
  fine-tunes it;
* :class:`HuntMlpPolicy`: SB3's ``ActorCriticPolicy`` on the same extractor, memoryless;
* both add ``action_offset`` (the action type's hover action) to the Gaussian mean
  (:class:`OffsetHead`), so the policy's zero output means "hover" and SB3's
  ``predict`` (mean, clipped to the Box) is the environment's action.

The zip a student is saved in is an SB3 ``RecurrentPPO`` or ``PPO`` zip
(``RecurrentPPO.load(zip).predict(flat_obs, state, episode_start, deterministic=True)``
is the action); :mod:`policies.learned` loads it without unpickling (the class and its
keyword arguments are named in ``hunt_gym.json``).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from hunt_env.validation import check_choice
from policies.base import PolicyBase

__all__ = [
    "STATE_DIM",
    "ENCODERS",
    "INVERSE_DEPTH_SCALE",
    "HuntExtractor",
    "OffsetHead",
    "HuntRecurrentPolicy",
    "HuntMlpPolicy",
    "HuntNormalizedMlpPolicy",
    "NormalizingExtractor",
    "STUDENT_CLASSES",
    "student_class",
    "FlatStudent",
    "StudentPolicy",
]

#: Entries of the flattened observation before the depth grid (attitude .. command).
STATE_DIM = 26
ENCODERS = ("cnn", "flat")
#: Inverse depth is ``min(1, INVERSE_DEPTH_SCALE / depth)``: 1 within this range [m].
INVERSE_DEPTH_SCALE = 0.5
#: Normalised state entries are clipped to +-this (VecNormalize's default).
NORM_CLIP = 10.0


class HuntExtractor(BaseFeaturesExtractor):
    """Normalised state plus encoded inverse depth (module docstring).

    :param observation_space: the flattened observation's Box (``STATE_DIM`` entries,
        then ``rows * cols`` depth entries, or none without depth).
    :param depth_grid: (rows, cols) of the pooled depth.
    :param far: the depth camera's range [m] (the grid holds ``1 - depth / far``).
    :param encoder: ``cnn`` or ``flat``.
    :param state_features: width of the state branch (``cnn``).
    :param depth_features: width of the depth branch (``cnn``).
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        depth_grid: Sequence[int] = (12, 16),
        far: float = 20.0,
        encoder: str = "cnn",
        state_features: int = 64,
        depth_features: int = 128,
    ):
        check_choice("HuntExtractor encoder", encoder, ENCODERS)
        n = int(np.prod(observation_space.shape))
        rows, cols = (int(depth_grid[0]), int(depth_grid[1]))
        n_depth = n - STATE_DIM
        if n_depth not in (0, rows * cols):
            raise ValueError(
                f"HuntExtractor: a {n}-long observation is not {STATE_DIM} state entries plus a "
                f"{rows}x{cols} depth grid"
            )
        if encoder == "cnn":
            features = state_features + (depth_features if n_depth else 0)
        else:
            features = n
        super().__init__(observation_space, features)
        self.encoder, self.rows, self.cols, self.far, self.has_depth = encoder, rows, cols, float(far), n_depth > 0
        self.register_buffer("obs_mean", th.zeros(STATE_DIM))
        self.register_buffer("obs_std", th.ones(STATE_DIM))
        if encoder == "cnn":
            self.state_net = th.nn.Sequential(th.nn.Linear(STATE_DIM, state_features), th.nn.ReLU())
            if self.has_depth:
                # Two stride-2 3x3 layers (12x16 -> 6x8 -> 3x4): a full-resolution first
                # layer makes the fit much slower on CPU for no gain the grid can carry.
                self.depth_net = th.nn.Sequential(
                    th.nn.Conv2d(1, 16, 3, stride=2, padding=1),
                    th.nn.ReLU(),
                    th.nn.Conv2d(16, 32, 3, stride=2, padding=1),
                    th.nn.ReLU(),
                    th.nn.Flatten(),
                )
                with th.no_grad():
                    n_conv = self.depth_net(th.zeros(1, 1, rows, cols)).shape[1]
                self.depth_head = th.nn.Sequential(th.nn.Linear(n_conv, depth_features), th.nn.ReLU())

    def set_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Store the state entries' training statistics (``std`` floored by the caller)."""
        self.obs_mean.copy_(th.as_tensor(np.asarray(mean, np.float32)[:STATE_DIM]))
        self.obs_std.copy_(th.as_tensor(np.asarray(std, np.float32)[:STATE_DIM]))

    def inverse_depth(self, grid: th.Tensor) -> th.Tensor:
        """``min(1, INVERSE_DEPTH_SCALE / depth)`` of the ``1 - depth / far`` grid entries."""
        depth = (1.0 - grid) * self.far
        return th.clamp(INVERSE_DEPTH_SCALE / th.clamp(depth, min=1e-3), max=1.0)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        state = th.clamp((observations[:, :STATE_DIM] - self.obs_mean) / self.obs_std, -NORM_CLIP, NORM_CLIP)
        if not self.has_depth:
            return self.state_net(state) if self.encoder == "cnn" else state
        inv = self.inverse_depth(observations[:, STATE_DIM:])
        if self.encoder == "flat":
            return th.cat([state, inv], dim=1)
        image = inv.reshape(-1, 1, self.rows, self.cols)
        return th.cat([self.state_net(state), self.depth_head(self.depth_net(image))], dim=1)


class NormalizingExtractor(BaseFeaturesExtractor):
    """VecNormalize's observation formula inside the network (buffers):
    ``clip((x - mean) / sqrt(var + epsilon), -clip, clip)`` over the whole vector.

    :param observation_space: the flattened observation's Box.
    :param epsilon: VecNormalize's epsilon.
    :param clip: VecNormalize's ``clip_obs``.
    """

    def __init__(self, observation_space: spaces.Box, epsilon: float = 1e-8, clip: float = NORM_CLIP):
        n = int(np.prod(observation_space.shape))
        super().__init__(observation_space, n)
        self.epsilon, self.clip = float(epsilon), float(clip)
        self.register_buffer("obs_mean", th.zeros(n))
        self.register_buffer("obs_var", th.ones(n))

    def set_normalization(self, mean: np.ndarray, var: np.ndarray) -> None:
        self.obs_mean.copy_(th.as_tensor(np.asarray(mean, np.float32)))
        self.obs_var.copy_(th.as_tensor(np.asarray(var, np.float32)))

    def forward(self, observations: th.Tensor) -> th.Tensor:
        x = (observations - self.obs_mean) / th.sqrt(self.obs_var + self.epsilon)
        return th.clamp(x, -self.clip, self.clip)


class OffsetHead(th.nn.Module):
    """A linear action head plus a constant offset (the hover action): ``W x + b + offset``
    (``clip_first``: ``clip(W x + b, -1, 1) + offset``, the older students' rule)."""

    def __init__(self, linear: th.nn.Module, offset: Sequence[float], clip_first: bool = False):
        super().__init__()
        self.linear = linear
        self.clip_first = bool(clip_first)
        self.register_buffer("offset", th.as_tensor(np.asarray(offset, np.float32)))

    def forward(self, x: th.Tensor) -> th.Tensor:
        y = self.linear(x)
        return (th.clamp(y, -1.0, 1.0) if self.clip_first else y) + self.offset


class _OffsetMixin:
    """Wraps the built ``action_net`` in :class:`OffsetHead` (``action_offset`` keyword)."""

    _clip_first = False
    _action_offset: list[float]

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)
        self.action_net = OffsetHead(self.action_net, self._action_offset, self._clip_first)

    def _get_constructor_parameters(self) -> dict:
        data = super()._get_constructor_parameters()
        data["action_offset"] = self._action_offset
        return data


class HuntRecurrentPolicy(_OffsetMixin, RecurrentActorCriticPolicy):
    """sb3-contrib's recurrent actor-critic on :class:`HuntExtractor` with the action
    offset inside (module docstring).  Extra keyword: ``action_offset`` (4,)."""

    def __init__(self, *args, action_offset: Sequence[float] = (0.0, 0.0, 0.0, 0.0), **kwargs):
        kwargs.setdefault("features_extractor_class", HuntExtractor)
        self._action_offset = list(map(float, action_offset))
        super().__init__(*args, **kwargs)


class HuntMlpPolicy(_OffsetMixin, ActorCriticPolicy):
    """SB3's memoryless actor-critic on :class:`HuntExtractor` (``encoder="flat"`` by
    default) with the action offset inside.  Extra keyword: ``action_offset`` (4,)."""

    def __init__(self, *args, action_offset: Sequence[float] = (0.0, 0.0, 0.0, 0.0), **kwargs):
        kwargs.setdefault("features_extractor_class", HuntExtractor)
        kwargs.setdefault("features_extractor_kwargs", {"encoder": "flat"})
        self._action_offset = list(map(float, action_offset))
        super().__init__(*args, **kwargs)


class HuntNormalizedMlpPolicy(HuntMlpPolicy):
    """The older MLP students and PPO policies made self-contained
    (:mod:`train.convert`): SB3's actor-critic on :class:`NormalizingExtractor` (their
    VecNormalize statistics inside), the action ``clip(clip(mean, -1, 1) + offset, -1, 1)``
    as before (SB3's ``predict`` does the outer clip)."""

    _clip_first = True

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("features_extractor_class", NormalizingExtractor)
        kwargs.setdefault("features_extractor_kwargs", {})
        super().__init__(*args, **kwargs)


#: ``hunt_gym.json``'s ``student.policy_class`` -> the class.
STUDENT_CLASSES = {
    "HuntRecurrentPolicy": HuntRecurrentPolicy,
    "HuntMlpPolicy": HuntMlpPolicy,
    "HuntNormalizedMlpPolicy": HuntNormalizedMlpPolicy,
}


# --------------------------------------------------------------------------- flying a student
def build_student(meta: dict):
    """The untrained SB3 policy described by ``meta["student"]`` (``policy_class`` and
    its JSON ``policy_kwargs``; ``activation`` names the activation function)."""
    cls, kwargs = student_class(meta)
    obs_space = spaces.Box(-np.inf, np.inf, (int(meta["obs_dim"]),), np.float32)
    act_space = spaces.Box(-1.0, 1.0, (int(meta.get("action_dim", 4)),), np.float32)
    return cls(obs_space, act_space, lambda _: 0.0, **kwargs)


def student_class(meta: dict) -> tuple[type, dict]:
    """``(policy class, keyword arguments)`` of ``meta["student"]``: SB3's
    ``policy=``/``policy_kwargs=`` of an algorithm that trains the student further."""
    from policies.learned import CheckpointError

    desc = meta["student"]
    cls = STUDENT_CLASSES.get(desc.get("policy_class"))
    if cls is None:
        raise CheckpointError(
            f"unreadable checkpoint: student class {desc.get('policy_class')!r} is not one of {sorted(STUDENT_CLASSES)}"
        )
    kwargs = dict(desc["policy_kwargs"])
    kwargs["activation_fn"] = {"relu": th.nn.ReLU, "tanh": th.nn.Tanh}[kwargs.pop("activation", "relu")]
    return cls, kwargs


class FlatStudent(PolicyBase):
    """What every way of flying a student shares (:class:`StudentPolicy` in torch,
    :class:`policies.export.OnnxStudent` in onnxruntime): the Dict observation flattened
    with the checkpoint's depth grid, the recurrent state carried from one ``act`` to the
    next and cleared on ``reset``, and SB3's ``predict`` taking and returning the ``(h,
    c)`` NumPy pair.  Subclasses give ``recurrent`` and ``step(flat, state) -> (action
    (N, 4), state)`` (state in their own type; :meth:`_state_in` / :meth:`_state_out`
    convert from and to NumPy).

    :param meta: the checkpoint's ``hunt_gym.json`` (its ``depth_grid``).
    :param env: the environment (for the flattener), or ``None`` (flat observations).
    """

    recurrent: bool = False

    def __init__(self, meta: dict, env=None):
        from hunt_env import FlattenHuntObservation

        self.meta = meta
        self._flatten = None
        if env is not None and hasattr(env.observation_space, "spaces"):
            grid = tuple(meta["depth_grid"]) if meta.get("depth_grid") else (12, 16)
            self._flatten = FlattenHuntObservation(env, depth_grid=grid)
        self._state = None

    def reset(self, seed: int | None = None) -> None:
        self._state = None

    def flatten(self, observation) -> np.ndarray:
        if isinstance(observation, dict):
            if self._flatten is None:
                raise ValueError(f"{type(self).__name__} got a Dict observation but was built without a Dict env")
            return self._flatten.observation(observation)
        return np.asarray(observation, dtype=np.float32).reshape(-1)

    def step(self, flat: np.ndarray, state=None):  # pragma: no cover - the interface
        raise NotImplementedError

    def _state_in(self, state):
        return state

    def _state_out(self, state):
        return state

    def act(self, observation) -> np.ndarray:
        action, self._state = self.step(self.flatten(observation), self._state)
        return action[0].astype(np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's ``predict`` on one observation (Dict or flat) or a batch of one; ``state``
        is SB3's ``(h, c)`` NumPy pair of a recurrent student (``None``: zeros), zeroed
        where ``episode_start`` is true."""
        if isinstance(observation, dict):
            batched = np.asarray(observation["attitude"]).ndim == 2
            flat = self.flatten({k: np.asarray(v)[0] for k, v in observation.items()} if batched else observation)
        else:
            arr = np.asarray(observation, np.float32)
            batched, flat = arr.ndim == 2, arr.reshape(-1)
        if not self.recurrent or (episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0])):
            state = None
        action, new_state = self.step(flat, None if state is None else self._state_in(state))
        return (action if batched else action[0]), (self._state_out(new_state) if self.recurrent else None)


class _ActionPath(th.nn.Module):
    """The deterministic action of an SB3 student as one module: features, the LSTM
    (recurrent) and the actor, so that :func:`torch.jit.trace` records it whole."""

    def __init__(self, policy):
        super().__init__()
        self.extractor = policy.pi_features_extractor
        self.lstm = getattr(policy, "lstm_actor", None)
        self.actor = policy.mlp_extractor.policy_net
        self.action_net = policy.action_net

    def forward(self, x: th.Tensor, h: th.Tensor, c: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        features = self.extractor(x)
        if self.lstm is not None:
            out, (h, c) = self.lstm(features[None], (h, c))
            features = out[0]
        return self.action_net(self.actor(features)), h, c


class StudentPolicy(FlatStudent):
    """A student flying a ``Hunt*-v0`` environment in torch (:class:`FlatStudent`).

    ``act``: flatten (:class:`hunt_env.FlattenHuntObservation`), the network's mean
    action (normalisation and offset inside), clipped to ``[-1, 1]``: the same numbers
    as SB3's ``predict(flat_obs, state, episode_start, deterministic=True)``.  The action
    path is traced once with :func:`torch.jit.trace` (``traced=True``): at batch 1 the
    eager modules' Python dispatch costs about as much as their arithmetic.

    :param sb3_policy: a :class:`HuntRecurrentPolicy` or :class:`HuntMlpPolicy`.
    :param meta: the checkpoint's ``hunt_gym.json``.
    :param env: the environment (for the flattener), or ``None`` (flat observations).
    :param traced: fly the traced action path (``False``: the eager modules).
    """

    def __init__(self, sb3_policy, meta: dict, env=None, traced: bool = True):
        super().__init__(meta, env)
        self.sb3_policy = sb3_policy.eval()
        self.recurrent = isinstance(sb3_policy, RecurrentActorCriticPolicy)
        lstm = getattr(sb3_policy, "lstm_actor", None)
        self._state_shape = (lstm.num_layers, lstm.hidden_size) if self.recurrent else (1, 1)
        self._path = _ActionPath(sb3_policy).eval()
        if traced and hasattr(th.jit, "trace"):
            n = int(np.prod(sb3_policy.observation_space.shape))
            # The LSTM's shape checks become constants of the trace; its batch stays free
            # (tested at 3 lanes against the eager modules).  torch 2.13 marks
            # torch.jit.trace deprecated; torch.export's and torch.fx's modules do not cut
            # this batch-1 overhead; without it the eager path flies, same numbers.
            with th.inference_mode(False), th.no_grad(), _plain_cpu_kernels(), warnings.catch_warnings():
                warnings.simplefilter("ignore", th.jit.TracerWarning)
                warnings.simplefilter("ignore", DeprecationWarning)
                traced_path = th.jit.trace(self._path, (th.zeros(1, n), *self._zero_state(1)), check_trace=False)
                # Frozen: the weights become constants of the graph (the same numbers bit
                # for bit, a few attribute look-ups fewer per call).
                self._path = th.jit.freeze(traced_path)

    def _zero_state(self, n: int) -> tuple[th.Tensor, th.Tensor]:
        layers, width = self._state_shape
        return th.zeros(layers, n, width), th.zeros(layers, n, width)

    def _state_in(self, state):
        return tuple(th.as_tensor(np.asarray(s, np.float32)) for s in state)

    def _state_out(self, state):
        return tuple(s.numpy() for s in state)

    def step(self, flat: np.ndarray, state=None) -> tuple[np.ndarray, tuple | None]:
        """The mean action (N, 4) of flat observations (N, D), one step per row and lane,
        from ``state`` (``(h, c)`` tensors, ``None``: zeros) for a recurrent student."""
        with th.inference_mode(), _plain_cpu_kernels():
            x = th.from_numpy(np.ascontiguousarray(np.atleast_2d(flat), dtype=np.float32))
            h, c = state if state is not None else self._zero_state(x.shape[0])
            mean, h, c = self._path(x, h, c)
        return np.clip(mean.numpy(), -1.0, 1.0), ((h, c) if self.recurrent else None)


class _plain_cpu_kernels:
    """oneDNN off while in the block: its LSTM is slower at batch 1 than the plain
    kernels.  The one flag is toggled (``torch.backends.mkldnn.enabled``), not
    ``torch.backends.mkldnn.flags()``, which sets four and costs time every step."""

    def __enter__(self):
        self._was = th.backends.mkldnn.enabled
        th.backends.mkldnn.enabled = False
        return self

    def __exit__(self, *exc):
        th.backends.mkldnn.enabled = self._was
        return False
