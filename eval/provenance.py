"""What decides an episode's outcome, as a board records it: the provenance of a record.

Every board record carries ``provenance`` (:func:`provenance`), and a ``--resume`` reuses
a record only while it equals what the current code writes for the same episode.  It
holds:

* ``task_version``: the task's behaviour version (``hunt_env.tasks.TASK_VERSIONS``);
* ``realism``: the realism preset (``"ideal"``, ``"field"``);
* ``rates``: the control rate and the depth rate flown [Hz];
* ``policy``: the policy's identity (:func:`policy_identity`): a checkpoint's SHA-256;
  for ``hunt`` a hash of the ``HuntExpertConfig`` (with its ``NmpcConfig``) the expert
  builds for the task; for ``hover`` and ``random`` their name and a hash of their
  configuration;
* ``filter_version``: the safety filter's version for the action type (and for an
  environment that publishes a latency, a delay or disturbance bounds, its field
  version), where worn.

Beside it, for information only and never compared, ``build``: the package version and
the git commit of the working tree (:func:`build_info`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import subprocess
from collections.abc import Mapping
from typing import Any

__all__ = ["provenance", "policy_identity", "config_digest", "file_digest", "build_info", "PACKAGE_VERSION"]

_REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _package_version() -> str:
    from hunt_env import __version__

    return __version__


PACKAGE_VERSION = _package_version()


def config_digest(config: Any) -> str:
    """SHA-256 of a configuration: a (nested) dataclass or a JSON-able mapping, as
    canonical JSON (sorted keys; tuples as lists; non-JSON leaves by ``repr``)."""
    data = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else config
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode()).hexdigest()


@functools.lru_cache(maxsize=256)
def _file_digest(path: str, size: int, mtime_ns: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_digest(path: str) -> str:
    """SHA-256 of the file at ``path`` (cached while its size and mtime hold)."""
    st = os.stat(path)
    return _file_digest(os.path.abspath(path), st.st_size, st.st_mtime_ns)


def policy_identity(policy: str, env_id: str) -> dict:
    """What a policy spec flies as on the task ``env_id``.

    :param policy: a ``policies.load`` spec.
    :param env_id: the registered environment it flies.
    :returns: ``{"kind": "checkpoint", "sha256": ...}`` for a ``<prefix>:<file>`` spec,
        ``{"kind": "expert", "config_sha256": ...}`` for ``hunt`` and ``hunt:<json>``,
        ``{"kind": "privileged", "config_sha256": ...}`` for ``hunt_oracle`` and
        ``hunt_oracle:<json>`` (the ``HuntOracleConfig`` it builds for the task),
        ``{"kind": "baseline", "name": ..., "config_sha256": ...}`` for ``hover`` and
        ``random``, else ``{"kind": "spec", "spec": policy}``.
    """
    prefix, sep, arg = policy.partition(":")
    if prefix == "hunt_oracle":
        from controllers.hunt.oracle import HuntOracle
        from policies.registry import oracle_overrides

        config = HuntOracle.config_for(env_id, **(oracle_overrides(arg) if sep else {}))
        return {"kind": "privileged", "config_sha256": config_digest(config)}
    if prefix == "hunt":
        from controllers.hunt import HuntExpert
        from policies.registry import hunt_overrides

        config = HuntExpert.config_for(env_id, **(hunt_overrides(arg) if sep else {}))
        return {"kind": "expert", "config_sha256": config_digest(config)}
    if policy == "hover":
        from controllers.cascade import CascadeConfig

        return {"kind": "baseline", "name": "hover", "config_sha256": config_digest(CascadeConfig(speed_scale=0.0))}
    if policy == "random":  # uniform in the action space, seeded by the episode seed
        return {"kind": "baseline", "name": "random", "config_sha256": config_digest({"distribution": "uniform"})}
    if sep and os.path.isfile(arg):
        return {"kind": "checkpoint", "sha256": file_digest(arg)}
    return {"kind": "spec", "spec": policy}


def provenance(env_id: str, env_kwargs: Mapping[str, Any], policy: str, safety_filter: bool) -> dict:
    """The provenance of an episode (see the module docstring): what the current code
    would write for it.  Equal provenance, same seed: the same episode."""
    from hunt_env.env import DEFAULT_CTRL_FREQ, DEFAULT_DEPTH_RATE
    from hunt_env.tasks import task_version

    realism = env_kwargs.get("realism", "ideal")
    out = {
        "task_version": task_version(env_id),
        "realism": realism if isinstance(realism, str) else repr(realism),
        "rates": {
            "ctrl_freq": float(env_kwargs.get("ctrl_freq", DEFAULT_CTRL_FREQ)),
            "depth_rate": float(env_kwargs.get("depth_rate", DEFAULT_DEPTH_RATE)),
        },
        "policy": policy_identity(policy, env_id),
    }
    if safety_filter:
        from policies.safety_filter import filter_version

        out["filter_version"] = filter_version(env_kwargs.get("action_type", "thrusts"), env_kwargs)
    return out


@functools.lru_cache(maxsize=1)
def build_info() -> dict:
    """``{"package_version", "commit"}`` of the code running now (``commit``: the git
    HEAD of the checkout, with ``+dirty`` when its tracked files differ; ``None``
    outside a git checkout).  For information: a record's build is never compared."""
    commit = None
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short=12", "HEAD"], cwd=_REPO_ROOT, capture_output=True, text=True, timeout=10
        )
        if head.returncode == 0:
            commit = head.stdout.strip()
            dirty = subprocess.run(
                ["git", "status", "--porcelain", "--untracked-files=no"],
                cwd=_REPO_ROOT,
                capture_output=True,
                text=True,
                timeout=10,
            )
            if dirty.returncode == 0 and dirty.stdout.strip():
                commit += "+dirty"
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"package_version": PACKAGE_VERSION, "commit": commit}
