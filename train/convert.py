"""Make an older policy zip self-contained: its observation statistics and hover offset
moved inside the network, so SB3's own loader gives the action ``policies.load`` does.

::

    python -m train.convert --zip runs/ppo/model.zip --out checkpoints/ppo_forest/model.zip

The older zips (``train.ppo``'s policies, and the MLP students ``train.distill`` once
trained) keep the VecNormalize statistics in ``hunt_gym.json`` and add the hover offset
outside the network.
The converted zip holds :class:`policies.students.HuntNormalizedMlpPolicy`: the same
weights, the statistics as buffers of its :class:`policies.students.NormalizingExtractor`
and the offset in its action head, computing the same action
(``clip(clip(mean, -1, 1) + offset, -1, 1)``), so ``PPO.load(zip).predict(flat_obs,
deterministic=True)`` is the action.  ``hunt_gym.json`` keeps every other key and gains
``student`` (the class and its keywords) and ``converted_from``.  ``train.ppo --resume``
takes the converted zip too, at the step count and curriculum level of its
``hunt_gym.json``, but not what the original run had besides the weights: its optimiser
state and reward statistics start afresh (the original zip and its
``_vecnormalize.pkl`` continue exactly).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from hunt_env.cli import parse_args
from train.common import _SpacesEnv, write_policy_zip

__all__ = ["Args", "self_contained_model", "convert", "main"]

#: Old state-dict keys -> new: the action head is wrapped in :class:`OffsetHead`.
_RENAMED = {"action_net.weight": "action_net.linear.weight", "action_net.bias": "action_net.linear.bias"}


@dataclass
class Args:
    zip: str = ""
    """the older policy zip (with hunt_gym.json)"""
    out: str = ""
    """the converted zip (may be the same path: written atomically)"""

    def __post_init__(self):
        if not self.zip or not self.out:
            raise ValueError("--zip and --out are both needed")


def self_contained_model(meta: dict, policy_state: dict):
    """An SB3 PPO on :class:`policies.students.HuntNormalizedMlpPolicy` holding the
    weights of an ``MlpPolicy``'s ``policy_state`` (``net_arch``, ``activation``,
    ``log_std_init`` of ``meta``), ``meta``'s ``obs_norm`` as its buffers and its
    ``action_offset`` in its action head: ``(model, the new hunt_gym.json)``, whose
    ``obs_norm`` is ``null`` and ``student`` names the class and its keywords."""
    import torch as th
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from policies.learned import CheckpointError
    from policies.students import HuntNormalizedMlpPolicy

    norm = meta.get("obs_norm") or {"mean": [0.0] * meta["obs_dim"], "var": [1.0] * meta["obs_dim"], "epsilon": 0.0,
                                     "clip": 1e9}  # fmt: skip
    activation = meta.get("activation", "tanh")
    kwargs = {
        "net_arch": {"pi": list(meta["net_arch"]["pi"]), "vf": list(meta["net_arch"]["vf"])},
        "activation": activation,
        "action_offset": [float(x) for x in meta.get("action_offset", [0.0] * 4)],
        "features_extractor_kwargs": {"epsilon": float(norm["epsilon"]), "clip": float(norm["clip"])},
        "log_std_init": float(meta.get("log_std_init", 0.0)),
    }
    sb3_kwargs = {k: v for k, v in kwargs.items() if k != "activation"}
    sb3_kwargs["activation_fn"] = {"relu": th.nn.ReLU, "tanh": th.nn.Tanh}[activation]
    venv = DummyVecEnv([lambda: _SpacesEnv(int(meta["obs_dim"]))])
    model = PPO(HuntNormalizedMlpPolicy, venv, policy_kwargs=sb3_kwargs, device="cpu")
    state = {_RENAMED.get(k, k): v for k, v in policy_state.items()}
    missing, unexpected = model.policy.load_state_dict(state, strict=False)
    buffers = [k for k in missing if k.endswith(("obs_mean", "obs_var", "action_net.offset"))]
    if unexpected or set(missing) - set(buffers):
        raise CheckpointError(f"weights do not map (missing {missing}, unexpected {unexpected})")
    model.policy.features_extractor.set_normalization(norm["mean"], norm["var"])
    new_meta = dict(meta)
    new_meta["obs_norm"] = None
    new_meta["student"] = {"policy_class": "HuntNormalizedMlpPolicy", "policy_kwargs": kwargs, "recurrent": False}
    return model, new_meta


def convert(path_in: str, path_out: str) -> dict:
    """Convert ``path_in`` (module docstring) into ``path_out``; the new ``hunt_gym.json``."""
    from policies.learned import CheckpointError, load_learned, read_meta

    meta = read_meta(path_in)
    if meta is None:
        raise CheckpointError(f"{path_in!r} has no hunt_gym.json: a plain SB3 zip has nothing to move inside")
    if "student" in meta:
        raise CheckpointError(f"{path_in!r} is already self-contained ({meta['student']['policy_class']})")
    old = load_learned(path_in)
    try:
        model, new_meta = self_contained_model(meta, old.sb3_policy.state_dict())
    except CheckpointError as exc:
        raise CheckpointError(f"{path_in!r}: {exc}") from None
    new_meta["converted_from"] = os.path.basename(path_in)
    write_policy_zip(model, path_out, new_meta)
    return new_meta


def main(argv=None) -> dict:
    args = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m train.convert")
    meta = convert(args.zip, args.out)
    print(f"{args.zip} -> {args.out} ({meta['student']['policy_class']})")
    return meta


if __name__ == "__main__":
    main()
