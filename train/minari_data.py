"""The expert's datasets as Minari datasets: :mod:`train.distill`'s ``.npz`` layout to and
from `Minari <https://minari.farama.org>`_ (0.5 format), so that the HUNT expert's data
can be published and read by any offline-learning code.

::

    # collect: the npz as always, and the same episodes as a Minari dataset
    python -m train.distill --method collect --env HuntUrban-v0 --episodes 2 --minari hunt/urban-expert-v0
    # train a student on it (BC or DAgger, unchanged): a --data entry minari:<id>
    python -m train.student --data minari:hunt/urban-expert-v0 --arch mlp --action-type ctbr --method bc
    # publish an existing npz dataset, and the reverse
    python -m train.minari_data --source runs/data/expert_forest_data.npz --to hunt/forest-expert-v0
    python -m train.minari_data --source minari:hunt/forest-expert-v0 --to runs/data/forest_data.npz

Datasets live where Minari keeps them: ``$MINARI_DATASETS_PATH``, else
``~/.minari/datasets``; reading never downloads (``minari.load_dataset(id)``, offline).
The id is ``hunt/<task>-expert-v<N>`` with ``<task>`` the environment's short name
(``HuntUrban-v0``: ``urban``); a malformed id, or one naming another task than the
data's, is refused naming the argument.  An existing id is refused unless overwriting
is asked for (``train.distill --minari-overwrite``, ``--overwrite`` here).  A
``--data`` / ``--source`` / ``--to`` entry is a Minari id when it reads ``minari:<id>``
(the documented spelling) or is a bare ``hunt/...-v<N>`` id; anything else is an
``.npz`` path.

Writing is atomic: the dataset is built by ``minari.create_dataset_from_buffers`` (with
``EpisodeBuffer``\\ s, arrow storage) in a hidden staging folder inside the datasets
folder (``.staging-*``, which Minari's listing skips), then moved into place with one
``os.rename``; an interruption leaves no dataset under the id (a killed process may
leave the hidden staging folder).  Overwriting renames the old dataset aside first and
deletes it after the new one is in place.

Layout of one episode of ``T`` steps (the npz's rows of that episode):

=================================  ===========  ================================================
field                              shape        meaning
=================================  ===========  ================================================
``observations``                   (T+1, D)     the npz's ``obs`` (:class:`hunt_env.FlattenHuntObservation`,
                                                float32); row ``T``, the observation after the
                                                last step, is the npz's ``ep_final_obs`` row (NaN
                                                where the npz predates ``ep_final_obs``)
``actions``                        (T, 4)       the npz's ``actions``: the expert's label of the
                                                dataset's action type (the clean action; the
                                                executed one carried the DART noise, or was the
                                                student's where ``expert_acted`` is 0)
``rewards``                        (T,)         the npz's ``rewards``: the env's reward of each
                                                step, float32, summing to the episode metadata's
                                                ``return`` up to float32 rounding (NaN where the
                                                npz predates ``rewards``)
``terminations`` / ``truncations`` (T,)         False but at the last step: ``truncations`` for the
                                                ``timeout`` termination, ``terminations`` otherwise
``infos["step"]``                  (T+1, 1)     int32 control step of each observation (row T: T)
``infos["expert_acted"]``          (T+1, 1)     uint8 (row T: 0)
``infos["tracking"]``              (T+1, 1)     uint8, the expert in its track mode (row T: 0)
``infos["velocity_actions"]``      (T+1, 4)     float32 ``velocity`` labels of the expert's plan
                                                (row T: NaN)
=================================  ===========  ================================================

``infos`` rows are aligned with ``observations`` (Minari's convention: one more than
the steps); the scalars are ``(T+1, 1)`` columns because minari 0.5.4's arrow storage
cannot read 1-D info arrays back.  ``tracking`` and ``velocity_actions`` are there when
the npz has them.  Episode metadata (``dataset.storage.get_episode_metadata``):
``seed`` (the ``env.reset`` seed), ``round``, ``beta``, ``return``, ``success``,
``termination``, ``speed`` [m/s] (``null``: the task's own).  Dataset metadata, beside
Minari's own (``env_spec``: the task with its keywords, Dict observations; the
flattened ``observation_space``; ``algorithm_name``, ``author``, ``description``):
``metadata["hunt"]`` = ``{"layout", "meta"`` (the npz's ``meta``: env id and keywords,
action type, ``obs_dim``, depth grid, expert spec), ``"arrays"`` (the npz arrays it
holds), ``"expert_config"`` (the expert's configuration for the task and its identity,
:func:`eval.provenance.policy_identity`), ``"command"`` (the command line that wrote
it), ``"collection_config"`` (``train.distill``'s config), ``"package_version"``,
``"commit"}``.  :func:`read_minari` gives back exactly the arrays and meta the npz
holds (:func:`train.distill.load_dataset`).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shlex
import shutil
import sys
import tempfile
import warnings
from dataclasses import dataclass

import numpy as np

from hunt_env.cli import parse_args

__all__ = [
    "MINARI_PREFIX",
    "LAYOUT",
    "Args",
    "check_dataset_id",
    "dataset_id_of",
    "task_of",
    "load_data",
    "write_minari",
    "read_minari",
    "main",
]

#: A ``--data`` entry naming a Minari dataset: ``minari:<id>``.
MINARI_PREFIX = "minari:"
LAYOUT = "hunt-gym-minari/1"
#: ``hunt/<task>-expert-v<N>``.
DATASET_ID_RE = re.compile(r"hunt/(?P<task>[a-z]+)-expert-v(?P<version>\d+)")
#: Minari's storage of the datasets written here (hdf5 needs h5py; arrow reads fastest).
DATA_FORMAT = "arrow"
#: The per-step infos of one column, stored (T+1, 1).
_SCALAR_INFOS = ("step", "expert_acted", "tracking")
_AUTHOR = "HUNT Gym (train.distill)"


def task_of(env_id: str) -> str:
    """The task part of a dataset id: ``HuntUrban-v0`` -> ``urban``."""
    return env_id.replace("Hunt", "").replace("-v0", "").lower()


def check_dataset_id(dataset_id: str, env_id: str | None = None, arg: str = "--minari") -> str:
    """``dataset_id`` if it reads ``hunt/<task>-expert-v<N>`` (and ``<task>`` is
    ``env_id``'s), else a ``ValueError`` naming ``arg``."""
    import hunt_env

    tasks = [task_of(e) for e in hunt_env.ENV_IDS]
    m = DATASET_ID_RE.fullmatch(dataset_id)
    if m is None or m["task"] not in tasks:
        raise ValueError(
            f"{arg} {dataset_id!r}: a HUNT Minari dataset id reads hunt/<task>-expert-v<N> with <task> one of "
            f"{', '.join(tasks)}, e.g. hunt/{tasks[0]}-expert-v0"
        )
    if env_id is not None and m["task"] != task_of(env_id):
        raise ValueError(
            f"{arg} {dataset_id!r} names the {m['task']} task but the data is {env_id}'s; "
            f"use hunt/{task_of(env_id)}-expert-v{m['version']}"
        )
    return dataset_id


def dataset_id_of(entry: str) -> str | None:
    """The Minari id a ``--data`` / ``--source`` / ``--to`` entry names (``minari:<id>``
    or a bare ``hunt/...-v<N>`` id), ``None`` for an ``.npz`` path."""
    if entry.startswith(MINARI_PREFIX):
        return entry[len(MINARI_PREFIX) :]
    if not entry.endswith(".npz") and DATASET_ID_RE.fullmatch(entry) and not os.path.exists(entry):
        return entry
    return None


def _require_minari(arg: str):
    try:
        import minari
    except ImportError:
        raise SystemExit(f"{arg}: Minari datasets need the minari package: pip install 'minari[arrow]'") from None
    return minari


def load_data(entry: str, arg: str = "--data") -> tuple[dict, dict]:
    """``(arrays, meta)`` of a dataset in :func:`train.distill.load_dataset`'s layout,
    from an ``.npz`` file or a Minari dataset (:func:`dataset_id_of`)."""
    from train.distill import load_dataset

    dataset_id = dataset_id_of(entry)
    if dataset_id is not None:
        return read_minari(dataset_id, arg)
    if not os.path.isfile(entry):
        raise FileNotFoundError(
            f"{arg} {entry!r}: no such file (an .npz of train.distill --method collect, or a Minari dataset as "
            f"{MINARI_PREFIX}hunt/<task>-expert-v<N>)"
        )
    return load_dataset(entry)


# --------------------------------------------------------------------------- npz -> Minari
def _episode_bounds(arrays: dict) -> np.ndarray:
    """Row offsets of the episodes (E + 1); the npz holds each episode's rows together."""
    n_ep = len(arrays["ep_seed"])
    counts = np.bincount(arrays["episode"], minlength=n_ep)
    if len(counts) != n_ep or not np.array_equal(arrays["episode"], np.repeat(np.arange(n_ep), counts)):
        raise ValueError("the dataset's rows are not grouped by episode in order (not train.distill's layout)")
    return np.concatenate([[0], np.cumsum(counts)])


def _padded(x: np.ndarray, last) -> np.ndarray:
    """``x`` with one more row of ``last`` (the final observation's row)."""
    return np.concatenate([x, np.full((1, *x.shape[1:]), last, x.dtype)])


def _episode_buffers(arrays: dict) -> tuple[list, list[dict]]:
    """Minari ``EpisodeBuffer``\\ s and episode metadata of the npz arrays (module docstring)."""
    from minari.data_collector import EpisodeBuffer

    bounds = _episode_bounds(arrays)
    buffers, metas = [], []
    for e in range(len(bounds) - 1):
        rows = slice(bounds[e], bounds[e + 1])
        n = bounds[e + 1] - bounds[e]
        step = arrays["step"][rows]
        infos = {
            "step": _padded(step, step[-1] + 1 if n else 0)[:, None],
            "expert_acted": _padded(arrays["expert_acted"][rows], 0)[:, None],
        }
        if "tracking" in arrays:
            infos["tracking"] = _padded(arrays["tracking"][rows], 0)[:, None]
        if "velocity_actions" in arrays:
            infos["velocity_actions"] = _padded(arrays["velocity_actions"][rows], np.nan)
        termination = str(arrays["ep_termination"][e])
        terminations, truncations = np.zeros(n, bool), np.zeros(n, bool)
        if n and termination == "timeout":
            truncations[-1] = True
        elif n and termination not in ("", "None"):
            terminations[-1] = True
        if "ep_final_obs" in arrays:
            observations = np.concatenate([arrays["obs"][rows], arrays["ep_final_obs"][e : e + 1]])
        else:  # an npz from before the final observation was recorded
            observations = _padded(arrays["obs"][rows], np.nan)
        rewards = arrays["rewards"][rows] if "rewards" in arrays else np.full(n, np.nan, np.float32)
        buffers.append(
            EpisodeBuffer(
                seed=int(arrays["ep_seed"][e]),
                observations=observations,
                actions=arrays["actions"][rows],
                rewards=rewards,
                terminations=terminations,
                truncations=truncations,
                infos=infos,
            )
        )
        meta = {
            "round": int(arrays["ep_round"][e]),
            "beta": float(arrays["ep_beta"][e]),
            "return": float(arrays["ep_return"][e]),
            "success": bool(arrays["ep_success"][e]),
            "termination": termination,
        }
        if "ep_speed" in arrays:
            speed = float(arrays["ep_speed"][e])
            meta["speed"] = speed if math.isfinite(speed) else None
        metas.append(meta)
    return buffers, metas


def _expert_config(expert: str, env_id: str) -> dict:
    """The expert's configuration for the task (``hunt`` specs) and its identity."""
    from eval.io import to_jsonable
    from eval.provenance import policy_identity

    out = {"spec": expert, "identity": policy_identity(expert, env_id)}
    prefix, sep, arg = expert.partition(":")
    if prefix == "hunt":
        import dataclasses

        from controllers.hunt import HuntExpert
        from policies.registry import hunt_overrides

        config = HuntExpert.config_for(env_id, **(hunt_overrides(arg) if sep else {}))
        out["config"] = to_jsonable(dataclasses.asdict(config))
    return out


@contextlib.contextmanager
def _datasets_path(path: str):
    """Minari's datasets folder set to ``path`` for the block (``MINARI_DATASETS_PATH``)."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = path
    try:
        yield
    finally:
        if before is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def check_target(dataset_id: str, env_id: str, overwrite: bool = False, arg: str = "--minari") -> str:
    """The folder a new dataset ``dataset_id`` of ``env_id``'s data goes to; a
    ``ValueError`` naming ``arg`` for a bad id, a ``FileExistsError`` for an existing
    dataset without ``overwrite``.  Called before collecting, so nothing is flown in vain."""
    check_dataset_id(dataset_id, env_id, arg)
    _require_minari(arg)
    from minari.storage import get_dataset_path

    final = str(get_dataset_path(dataset_id))
    if os.path.exists(final) and not overwrite:
        flag = "--minari-overwrite" if arg == "--minari" else "--overwrite"
        raise FileExistsError(
            f"{arg} {dataset_id}: a Minari dataset of that id exists ({final}); pass {flag} to replace it, "
            "or give another version (-v<N>)"
        )
    return final


def write_minari(
    dataset_id: str,
    arrays: dict,
    meta: dict,
    *,
    command: str | None = None,
    collection_config: dict | None = None,
    overwrite: bool = False,
    arg: str = "--minari",
):
    """Write one task's dataset (``arrays``, ``meta`` as :func:`train.distill.load_dataset`
    gives them) as the Minari dataset ``dataset_id``, atomically (module docstring).

    :param command: the command line that made it (metadata ``hunt.command``).
    :param collection_config: ``train.distill``'s config of the collection, if known.
    :param overwrite: replace an existing dataset of that id (otherwise refused).
    :return: the ``minari.MinariDataset``, read back from its final place.
    """
    from gymnasium import spaces

    from eval.provenance import build_info
    from eval.rollout import make_env

    final = check_target(dataset_id, meta["env_id"], overwrite, arg)
    minari = _require_minari(arg)
    from minari.storage import get_dataset_path

    root = str(get_dataset_path())
    buffers, episode_metas = _episode_buffers(arrays)
    hunt = {
        "layout": LAYOUT,
        "meta": meta,
        "arrays": sorted(arrays),
        "expert_config": _expert_config(meta.get("expert", ""), meta["env_id"]),
        "command": command,
        "collection_config": collection_config,
        "package_version": build_info()["package_version"],
        "commit": build_info()["commit"],
    }
    observation_space = spaces.Box(-np.inf, np.inf, (int(meta["obs_dim"]),), np.float32)  # FlattenHuntObservation's
    staging = tempfile.mkdtemp(prefix=".staging-", dir=root)
    aside = None  # an overwritten dataset, moved into the staging folder until the new one is in place
    try:
        env = make_env(meta["env_id"], meta.get("env_kwargs") or {})
        try:
            with _datasets_path(staging), warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=r"`(code_permalink|author_email|eval_env)` is set to None")
                dataset = minari.create_dataset_from_buffers(
                    dataset_id,
                    buffers,
                    env=env,
                    observation_space=observation_space,
                    action_space=env.action_space,
                    algorithm_name=f"HUNT expert ({meta.get('expert')}), train.distill --method collect",
                    author=_AUTHOR,
                    description=(
                        f"HUNT Gym {meta['env_id']} expert episodes for distillation: flattened observations, the "
                        f"expert's {meta['action_type']} labels as actions, per-step labels in infos "
                        "(layout: train/minari_data.py)"
                    ),
                    data_format=DATA_FORMAT,
                )
                dataset.storage.update_episode_metadata(episode_metas)
                dataset.storage.update_metadata({"hunt": hunt})
        finally:
            env.close()
        _ensure_namespace("hunt")
        built = os.path.join(staging, dataset_id)
        os.makedirs(os.path.dirname(final), exist_ok=True)
        if os.path.exists(final):  # overwrite (check_target refused it otherwise)
            aside = os.path.join(staging, "replaced")
            os.rename(final, aside)
        os.rename(built, final)
        aside = None
    finally:
        if aside is not None and not os.path.exists(final):  # interrupted between the two renames
            os.rename(aside, final)
        shutil.rmtree(staging, ignore_errors=True)
    return minari.load_dataset(dataset_id)


def _ensure_namespace(namespace: str) -> None:
    from minari.namespace import create_namespace, list_local_namespaces

    if namespace not in list_local_namespaces():
        create_namespace(namespace, description="HUNT Gym quadrotor datasets (train.minari_data)")


# --------------------------------------------------------------------------- Minari -> npz
def read_minari(dataset_id: str, arg: str = "--data") -> tuple[dict, dict]:
    """``(arrays, meta)`` of the Minari dataset ``dataset_id``, exactly as
    :func:`train.distill.load_dataset` gives them for the npz it was made of (offline:
    nothing is downloaded)."""
    from train.distill import episode_table

    check_dataset_id(dataset_id, arg=arg)
    minari = _require_minari(arg)
    try:
        dataset = minari.load_dataset(dataset_id)
    except FileNotFoundError:
        from minari.storage import get_dataset_path

        have = sorted(minari.list_local_datasets())
        raise FileNotFoundError(
            f"{arg} {MINARI_PREFIX}{dataset_id}: no such Minari dataset in {get_dataset_path()} "
            f"(MINARI_DATASETS_PATH); local datasets: {', '.join(have) or 'none'}"
        ) from None
    hunt = dataset.storage.metadata.get("hunt") or {}
    if hunt.get("layout") != LAYOUT:
        raise ValueError(f"{arg} {MINARI_PREFIX}{dataset_id}: not a {LAYOUT} dataset (written by train.minari_data)")
    episodes = list(dataset.iterate_episodes())
    ep_meta = list(dataset.storage.get_episode_metadata(dataset.episode_indices))
    n = [len(e.actions) for e in episodes]
    per_step = {
        "obs": np.concatenate([e.observations[:-1] for e in episodes]),
        "actions": np.concatenate([e.actions for e in episodes]),
        "episode": np.repeat(np.arange(len(episodes), dtype=np.int32), n),
    }
    for key in ("step", "expert_acted", "tracking", "velocity_actions"):
        if key in hunt["arrays"]:
            rows = [e.infos[key][:-1] for e in episodes]
            per_step[key] = np.concatenate([r[:, 0] if key in _SCALAR_INFOS else r for r in rows])
    if "rewards" in hunt["arrays"]:
        per_step["rewards"] = np.concatenate([e.rewards for e in episodes]).astype(np.float32)
    per_episode = episode_table(ep_meta)
    if "ep_final_obs" in hunt["arrays"]:
        per_episode["ep_final_obs"] = np.stack([e.observations[-1] for e in episodes]).astype(np.float32)
    arrays = {**per_step, **per_episode}
    return {k: arrays[k] for k in hunt["arrays"]}, hunt["meta"]


# --------------------------------------------------------------------------- command line
@dataclass
class Args:
    source: str = ""
    """the dataset to convert: an .npz of train.distill --method collect, or minari:<id>"""
    to: str = ""
    """where it goes: a Minari id (hunt/<task>-expert-v<N>, for an .npz source) or an .npz path"""
    overwrite: bool = False
    """replace an existing dataset at --to (otherwise refused)"""

    def __post_init__(self):
        if not self.source or not self.to:
            raise ValueError("give --source (an .npz or minari:<id>) and --to (a Minari id or an .npz path)")
        if (dataset_id_of(self.source) is None) == (dataset_id_of(self.to) is None):
            raise ValueError(
                f"--source {self.source!r} and --to {self.to!r}: one of them must be an .npz path and the other a "
                f"Minari id ({MINARI_PREFIX}hunt/<task>-expert-v<N>)"
            )
        for flag, entry in (("--source", self.source), ("--to", self.to)):
            dataset_id = dataset_id_of(entry)
            if dataset_id is not None:
                check_dataset_id(dataset_id, arg=flag)
        if dataset_id_of(self.to) is None and not self.to.endswith(".npz"):
            raise ValueError(f"--to {self.to!r}: an .npz path ends in .npz")


def _collection_config(npz_path: str) -> dict | None:
    """``train.distill``'s ``<name>_config.json`` beside ``<name>_data.npz``, if there."""
    if not npz_path.endswith("_data.npz"):
        return None
    path = npz_path[: -len("_data.npz")] + "_config.json"
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def main(argv=None) -> dict:
    from eval.io import save_npz_atomic
    from train.distill import DATASET_FORMAT

    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m train.minari_data")
    target_id = dataset_id_of(args.to)
    try:
        arrays, meta = load_data(args.source, "--source")
        if target_id is not None:
            write_minari(
                target_id,
                arrays,
                meta,
                command=shlex.join(["python", "-m", "train.minari_data", *argv]),
                collection_config=_collection_config(args.source),
                overwrite=args.overwrite,
                arg="--to",
            )
            where = f"{MINARI_PREFIX}{target_id}"
        else:
            if os.path.exists(args.to) and not args.overwrite:
                raise FileExistsError(f"--to {args.to}: the file exists; pass --overwrite to replace it")
            meta_json = np.array(json.dumps({**meta, "format": meta.get("format", DATASET_FORMAT)}))
            save_npz_atomic(args.to, {**arrays, "meta": meta_json})
            where = args.to
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        raise SystemExit(f"python -m train.minari_data: error: {exc}") from None
    summary = {"source": args.source, "to": where, "episodes": len(arrays["ep_seed"]), "samples": len(arrays["obs"])}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
