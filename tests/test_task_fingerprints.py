"""Task fingerprints: the first steps of every registered task, hashed, per task version.

Each registered id flies a fixed action sequence from a fixed seed under three variants
(the default keywords, ``realism="field"``, ``action_type="ctbr"``); a SHA-256 over the
observations, rewards, end flags and ``info`` outcomes of those steps is recorded in
:data:`FINGERPRINTS` with the task version (``hunt_env.tasks.TASK_VERSIONS``) it was
recorded at.  A fingerprint that moves while the version stays is an unannounced
behaviour change; a version bumped without a re-recorded fingerprint is a bump nobody
checked.  Record the table anew with::

    python tests/test_task_fingerprints.py

which prints it to paste over :data:`FINGERPRINTS` (and refuses while a fingerprint
moved at an unchanged task version, unless given ``--keep-versions``).
"""

from __future__ import annotations

import hashlib
import struct
import sys

import gymnasium as gym
import numpy as np
import pytest

import hunt_env
from hunt_env.actions import hover_action
from hunt_env.tasks import TASK_VERSIONS, task_version

#: The command that prints a freshly recorded :data:`FINGERPRINTS`.
UPDATE_COMMAND = "python tests/test_task_fingerprints.py"

#: ``gym.make`` keywords of each fingerprinted variant (depth and the rest at their defaults).
VARIANTS = {
    "ideal": {},
    "field": {"realism": "field"},
    "ctbr": {"action_type": "ctbr"},
}
SEED = 0
#: Control steps hashed after the reset (fewer when the episode ends first).
STEPS = 50
#: Half-width of the uniform perturbation added to the hover action at each step.
ACTION_JITTER = 0.03
#: ``info`` entries that say how the episode is going (no wall-clock values in ``info``).
INFO_OUTCOMES = ("is_success", "collision", "phase", "termination", "target_confidence", "nearest_obstacle")

#: ``(env_id, variant) -> (task version recorded at, SHA-256 of the first steps)``.
FINGERPRINTS = {
    ("HuntForest-v0", "ideal"): (1, "d136ca87ece15f74584583aa4e2f535f0bc99510ac64869fa08b11943a664920"),
    ("HuntForest-v0", "field"): (1, "29f72be973537ce9773c416cf8effcc5b1d3c6951ea09591edd44d5d8c04c9e3"),
    ("HuntForest-v0", "ctbr"): (1, "9843db4cabc5574ec15c2b490a1755bf811b8d100fdd9dbf1c34f16ace3df6a5"),
    ("HuntUrban-v0", "ideal"): (1, "8774e4e6875023a5ad2c9fc923a685525c88ff162f9bedf73573c5f908681849"),
    ("HuntUrban-v0", "field"): (1, "57ba0bbcb651b238c22f6834f76d74e602ac116fdfbaf33ae6954bd395532366"),
    ("HuntUrban-v0", "ctbr"): (1, "260775bb0a42f0ca9134533d1733307ea704ac2a4093defe352bdb10213f478d"),
    ("HuntPursuit-v0", "ideal"): (1, "620b1dcbb6394e938295246e5331ffdcd2527550fcca5936860751ce96582069"),
    ("HuntPursuit-v0", "field"): (1, "508e6daa95a5f5af2b85be793725619814ffdd89dfae2f64cb7a397cbf324ca0"),
    ("HuntPursuit-v0", "ctbr"): (1, "6fda0ab879bfb10ae6bbb505ccc6da0d8d6c664f2b7d6372e3dbabaa31213bc8"),
    ("HuntTraverse-v0", "ideal"): (1, "0156c2dd10bdf7222c8383f5c24117ce21f53c8f0f43f3ae7ac6d2baba619bd3"),
    ("HuntTraverse-v0", "field"): (1, "9a599a3af9e2a3f45871e5a1192efe399f966fdda34bc1f63c625408fdc2e5ef"),
    ("HuntTraverse-v0", "ctbr"): (1, "f68143d83bf346a77dbc3a3de3bc32d861f338df3f11133d68905364f5dc8df7"),
    ("HuntCanopy-v0", "ideal"): (1, "fcc2dae8c760727ebcf21aefa4c85d256b842d09dc5c70a49d40a7731cc5af1d"),
    ("HuntCanopy-v0", "field"): (1, "b9925f96f673c796dbce1d40da14766737d0fb5736c909fc61f2dcc042472684"),
    ("HuntCanopy-v0", "ctbr"): (1, "b5dac58702828276d2f8247d81d3c7e7bac125d4e04f54346ded9070c2bfb756"),
}


def fingerprint(env_id: str, variant: str) -> str:
    """SHA-256 (hex) of ``env_id``'s first :data:`STEPS` steps under ``variant``: every
    observation key in sorted order as float64 (with its name and shape), the reward,
    ``terminated`` and ``truncated``, and the :data:`INFO_OUTCOMES` of the reset and of
    each step.  The actions are the hover action plus a seeded uniform jitter."""
    env = gym.make(env_id, **VARIANTS[variant])
    try:
        u = env.unwrapped
        hover = hover_action(u.published.action_type, u.vehicle).astype(np.float64)
        jitter = np.random.default_rng(SEED).uniform(-ACTION_JITTER, ACTION_JITTER, size=(STEPS, 4))
        h = hashlib.sha256()

        def add_float(x) -> None:
            h.update(struct.pack("<d", float(x)))

        def add_text(s) -> None:
            h.update(repr(s).encode() + b"\0")

        def add_step(obs, info) -> None:
            for key in sorted(obs):
                v = np.ascontiguousarray(obs[key], dtype="<f8")
                add_text((key, v.shape))
                h.update(v.tobytes())
            for key in INFO_OUTCOMES:
                v = info[key]
                add_text(key)
                if isinstance(v, float):
                    add_float(v)
                else:
                    add_text(v)

        obs, info = env.reset(seed=SEED)
        add_step(obs, info)
        for k in range(STEPS):
            obs, reward, terminated, truncated, info = env.step(hover + jitter[k])
            add_step(obs, info)
            add_float(reward)
            add_text((bool(terminated), bool(truncated)))
            if terminated or truncated:
                break
        return h.hexdigest()
    finally:
        env.close()


def _describe(env_id: str, variant: str) -> str:
    kw = ", ".join(f"{k}={v!r}" for k, v in VARIANTS[variant].items()) or "default keywords"
    return f"variant {variant!r} ({kw}), seed {SEED}, {STEPS} steps"


CASES = [(env_id, variant) for env_id in hunt_env.ENV_IDS for variant in VARIANTS]


@pytest.mark.parametrize("env_id, variant", CASES)
def test_first_steps_match_the_recorded_fingerprint(env_id, variant):
    assert (env_id, variant) in FINGERPRINTS, (
        f"no fingerprint recorded for ({env_id!r}, {variant!r}): record it: {UPDATE_COMMAND}"
    )
    recorded_version, recorded = FINGERPRINTS[(env_id, variant)]
    current = TASK_VERSIONS[env_id]
    assert recorded_version == current, (
        f"TASK_VERSIONS[{env_id!r}] is {current} but the ({env_id!r}, {variant!r}) fingerprint was recorded at "
        f"task version {recorded_version}: record the fingerprints of the new version: {UPDATE_COMMAND}"
    )
    got = fingerprint(env_id, variant)
    assert got == recorded, (
        f"{env_id}'s first steps changed ({_describe(env_id, variant)}: fingerprint {got[:16]}..., recorded "
        f"{recorded[:16]}... at task version {recorded_version}): if the behaviour change is intended, bump "
        f"TASK_VERSIONS[{env_id!r}] in hunt_env/tasks.py, add a line to CHANGELOG.md and the env's "
        f"'Version History' docstring section, and record the new fingerprint: {UPDATE_COMMAND}"
    )


def test_fingerprint_table_covers_every_registered_id_and_variant():
    assert set(FINGERPRINTS) == set(CASES), f"record the table anew: {UPDATE_COMMAND}"


def test_task_versions_cover_exactly_the_registered_ids_with_positive_ints():
    assert set(TASK_VERSIONS) == set(hunt_env.ENV_IDS)
    for env_id, version in TASK_VERSIONS.items():
        assert type(version) is int and version >= 1, (env_id, version)
        assert task_version(env_id) == version
    with pytest.raises(ValueError, match="env_id"):
        task_version("HuntNowhere-v0")


def test_each_registered_env_documents_its_version_history():
    from hunt_env.envs import ENV_CLASSES

    for env_id, cls in ENV_CLASSES.items():
        doc = cls.__doc__
        assert "## Version History" in doc and f'TASK_VERSIONS["{env_id}"]' in doc, env_id


def main(argv: list[str]) -> int:
    """Print :data:`FINGERPRINTS` recorded at the current task versions; refuse (exit 1)
    while a fingerprint moved at its recorded version, unless ``--keep-versions`` (for a
    change of this file's hashing, not of a task's behaviour)."""
    keep_versions = "--keep-versions" in argv
    lines, moved = [], []
    for env_id, variant in CASES:
        digest, version = fingerprint(env_id, variant), TASK_VERSIONS[env_id]
        old = FINGERPRINTS.get((env_id, variant))
        if old is not None and old[0] == version and old[1] != digest:
            moved.append(f"{env_id} {variant}")
        lines.append(f'    ({env_id!r}, {variant!r}): ({version}, "{digest}"),'.replace("'", '"'))
    if moved and not keep_versions:
        print(
            f"moved at an unchanged task version: {', '.join(moved)}; bump their TASK_VERSIONS in "
            "hunt_env/tasks.py first (or pass --keep-versions when only the hashing changed)",
            file=sys.stderr,
        )
        return 1
    print("FINGERPRINTS = {\n" + "\n".join(lines) + "\n}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
