"""The HUNT expert: UKF estimation, references, TTC obstacle points, NMPC-CBF, switching.

``from controllers.hunt import HuntExpert``; ``HuntExpert.for_env(env)`` builds it from
the environment's published parameters.
"""

from controllers.hunt.expert import HuntExpert, HuntExpertConfig

__all__ = ["HuntExpert", "HuntExpertConfig"]
