"""Load a policy by name: ``policies.load(spec, env) -> Policy``.

Specs:

================  ==================================================================
``hunt``          the HUNT expert (``controllers.hunt.HuntExpert.for_env(env)``)
``hunt:<json>``   the expert with ``HuntExpertConfig`` fields set from a JSON object,
                  its ``"nmpc"`` entry ``NmpcConfig`` fields over the expert's own
                  (``EXPERT_NMPC``), e.g. ``hunt:{"nmpc": {"cbf_rate": 3.0}}``; angles
                  in rad, ``null`` for None
``hunt_oracle``   the privileged teacher (``controllers.hunt.oracle.HuntOracle.for_env(env)``):
                  reads the episode's truth (``hunt_env.privileged``); not an onboard policy
``hunt_oracle:<json>`` the teacher with ``HuntOracleConfig`` fields set from a JSON
                  object (its ``"nmpc"`` entry: ``NmpcConfig`` fields over ``ORACLE_NMPC``)
``hover``         hover in place (:class:`policies.baselines.HoverPolicy`)
``random``        uniform random actions, seeded by ``reset(seed)``
``<prefix>:<arg>`` a registered loader, e.g. ``ppo:<zip>`` once a module registers ``ppo``
``module:Class``  a third party's class: ``Class.for_env(env)`` if it has one, else
                  ``Class()``; it needs ``act(observation)``, the rest is supplied
================  ==================================================================

Adding a kind of policy is one entry, not an edit of :func:`load`: a named policy is a
factory ``env -> Policy`` in :data:`NAMED_POLICIES`, a prefixed one a loader
``(arg, env) -> Policy`` in :data:`LOADERS` (``register_loader("ppo", "policies.learned:load_ppo")``;
a ``"module:function"`` string is imported only when the spec is used, so listing a
loader never imports torch).  Registered prefixes take precedence over ``module:Class``.

``module:Class`` and checkpoint loaders run code from wherever they point: load only
policies from a source you trust.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from policies.base import Policy, as_policy

__all__ = [
    "NAMED_POLICIES",
    "LOADERS",
    "load",
    "register_policy",
    "register_loader",
    "known_specs",
    "with_safety_filter",
    "PRIVILEGED_SPECS",
]

PolicyFactory = Callable[[Any], Policy]
PathLoader = Callable[[str, Any], Policy]


def _load_hunt(env) -> Policy:
    from controllers.hunt import HuntExpert

    return HuntExpert.for_env(env)


def load_hunt_with(arg: str, env) -> Policy:
    """``hunt:<json>``: the expert with the JSON object's ``HuntExpertConfig`` fields (its
    ``"nmpc"`` object: ``NmpcConfig`` fields); a ``ValueError`` names a bad JSON or field."""
    from controllers.hunt import HuntExpert

    return HuntExpert.for_env(env, **hunt_overrides(arg))


def config_overrides(prefix: str, arg: str, config_cls) -> dict:
    """The keywords of ``config_cls`` (a config dataclass with an ``nmpc`` field) that a
    ``<prefix>:<json>`` spec's ``arg`` sets, its ``"nmpc"`` entry an ``NmpcConfig`` over
    ``config_cls``'s own; a ``ValueError`` names a bad JSON or field."""
    import json
    from dataclasses import fields, replace

    from controllers.hunt.nmpc import NmpcConfig

    try:
        overrides = json.loads(arg)
    except json.JSONDecodeError as e:
        raise ValueError(f"policy spec '{prefix}:{arg}': not a JSON object ({e})") from None
    if not isinstance(overrides, dict):
        raise ValueError(f"policy spec '{prefix}:{arg}': needs a JSON object of {config_cls.__name__} fields")
    if not isinstance(overrides.get("nmpc", {}), dict):
        raise ValueError(f"policy spec '{prefix}:{arg}': its \"nmpc\" entry must be a JSON object of NmpcConfig fields")
    for cls, given in ((config_cls, overrides), (NmpcConfig, overrides.get("nmpc", {}))):
        unknown = sorted(set(given) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"policy spec '{prefix}:{arg}': unknown {cls.__name__} field(s) {unknown}")
    if "nmpc" in overrides:
        # fields not given keep the config's own NMPC settings
        overrides["nmpc"] = replace(config_cls().nmpc, **overrides["nmpc"])
    return overrides


def hunt_overrides(arg: str) -> dict:
    """The ``HuntExpertConfig`` keywords of a ``hunt:<json>`` spec's ``arg``
    (:func:`config_overrides`)."""
    from controllers.hunt.expert import HuntExpertConfig

    return config_overrides("hunt", arg, HuntExpertConfig)


def _load_hunt_oracle(env) -> Policy:
    from controllers.hunt.oracle import HuntOracle

    return HuntOracle.for_env(env)


def load_hunt_oracle_with(arg: str, env) -> Policy:
    """``hunt_oracle:<json>``: the privileged teacher with the JSON object's
    ``HuntOracleConfig`` fields (its ``"nmpc"`` object: ``NmpcConfig`` fields over
    ``ORACLE_NMPC``); a ``ValueError`` names a bad JSON or field."""
    from controllers.hunt.oracle import HuntOracle

    return HuntOracle.for_env(env, **oracle_overrides(arg))


def oracle_overrides(arg: str) -> dict:
    """The ``HuntOracleConfig`` keywords of a ``hunt_oracle:<json>`` spec's ``arg``
    (:func:`config_overrides`; its ``"nmpc"`` over ``ORACLE_NMPC``)."""
    from controllers.hunt.oracle import HuntOracleConfig

    return config_overrides("hunt_oracle", arg, HuntOracleConfig)


#: Specs of privileged policies (they read ``hunt_env.privileged``); every other spec
#: is an onboard policy (``tests/test_privileged.py``).
PRIVILEGED_SPECS = ("hunt_oracle",)


def _load_hover(env) -> Policy:
    from policies.baselines import HoverPolicy

    return HoverPolicy.for_env(env)


def _load_random(env) -> Policy:
    from policies.baselines import RandomPolicy

    return RandomPolicy.for_env(env)


#: name -> factory ``env -> Policy`` (or a ``"module:function"`` string imported on use).
NAMED_POLICIES: dict[str, PolicyFactory | str] = {
    "hunt": _load_hunt,
    "hunt_oracle": _load_hunt_oracle,
    "hover": _load_hover,
    "random": _load_random,
}

#: prefix -> loader ``(arg, env) -> Policy`` for specs ``prefix:arg`` (``ppo``, ``bc``,
#: ``dagger`` register here), or a ``"module:function"`` string imported on use.
LOADERS: dict[str, PathLoader | str] = {"hunt": load_hunt_with, "hunt_oracle": load_hunt_oracle_with}


def register_policy(name: str, factory: PolicyFactory | str, overwrite: bool = False) -> None:
    """Make ``policies.load(name, env)`` call ``factory(env)``.

    :param name: the spec, without a colon.
    :param factory: ``env -> Policy``, or ``"module:function"`` imported on first use.
    :param overwrite: replace an existing entry instead of raising.
    """
    if not name or ":" in name:
        raise ValueError(f"a policy name must be non-empty and contain no ':', got {name!r}")
    if name in NAMED_POLICIES and not overwrite:
        raise ValueError(f"policy {name!r} is already registered")
    NAMED_POLICIES[name] = factory


def register_loader(prefix: str, loader: PathLoader | str, overwrite: bool = False) -> None:
    """Make ``policies.load(f"{prefix}:{arg}", env)`` call ``loader(arg, env)``.

    :param prefix: e.g. ``"ppo"``; an identifier.
    :param loader: ``(arg, env) -> Policy``, or ``"module:function"`` imported on first use.
    :param overwrite: replace an existing entry instead of raising.
    """
    if not prefix.isidentifier():
        raise ValueError(f"a loader prefix must be an identifier, got {prefix!r}")
    if prefix in LOADERS and not overwrite:
        raise ValueError(f"loader prefix {prefix!r} is already registered")
    LOADERS[prefix] = loader


def known_specs() -> list[str]:
    """The spec forms :func:`load` accepts, for messages and ``--help``."""
    args = {"hunt": "<json>", "hunt_oracle": "<json>"}
    return sorted(NAMED_POLICIES) + [f"{p}:{args.get(p, '<path>')}" for p in sorted(LOADERS)] + ["module:Class"]


def _resolve(target: Callable | str) -> Callable:
    if callable(target):
        return target
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def _import_class(spec: str):
    module_name, _, attr_path = spec.partition(":")
    if not all(part.isidentifier() for part in module_name.split(".")) or not all(
        part.isidentifier() for part in attr_path.split(".")
    ):
        raise ValueError(f"unknown policy spec {spec!r}; known: {', '.join(known_specs())}")
    try:
        obj = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(
            f"policy spec {spec!r}: cannot import module {module_name!r} ({exc}); "
            f"known specs: {', '.join(known_specs())}"
        ) from exc
    for part in attr_path.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"policy spec {spec!r}: module {module_name!r} has no attribute {attr_path!r}")
        obj = getattr(obj, part)
    return obj


def load(spec: str, env) -> Policy:
    """Build the policy named by ``spec`` for ``env``.

    :param spec: ``hunt``, ``hover``, ``random``, ``<prefix>:<arg>`` for a registered
        loader, or ``module:Class`` (see the module docstring).
    :param env: the environment the policy will fly (its published parameters and
        spaces; a policy never reads the simulator).
    :return: an object with ``reset``, ``act`` and ``predict``.
    :raises ValueError: for an unknown spec, naming it and listing the known ones.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"policy spec must be a non-empty string, got {spec!r}; known: {', '.join(known_specs())}")
    spec = spec.strip()
    if spec in NAMED_POLICIES:
        return as_policy(_resolve(NAMED_POLICIES[spec])(env), name=spec)
    if ":" not in spec:
        raise ValueError(f"unknown policy spec {spec!r}; known: {', '.join(known_specs())}")
    prefix, _, arg = spec.partition(":")
    if prefix in LOADERS:
        if not arg:
            raise ValueError(f"policy spec {spec!r} needs an argument after '{prefix}:' (e.g. a checkpoint path)")
        return as_policy(_resolve(LOADERS[prefix])(arg, env), name=spec)
    cls = _import_class(spec)
    factory = getattr(cls, "for_env", None)
    obj = factory(env) if callable(factory) else cls()
    return as_policy(obj, name=spec)


def with_safety_filter(policy: Policy, env) -> Policy:
    """``policy`` wearing the safety filter: :class:`policies.safety_filter.SafePolicy`
    for ``env``'s published parameters."""
    from policies.safety_filter import SafePolicy

    return as_policy(SafePolicy(policy, env=env), name="SafePolicy")
