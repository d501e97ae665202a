"""Distil the HUNT expert into an MLP student: behaviour cloning or DAgger.

::

    python -m train.distill --method bc --env HuntForest-v0 --expert hunt --action-type ctbr \
        --episodes 25 --out checkpoints --name bc_forest_ctbr
    python -m train.distill --method dagger --env HuntForest-v0 --expert hunt --action-type ctbr \
        --episodes 20 --dagger-rounds 3 --dagger-episodes 10 --out checkpoints --name dagger_forest_ctbr

Reads top to bottom: arguments, data collection (parallel worker processes, a progress
bar), the dataset on disk, BC, DAgger rounds, the student saved as an SB3 PPO zip.

The HumanCompatibleAI ``imitation`` library, the usual choice, pins gymnasium ~0.29 and
stable-baselines3 ~2.2.1, so it cannot be installed beside gymnasium 1.x: BC and DAgger
are implemented here on SB3's own ``ActorCriticPolicy``.

Data collection.  Every episode is one training seed (``eval.seeds``, test seeds are
refused).  The expert flies (``beta = 1``) or shadows the rollout: at every step it
receives the observation (so its UKFs, mode switch and NMPC warm start stay
consistent) and its action is the label; with probability ``beta`` the expert's action
is executed, otherwise the student's (DAgger).  ``beta`` of round ``i >= 1`` is
``beta0 * beta_decay^(i-1)``; round 0 is the expert's own data.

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
``ep_beta``          (E,)       expert probability of the round (float32)
``ep_return``        (E,)       episode return (float32)
``ep_success``       (E,)       ``info["is_success"]`` at the end (uint8)
``ep_termination``   (E,)       termination reason (str)
``meta``             ()         JSON: env id and keywords, action type, obs_dim, depth grid, expert
===================  =========  ===========================================================

Training: the actor mean of an SB3 ``ActorCriticPolicy`` (MLP, hover-centred outputs:
the label is ``a_expert - hover_offset``) regresses the labels with MSE, inputs
normalised with the dataset's mean and variance (the same statistics a VecNormalize
would hold; saved in the zip).  DAgger retrains on the aggregate after every round,
warm-started from the previous student.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass

import numpy as np

from hunt_env.cli import parse_args, to_config
from train.common import (
    TaskOptions,
    atomic_path,
    evaluate,
    hover_offset,
    obs_norm_dict,
    policy_meta,
    ppo_for_spaces,
    set_torch_threads,
    summarise,
    write_json,
    write_policy_zip,
)

__all__ = ["Args", "collect", "train_bc", "make_student", "save_student", "load_dataset", "save_dataset", "main"]

DATASET_FORMAT = "hunt-gym-dataset/1"


@dataclass
class Args(TaskOptions):
    method: str = "bc"
    """bc or dagger"""
    expert: str = "hunt"
    """policies.load spec of the expert"""
    episodes: int = 25
    """expert episodes (the BC data; DAgger's round 0)"""
    dagger_rounds: int = 3
    """DAgger rounds after the expert data"""
    dagger_episodes: int = 10
    """episodes per DAgger round"""
    beta0: float = 0.5
    """expert probability of DAgger round 1"""
    beta_decay: float = 0.5
    """beta of round i is beta0 * beta_decay^(i-1)"""
    workers: int = 2
    """data-collection processes (0: in this process)"""
    seed_offset: int = 0
    """first training seed used (offset into the train suite)"""
    epochs: int = 40
    """BC epochs on the expert data"""
    dagger_epochs: int = 20
    """epochs after each DAgger round (warm-started)"""
    batch_size: int = 256
    """minibatch size"""
    lr: float = 1e-3
    """Adam learning rate"""
    weight_decay: float = 0.0
    """Adam weight decay"""
    net_arch: tuple[int, ...] = (256, 256)
    """actor hidden layers"""
    vf_arch: tuple[int, ...] = (64, 64)
    """critic hidden layers (untrained here; for PPO fine-tuning)"""
    activation: str = "relu"
    """relu or tanh"""
    normalize: bool = True
    """normalise inputs with the dataset statistics"""
    dataset: str | None = None
    """reuse this expert dataset (.npz) instead of collecting round 0"""
    out: str = "runs/distill"
    """output folder (student zip, config, history)"""
    dataset_out: str | None = None
    """where the dataset is written (default <out>/<name>_data.npz)"""
    name: str | None = None
    """output name (default <method>_<env>_<action_type>)"""
    torch_threads: int = 1
    """torch threads for training"""
    seed: int = 0
    """seed of torch, minibatches and the beta coin"""
    eval_episodes: int = 0
    """evaluate the student on this many validation seeds at the end (0: skip)"""
    progress: bool = True
    """progress bars"""

    def __post_init__(self):
        super().__post_init__()
        if self.method not in ("bc", "dagger"):
            raise ValueError(f"--method must be bc or dagger, got {self.method!r}")
        if self.activation not in ("relu", "tanh"):
            raise ValueError(f"--activation must be relu or tanh, got {self.activation!r}")
        if self.episodes < 1 and self.dataset is None:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if not 0.0 <= self.beta0 <= 1.0 or not 0.0 <= self.beta_decay <= 1.0:
            raise ValueError("--beta0 and --beta-decay must be in [0, 1]")
        for name in ("dagger_rounds", "dagger_episodes", "workers", "epochs", "dagger_epochs", "seed_offset"):
            if getattr(self, name) < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")

    @property
    def run_name(self) -> str:
        short = self.env.replace("Hunt", "").replace("-v0", "").lower()
        return self.name or f"{self.method}_{short}_{self.action_type}"


# --------------------------------------------------------------------------- collection
_WORKER: dict = {}


def _worker_env(env_id: str, env_kwargs: dict, expert_spec: str):
    """Per-process environment, flattener and expert, built once and reused."""
    key = json.dumps([env_id, env_kwargs, expert_spec], sort_keys=True)
    if _WORKER.get("key") != key:
        import gymnasium as gym

        import hunt_env
        import policies

        if "env" in _WORKER:
            _WORKER["env"].close()
        env = gym.make(env_id, **env_kwargs)
        _WORKER.update(
            key=key,
            env=env,
            flatten=hunt_env.FlattenHuntObservation(env),
            expert=policies.load(expert_spec, env),
            students={},
        )
    return _WORKER["env"], _WORKER["flatten"], _WORKER["expert"]


def _worker_student(path: str, env):
    from policies.learned import load_learned

    key = (path, os.path.getmtime(path))
    cache = _WORKER["students"]
    if key not in cache:
        cache.clear()
        cache[key] = load_learned(path, env)
    return cache[key]


def rollout_episode(task: dict) -> dict:
    """One episode: the expert shadows every step and labels it; with probability
    ``beta`` its action is executed, else the student's.  Picklable for workers."""
    import torch as th

    th.set_num_threads(1)
    env, flatten, expert = _worker_env(task["env_id"], task["env_kwargs"], task["expert"])
    student = _worker_student(task["student"], env) if task.get("student") else None
    rng = np.random.default_rng(task["coin_seed"])
    obs, info = env.reset(seed=int(task["seed"]))
    expert.reset(int(task["seed"]))
    if student is not None:
        student.reset(int(task["seed"]))
    rows_obs, rows_act, rows_expert = [], [], []
    ret, steps = 0.0, 0
    while True:
        label = np.asarray(expert.act(obs), dtype=np.float32)  # every observation reaches the expert
        rows_obs.append(flatten.observation(obs))
        rows_act.append(label)
        use_expert = student is None or rng.random() < task["beta"]
        action = label if use_expert else np.asarray(student.act(obs), dtype=np.float32)
        rows_expert.append(use_expert)
        obs, reward, terminated, truncated, info = env.step(action)
        ret += float(reward)
        steps += 1
        if terminated or truncated:
            break
    return {
        "obs": np.asarray(rows_obs, np.float32),
        "actions": np.asarray(rows_act, np.float32),
        "expert_acted": np.asarray(rows_expert, np.uint8),
        "seed": int(task["seed"]),
        "round": int(task["round"]),
        "beta": float(task["beta"]),
        "return": ret,
        "success": bool(info.get("is_success", False)),
        "termination": str(info.get("termination")),
        "steps": steps,
    }


def collect(tasks: list[dict], workers: int, desc: str, progress: bool = True) -> list[dict]:
    """Run ``tasks`` (:func:`rollout_episode`) in ``workers`` spawn processes with a
    progress bar; results in task order."""
    from tqdm.auto import tqdm

    results: list[dict | None] = [None] * len(tasks)
    bar = tqdm(total=len(tasks), desc=desc, unit="ep", disable=not progress)
    if workers <= 0:
        for i, t in enumerate(tasks):
            results[i] = rollout_episode(t)
            bar.update()
    else:
        import multiprocessing as mp

        os.environ.setdefault("OMP_NUM_THREADS", "1")
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, len(tasks))) as pool:
            done = 0
            for i, r in pool.imap_unordered(_indexed_rollout, list(enumerate(tasks))):
                results[i] = r
                done += 1
                bar.update()
                bar.set_postfix(success=f"{sum(x['success'] for x in results if x) / done:.2f}")
    bar.close()
    return results  # type: ignore[return-value]


def _indexed_rollout(item):
    i, task = item
    return i, rollout_episode(task)


# --------------------------------------------------------------------------- dataset
def save_dataset(path: str, episodes: list[dict], meta: dict) -> None:
    """Write the episodes in the documented ``.npz`` layout (module docstring), atomically."""
    n_per = [len(e["obs"]) for e in episodes]
    arrays = {
        "obs": np.concatenate([e["obs"] for e in episodes]).astype(np.float32),
        "actions": np.concatenate([e["actions"] for e in episodes]).astype(np.float32),
        "episode": np.repeat(np.arange(len(episodes), dtype=np.int32), n_per),
        "step": np.concatenate([np.arange(n, dtype=np.int32) for n in n_per]),
        "expert_acted": np.concatenate([e["expert_acted"] for e in episodes]).astype(np.uint8),
        "ep_seed": np.array([e["seed"] for e in episodes], np.int64),
        "ep_round": np.array([e["round"] for e in episodes], np.int16),
        "ep_beta": np.array([e["beta"] for e in episodes], np.float32),
        "ep_return": np.array([e["return"] for e in episodes], np.float32),
        "ep_success": np.array([e["success"] for e in episodes], np.uint8),
        "ep_termination": np.array([e["termination"] for e in episodes]),
        "meta": np.array(json.dumps({"format": DATASET_FORMAT, **meta})),
    }
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **arrays)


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
                "expert_acted": arrays["expert_acted"][m],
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


# --------------------------------------------------------------------------- the student
def make_student(obs_dim: int, net_arch, vf_arch, activation: str):
    """A fresh SB3 ``ActorCriticPolicy`` (inside a PPO container) for ``obs_dim`` inputs."""
    model = ppo_for_spaces(obs_dim, {"pi": list(net_arch), "vf": list(vf_arch)}, activation)
    return model


def train_bc(
    policy,
    obs: np.ndarray,
    targets: np.ndarray,
    epochs: int,
    batch_size: int = 256,
    lr: float = 1e-3,
    weight_decay: float = 0.0,
    seed: int = 0,
    progress: bool = False,
    desc: str = "BC",
) -> list[float]:
    """Regress the actor mean of an SB3 ``ActorCriticPolicy`` onto ``targets`` (MSE).

    :param obs: normalised inputs (N, D) float32.
    :param targets: policy-space labels (N, 4) (already hover-centred).
    :return: mean training loss of each epoch.
    """
    import torch as th
    from tqdm.auto import tqdm

    th.manual_seed(seed)
    rng = np.random.default_rng(seed)
    params = list(policy.mlp_extractor.policy_net.parameters()) + list(policy.action_net.parameters())
    opt = th.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    X = th.as_tensor(np.asarray(obs, np.float32))
    Y = th.as_tensor(np.asarray(targets, np.float32))
    n = len(X)
    history = []
    policy.train()
    bar = tqdm(range(epochs), desc=desc, unit="epoch", disable=not progress)
    for _ in bar:
        order = th.as_tensor(rng.permutation(n))
        total = 0.0
        for start in range(0, n, batch_size):
            idx = order[start : start + batch_size]
            latent = policy.mlp_extractor.forward_actor(policy.extract_features(X[idx]))
            loss = th.mean((policy.action_net(latent) - Y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        history.append(total / n)
        bar.set_postfix(mse=f"{history[-1]:.4f}")
    policy.eval()
    return history


def save_student(model, path: str, meta: dict) -> None:
    """Save the student as an SB3 PPO zip with ``hunt_gym.json`` (atomic)."""
    write_policy_zip(model, path, meta)


def _norm_stats(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = obs.mean(axis=0, dtype=np.float64)
    # A floor on the variance: constant inputs (the command) must not blow up noise.
    var = np.maximum(obs.var(axis=0, dtype=np.float64), 1e-4)
    return mean, var


def _normalise(obs, mean, var, clip=10.0):
    return np.clip((obs - mean) / np.sqrt(var + 1e-8), -clip, clip).astype(np.float32)


# --------------------------------------------------------------------------- main
def main(argv=None) -> dict:
    args = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m train.distill")
    import gymnasium as gym

    import hunt_env  # noqa: F401
    from eval.seeds import training_seeds

    set_torch_threads(args.torch_threads)
    t_start = time.perf_counter()
    name = args.run_name
    os.makedirs(args.out, exist_ok=True)
    zip_path = os.path.join(args.out, f"{name}.zip")
    data_path = args.dataset_out or os.path.join(args.out, f"{name}_data.npz")
    config = to_config(args)
    write_json(os.path.join(args.out, f"{name}_config.json"), config)

    probe = gym.make(args.env, **args.gym_kwargs)
    offset = hover_offset(probe.unwrapped.published)
    base_task = {"env_id": args.env, "env_kwargs": args.gym_kwargs, "expert": args.expert}

    # Round 0: the expert's own data.
    if args.dataset:
        arrays, dmeta = load_dataset(args.dataset)
        if dmeta.get("env_id") != args.env or dmeta.get("action_type") != args.action_type:
            raise SystemExit(
                f"--dataset {args.dataset} holds {dmeta.get('env_id')} / {dmeta.get('action_type')} data, "
                f"not {args.env} / {args.action_type}"
            )
        episodes = _episodes_from_arrays(arrays)
        next_offset = args.seed_offset + max(len(episodes), args.episodes)
    else:
        seeds = training_seeds(args.episodes, offset=args.seed_offset, caller="train.distill")
        tasks = [{**base_task, "seed": s, "beta": 1.0, "round": 0, "coin_seed": s, "student": None} for s in seeds]
        episodes = collect(tasks, args.workers, f"expert {args.env}", args.progress)
        next_offset = args.seed_offset + args.episodes
    from policies.learned import flat_observation_info

    obs_dim, grid, _ = flat_observation_info(probe)
    dmeta = {
        "env_id": args.env,
        "env_kwargs": args.gym_kwargs,
        "action_type": args.action_type,
        "obs_dim": obs_dim,
        "depth_grid": list(grid) if grid else None,
        "expert": args.expert,
    }
    save_dataset(data_path, episodes, dmeta)

    model = make_student(obs_dim, args.net_arch, args.vf_arch, args.activation)
    policy = model.policy
    history: dict = {"rounds": []}

    def fit(eps: list[dict], epochs: int, desc: str):
        obs = np.concatenate([e["obs"] for e in eps])
        # Policy-space labels, clipped to the Box that SB3 clips the policy's output to.
        act = np.clip(np.concatenate([e["actions"] for e in eps]) - offset, -1.0, 1.0)
        if args.normalize:
            mean, var = _norm_stats(obs)
            x = _normalise(obs, mean, var)
            norm = obs_norm_dict(mean, var)
        else:
            x, norm = obs, None
        losses = train_bc(
            policy, x, act, epochs, args.batch_size, args.lr, args.weight_decay, args.seed, args.progress, desc
        )
        return losses, norm

    def round_summary(eps, rnd, beta, losses):
        mine = [e for e in eps if e["round"] == rnd]
        return {
            "round": rnd,
            "beta": beta,
            "episodes": len(mine),
            "samples": int(sum(len(e["obs"]) for e in mine)),
            "success_rate": float(np.mean([e["success"] for e in mine])) if mine else math.nan,
            "terminations": sorted({e["termination"] for e in mine}),
            "final_loss": losses[-1] if losses else math.nan,
            "total_samples": int(sum(len(e["obs"]) for e in eps)),
        }

    def save(norm, method):
        meta = policy_meta(
            method,
            args.env,
            args.gym_kwargs,
            probe,
            {"pi": args.net_arch, "vf": args.vf_arch},
            args.activation,
            norm,
            config,
        )
        save_student(model, zip_path, meta)

    losses, norm = fit(episodes, args.epochs, "BC")
    history["rounds"].append(round_summary(episodes, 0, 1.0, losses))
    save(norm, "bc" if args.method == "bc" else "dagger")

    if args.method == "dagger":
        for rnd in range(1, args.dagger_rounds + 1):
            beta = args.beta0 * args.beta_decay ** (rnd - 1)
            seeds = training_seeds(args.dagger_episodes, offset=next_offset, caller="train.distill")
            next_offset += args.dagger_episodes
            tasks = [
                {
                    **base_task,
                    "seed": s,
                    "beta": beta,
                    "round": rnd,
                    "coin_seed": args.seed * 7919 + s,
                    "student": os.path.abspath(zip_path),
                }
                for s in seeds
            ]
            episodes += collect(tasks, args.workers, f"DAgger round {rnd} (beta {beta:.3f})", args.progress)
            save_dataset(data_path, episodes, dmeta)
            losses, norm = fit(episodes, args.dagger_epochs, f"DAgger fit {rnd}")
            history["rounds"].append(round_summary(episodes, rnd, beta, losses))
            save(norm, "dagger")

    history["wall_s"] = time.perf_counter() - t_start
    if args.eval_episodes:
        spec = f"{args.method}:{os.path.abspath(zip_path)}"
        recs = evaluate(spec, args.env, args.gym_kwargs, args.eval_episodes, workers=args.workers)
        history["validation"] = summarise(recs)
        history["validation_seeds"] = [r["seed"] for r in recs]
    write_json(os.path.join(args.out, f"{name}_history.json"), history)
    print(
        json.dumps(
            {"student": zip_path, "dataset": data_path, **{k: history[k] for k in history if k != "rounds"}},
            default=str,
        )
    )
    for r in history["rounds"]:
        print(json.dumps(r))
    probe.close()
    return history


if __name__ == "__main__":
    main()
