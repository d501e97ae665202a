"""HUNT Gym: policies.

The policy interface (:mod:`policies.base`), the baselines (:mod:`policies.baselines`)
and loading by name (:mod:`policies.registry`)::

    import gymnasium as gym, hunt_env, policies

    env = gym.make("HuntForest-v0")
    policy = policies.load("hunt", env)        # or "hover", "random", "dagger:<zip>", "module:Class", ...
    obs, info = env.reset(seed=0)
    policy.reset(0)
    action = policy.act(obs)
"""

from policies.base import Policy, PolicyBase, as_policy
from policies.registry import (
    LOADERS,
    NAMED_POLICIES,
    known_specs,
    load,
    register_loader,
    register_policy,
    with_safety_filter,
)

# Learned policies: SB3 zips written by train/ (imported only when such a spec is used).
for _prefix in ("ppo", "bc", "dagger"):
    register_loader(_prefix, f"policies.learned:load_{_prefix}", overwrite=True)
register_loader("onnx", "policies.export:load_onnx", overwrite=True)  # an exported student (onnxruntime)
# Any policy from a cruise (eval.stress --speed).
register_loader("cruise", "policies.adversaries:load_cruise", overwrite=True)

__all__ = [
    "Policy",
    "PolicyBase",
    "as_policy",
    "load",
    "register_loader",
    "register_policy",
    "known_specs",
    "NAMED_POLICIES",
    "LOADERS",
    "with_safety_filter",
]
