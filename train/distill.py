"""Collect the HUNT expert's datasets: the data step of distillation.

::

    python -m train.distill --method collect --env HuntForest-v0 --episodes 100 \
        --speed-range 2,8 --noise-std 0.05 --out runs/data --name expert_forest

writes ``runs/data/expert_forest_data.npz`` (one task's expert episodes, labels of both
action types), which ``python -m train.student --data ...`` trains students on (BC and
expert-gated DAgger, MLP or recurrent: :mod:`train.student` is the one trainer).  With
``--minari hunt/forest-expert-v0`` the same episodes are also written as that Minari
dataset (layout and id rules: :mod:`train.minari_data`; ``--data minari:<id>`` reads it).

Reads top to bottom: arguments, the episodes (the one rollout loop,
:func:`eval.rollout.run_episodes`: worker processes or a Ray cluster with ``--backend
ray``, a per-episode timeout, a progress bar), the dataset on disk.  :func:`fly_labelled`
and the dataset format are also what ``train.student``'s DAgger rounds fly and write.

Every episode is one training seed (``eval.seeds``, test seeds are refused), flown by
:class:`train.labelling.LabellingPolicy` in the rollout loop: the expert flies every step
(its executed action perturbed by ``--noise-std``, DART; the label stays clean), and a
``1 - default_speed_share`` share of the episodes is commanded at a speed drawn from
``--speed-range``.  An episode that fails (an exception, a non-finite action, the
wall-time limit, a lost worker) is reported and left out of the dataset; the run goes on.

Dataset (``--dataset-out``, default ``<out>/<name>_data.npz``; ``np.savez_compressed``,
written atomically):

===================  =========  ===========================================================
array                shape      meaning
===================  =========  ===========================================================
``obs``              (N, D)     :class:`hunt_env.FlattenHuntObservation` vector (float32, not normalised)
``actions``          (N, 4)     the expert's action in the env's normalised action space (float32)
``episode``          (N,)       episode index into the per-episode arrays (int32)
``step``             (N,)       control step within the episode (int32)
``expert_acted``     (N,)       1 where the executed action was the expert's (uint8)
``ep_seed``          (E,)       the episode's ``env.reset`` seed (int64)
``ep_round``         (E,)       DAgger round (0: expert data) (int16)
``ep_beta``          (E,)       expert probability of the episode's labelling (float32)
``ep_return``        (E,)       episode return (float32)
``ep_success``       (E,)       ``info["is_success"]`` at the end (uint8)
``ep_termination``   (E,)       termination reason (str)
``ep_speed``         (E,)       commanded speed drawn for the episode [m/s]; NaN: the task's own
``tracking``         (N,)       1 where the expert was in its track mode (uint8)
``velocity_actions`` (N, 4)     the ``velocity`` label of the expert's plan (absent without a plan)
``rewards``          (N,)       the env's reward for the row's step (float32; an episode's rewards sum
                                to its ``ep_return`` up to float32 rounding); absent where the npz predates it
``ep_final_obs``     (E, D)     the flattened observation after the episode's last step (float32);
                                absent where the npz predates it
``meta``             ()         JSON: env id and keywords, action type, obs_dim, depth grid, expert
===================  =========  ===========================================================
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from eval.io import save_npz_atomic, write_json_atomic
from eval.rollout import EpisodeSpec, RolloutOptions, make_env, require_ray
from hunt_env.cli import parse_args, to_config
from hunt_env.validation import check_at_least, check_in_range, check_pair
from train.common import TaskOptions
from train.labelling import Labelling

__all__ = ["Args", "collect", "fly_labelled", "episode_kwargs", "load_dataset", "save_dataset", "main"]

DATASET_FORMAT = "hunt-gym-dataset/1"
#: The one ``--method``: BC and DAgger students are :mod:`train.student`'s.
METHODS = ("collect",)
#: ``--method`` values of the training path that moved to :mod:`train.student`.
STUDENT_METHODS = ("bc", "dagger")
#: The commanded speed of a training episode is drawn from ``default_rng([SPEED_SEED, seed])``.
SPEED_SEED = 4231


def student_method_moved(
    method: str, env: str = "HuntForest-v0", action_type: str = "ctbr", episodes: int | str = 25
) -> str:
    """What ``--method bc|dagger`` says: the two commands that replace it."""
    short = env.replace("Hunt", "").replace("-v0", "").lower()
    return (
        f"--method {method} is gone from train.distill, which only collects expert datasets; the students "
        f"(BC and expert-gated DAgger, --arch mlp for the MLP student) are trained by train.student:\n"
        f"  python -m train.distill --method collect --env {env} --action-type {action_type} --episodes {episodes} "
        f"--out runs/data --name expert_{short}\n"
        f"  python -m train.student --data runs/data/expert_{short}_data.npz --arch mlp --action-type {action_type} "
        f"--method {method} --out runs/students\n"
        f"(python -m train.student --help lists its options)"
    )


@dataclass
class Args(TaskOptions, RolloutOptions):
    method: str = "collect"
    """collect: the expert dataset (BC and DAgger students: python -m train.student)"""
    expert: str = "hunt"
    """policies.load spec of the expert"""
    episodes: int = 25
    """expert episodes"""
    seed_offset: int = 0
    """first training seed used (offset into the train suite)"""
    speed_range: tuple[float, ...] = ()
    """(min, max) [m/s]: episodes not at the task's speed fly a speed drawn uniformly from it"""
    default_speed_share: float = 0.5
    """share of episodes at the task's own commanded speed when --speed-range is given"""
    noise_std: float = 0.0
    """DART: noise on the expert's executed action (normalised units; the label is clean)"""
    out: str = "runs/distill"
    """output folder (dataset, config, history)"""
    dataset_out: str | None = None
    """where the dataset is written (default <out>/<name>_data.npz)"""
    name: str | None = None
    """output name (default collect_<env>_<action_type>)"""
    minari: str | None = None
    """also write the dataset as this Minari dataset, hunt/<task>-expert-v<N> (train.minari_data)"""
    minari_overwrite: bool = False
    """replace an existing Minari dataset of that id (otherwise refused before collecting)"""

    def __post_init__(self):
        if self.method in STUDENT_METHODS:
            raise ValueError(student_method_moved(self.method, self.env, self.action_type))
        super().__post_init__()
        if self.method not in METHODS:
            raise ValueError(f"--method must be one of {METHODS}, got {self.method!r}")
        check_at_least("--episodes", self.episodes, 1)
        check_at_least("--seed-offset", self.seed_offset, 0)
        if self.speed_range:
            check_pair("--speed-range", self.speed_range, 0.1, 20.0)
        check_in_range("--default-speed-share", self.default_speed_share, 0.0, 1.0)
        check_in_range("--noise-std", self.noise_std, 0.0, 1.0)
        if self.minari is not None:
            from train.minari_data import check_dataset_id

            check_dataset_id(self.minari, self.env, "--minari")

    @property
    def run_name(self) -> str:
        short = self.env.replace("Hunt", "").replace("-v0", "").lower()
        return self.name or f"{self.method}_{short}_{self.action_type}"


# --------------------------------------------------------------------------- collection
def collect(args: Args, seeds, desc: str = "episodes") -> tuple[list[dict], list[dict]]:
    """Fly the expert's episodes (round 0) through the rollout loop with ``args``' workers,
    backend and timeout: :func:`fly_labelled` with the expert flying every step.

    :param seeds: the episodes' training seeds.
    :return: ``(episodes, failed)`` as :func:`fly_labelled`.
    """
    flights = [
        (
            s,
            episode_kwargs(args.gym_kwargs, s, args.speed_range, args.default_speed_share),
            Labelling(args.expert, coin_seed=s, noise_std=args.noise_std),
        )
        for s in seeds
    ]
    return fly_labelled(args, args.env, flights, 0, desc)


def fly_labelled(
    options: RolloutOptions,
    env_id: str,
    flights: Sequence[tuple[int, Mapping, Labelling]],
    rnd: int,
    desc: str = "episodes",
) -> tuple[list[dict], list[dict]]:
    """Fly labelled episodes through the rollout loop (:func:`eval.rollout.run_episodes`
    with ``options``' workers, backend, timeout and progress bar): the expert data here,
    and ``train.student``'s DAgger rounds.

    :param flights: ``(training seed, gym.make keywords, Labelling)`` of each episode.
    :param rnd: the DAgger round the episodes belong to (0: expert data).
    :return: ``(episodes, failed)``: the dataset's episodes in the order of ``flights``
        (layout of :func:`save_dataset`), and ``{"seed", "error"}`` of each failed episode
        (reported on stderr, left out of the dataset).
    """
    specs = [
        EpisodeSpec(env_id, lab.name, int(s), dict(kw), timeout_s=options.episode_timeout, policy_factory=lab)
        for s, kw, lab in flights
    ]
    by_seed = {r["seed"]: r for r in options.run(specs, desc=desc)}
    episodes, failed = [], []
    for s, _, lab in flights:
        record = by_seed[int(s)]
        if record["status"] != "ok" or "episode_data" not in record:
            failed.append({"seed": int(s), "error": record["error"]})
            print(f"{desc}: episode seed {s} failed and is left out: {record['error']}", file=sys.stderr)
            continue
        episodes.append(_dataset_episode(record, rnd, lab.beta))
    return episodes, failed


def episode_kwargs(gym_kwargs: Mapping, seed: int, speed_range=(), default_speed_share: float = 0.5) -> dict:
    """The ``gym.make`` keywords of training episode ``seed``: ``gym_kwargs``, and a
    commanded speed drawn from ``speed_range`` [m/s] for a ``1 - default_speed_share``
    share of the seeds (none without a range)."""
    kwargs = dict(gym_kwargs)
    if speed_range:
        rng = np.random.default_rng([SPEED_SEED, int(seed)])
        if rng.random() >= default_speed_share:
            kwargs["speed"] = float(rng.uniform(*speed_range))
    return kwargs


def _dataset_episode(record: dict, rnd: int, beta: float) -> dict:
    """One episode in the layout of :func:`save_dataset`, from its rollout record."""
    data, m = record["episode_data"], record["metrics"]
    return {
        "obs": data["obs"],
        "actions": data["actions"],
        "velocity_actions": data.get("velocity_actions"),
        "tracking": data.get("tracking"),
        "speed": float(record["env_kwargs"].get("speed", math.nan)) if "env_kwargs" in record else math.nan,
        "expert_acted": data["expert_acted"],
        "rewards": data.get("rewards"),
        "final_obs": data.get("final_obs"),
        "seed": int(record["seed"]),
        "round": int(rnd),
        "beta": float(beta),
        "return": float(m["return"]),
        "success": bool(m["success"]),
        "termination": str(m["termination"]),
        "steps": int(m["steps"]),
    }


# --------------------------------------------------------------------------- dataset
def episode_table(episodes) -> dict[str, np.ndarray]:
    """The per-episode arrays (``ep_seed`` ... ``ep_speed`` of the layout) of mappings with
    ``seed``, ``round``, ``beta``, ``return``, ``success``, ``termination`` and ``speed``
    (absent or ``None``: NaN, the task's own)."""
    return {
        "ep_seed": np.array([e["seed"] for e in episodes], np.int64),
        "ep_round": np.array([e["round"] for e in episodes], np.int16),
        "ep_beta": np.array([e["beta"] for e in episodes], np.float32),
        "ep_return": np.array([e["return"] for e in episodes], np.float32),
        "ep_success": np.array([e["success"] for e in episodes], np.uint8),
        "ep_termination": np.array([e["termination"] for e in episodes]),
        "ep_speed": np.array([math.nan if e.get("speed") is None else e["speed"] for e in episodes], np.float32),
    }


def save_dataset(path: str, episodes: list[dict], meta: dict) -> None:
    """Write the episodes in the documented ``.npz`` layout (module docstring), atomically."""
    n_per = [len(e["obs"]) for e in episodes]
    arrays = {
        "obs": np.concatenate([e["obs"] for e in episodes]).astype(np.float32),
        "actions": np.concatenate([e["actions"] for e in episodes]).astype(np.float32),
        "episode": np.repeat(np.arange(len(episodes), dtype=np.int32), n_per),
        "step": np.concatenate([np.arange(n, dtype=np.int32) for n in n_per]),
        "expert_acted": np.concatenate([e["expert_acted"] for e in episodes]).astype(np.uint8),
        **episode_table(episodes),
        "meta": np.array(json.dumps({"format": DATASET_FORMAT, **meta})),
    }
    if all(e.get("tracking") is not None for e in episodes):
        arrays["tracking"] = np.concatenate([e["tracking"] for e in episodes]).astype(np.uint8)
    if all(e.get("velocity_actions") is not None for e in episodes):
        arrays["velocity_actions"] = np.concatenate([e["velocity_actions"] for e in episodes]).astype(np.float32)
    if all(e.get("rewards") is not None for e in episodes):
        for e in episodes:
            if len(e["rewards"]) != len(e["obs"]):
                raise ValueError(
                    f"episode seed {e['seed']}: {len(e['rewards'])} rewards for {len(e['obs'])} steps (one per step)"
                )
        arrays["rewards"] = np.concatenate([np.asarray(e["rewards"], np.float32) for e in episodes])
    if all(e.get("final_obs") is not None for e in episodes):
        final = np.stack([np.asarray(e["final_obs"], np.float32) for e in episodes])
        if final.shape[1:] != arrays["obs"].shape[1:]:
            raise ValueError(f"final observations of shape {final.shape[1:]}, the rows' are {arrays['obs'].shape[1:]}")
        arrays["ep_final_obs"] = final
    save_npz_atomic(path, arrays)


def load_dataset(path: str) -> tuple[dict, dict]:
    """``(arrays, meta)`` of a dataset file (no pickles: ``allow_pickle=False``)."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays.pop("meta")))
    if meta.get("format") != DATASET_FORMAT:
        raise ValueError(f"{path}: not a {DATASET_FORMAT} dataset (format {meta.get('format')!r})")
    return arrays, meta


def _episodes_from_arrays(arrays: dict) -> list[dict]:
    out = []
    for e in range(len(arrays["ep_seed"])):
        m = arrays["episode"] == e
        out.append(
            {
                "obs": arrays["obs"][m],
                "actions": arrays["actions"][m],
                "velocity_actions": arrays["velocity_actions"][m] if "velocity_actions" in arrays else None,
                "tracking": arrays["tracking"][m] if "tracking" in arrays else None,
                "speed": float(arrays["ep_speed"][e]) if "ep_speed" in arrays else math.nan,
                "expert_acted": arrays["expert_acted"][m],
                "rewards": arrays["rewards"][m] if "rewards" in arrays else None,
                "final_obs": arrays["ep_final_obs"][e] if "ep_final_obs" in arrays else None,
                "seed": int(arrays["ep_seed"][e]),
                "round": int(arrays["ep_round"][e]),
                "beta": float(arrays["ep_beta"][e]),
                "return": float(arrays["ep_return"][e]),
                "success": bool(arrays["ep_success"][e]),
                "termination": str(arrays["ep_termination"][e]),
                "steps": int(m.sum()),
            }
        )
    return out


# --------------------------------------------------------------------------- main
def _summary(episodes: list[dict], failed: list[dict]) -> dict:
    return {
        "round": 0,
        "beta": 1.0,
        "episodes": len(episodes),
        "failed": len(failed),
        "samples": int(sum(len(e["obs"]) for e in episodes)),
        "success_rate": float(np.mean([e["success"] for e in episodes])),
        "terminations": sorted({e["termination"] for e in episodes}),
        "total_samples": int(sum(len(e["obs"]) for e in episodes)),
    }


def _refuse_student_methods(argv: Sequence[str]) -> None:
    """``--method bc|dagger`` stops before argparse meets the training options that went
    with it, saying which commands replace it."""
    pre = argparse.ArgumentParser(add_help=False)
    for flag, default in (
        ("--method", None),
        ("--env", "HuntForest-v0"),
        ("--action-type", "ctbr"),
        ("--episodes", 25),
    ):
        pre.add_argument(flag, default=default)
    given, _ = pre.parse_known_args(argv)
    if given.method in STUDENT_METHODS:
        message = student_method_moved(given.method, given.env, given.action_type, given.episodes)
        raise SystemExit(f"python -m train.distill: error: {message}")


def main(argv=None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    _refuse_student_methods(argv)
    args = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m train.distill")
    if args.backend == "ray":
        require_ray()  # before any output is written
    from eval.seeds import training_seeds
    from policies.learned import flat_observation_info

    if args.minari is not None:
        from train.minari_data import check_target

        try:  # before anything is flown or written
            check_target(args.minari, args.env, args.minari_overwrite)
        except FileExistsError as exc:
            raise SystemExit(f"python -m train.distill: error: {exc}") from None
    t_start = time.perf_counter()
    name = args.run_name
    os.makedirs(args.out, exist_ok=True)
    data_path = args.dataset_out or os.path.join(args.out, f"{name}_data.npz")
    write_json_atomic(os.path.join(args.out, f"{name}_config.json"), to_config(args))
    probe = make_env(args.env, args.gym_kwargs)
    try:
        obs_dim, grid, _ = flat_observation_info(probe)
    finally:
        probe.close()
    meta = {
        "env_id": args.env,
        "env_kwargs": args.gym_kwargs,
        "action_type": args.action_type,
        "obs_dim": obs_dim,
        "depth_grid": list(grid) if grid else None,
        "expert": args.expert,
    }
    seeds = training_seeds(args.episodes, offset=args.seed_offset, caller="train.distill")
    episodes, failed = collect(args, seeds, desc=f"expert {args.env}")
    if not episodes:
        raise SystemExit(f"no expert episode completed; the first failure: {failed[0]['error']}")
    save_dataset(data_path, episodes, meta)
    summary = {"dataset": data_path}
    if args.minari is not None:
        from train.minari_data import write_minari

        command = shlex.join(["python", "-m", "train.distill", *argv])
        arrays, written_meta = load_dataset(data_path)  # the Minari dataset holds exactly what the npz does
        config = to_config(args)
        write_minari(
            args.minari,
            arrays,
            written_meta,
            command=command,
            collection_config=config,
            overwrite=args.minari_overwrite,
        )
        summary["minari"] = args.minari
    summary.update(wall_s=time.perf_counter() - t_start, **_summary(episodes, failed))
    write_json_atomic(os.path.join(args.out, f"{name}_history.json"), summary)
    print(json.dumps(summary, default=str))
    return summary


if __name__ == "__main__":
    main()
