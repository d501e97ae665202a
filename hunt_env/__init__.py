"""HUNT Gym environments: quadrotor search and tracking from onboard observables only.

Importing the package registers ``HuntForest-v0``, ``HuntUrban-v0``, ``HuntPursuit-v0``,
``HuntTraverse-v0`` and ``HuntCanopy-v0`` with Gymnasium::

    import gymnasium as gym
    import hunt_env

    env = gym.make("HuntForest-v0")
"""

from gymnasium.envs.registration import register, registry

from hunt_env.env import HuntEnv, PublishedParams
from hunt_env.envs import ENV_CLASSES
from hunt_env.wrappers import FlattenHuntObservation

__all__ = ["HuntEnv", "PublishedParams", "FlattenHuntObservation", "ENV_IDS", "__version__"]

#: The package version (``setup.cfg`` reads it; history in ``CHANGELOG.md``).
__version__ = "1.0.0"

ENV_IDS = tuple(ENV_CLASSES)

for _id, _cls in ENV_CLASSES.items():
    if _id not in registry:
        register(id=_id, entry_point=f"{_cls.__module__}:{_cls.__name__}")
