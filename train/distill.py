"""Distil the HUNT expert into an MLP student: behaviour cloning or DAgger.

::

    python -m train.distill --method bc --env HuntForest-v0 --expert hunt --action-type ctbr \
        --episodes 25 --out checkpoints --name bc_forest_ctbr
    python -m train.distill --method dagger --env HuntForest-v0 --expert hunt --action-type ctbr \
        --episodes 20 --dagger-rounds 3 --dagger-episodes 10 --out checkpoints --name dagger_forest_ctbr

Reads top to bottom: arguments, data collection (the one rollout loop,
:func:`eval.rollout.run_episodes`: worker processes or a Ray cluster with ``--backend
ray``, a per-episode timeout, a progress bar), the dataset on disk, BC, DAgger rounds,
the student saved as an SB3 PPO zip.

The HumanCompatibleAI ``imitation`` library, the usual choice, pins gymnasium ~0.29 and
stable-baselines3 ~2.2.1, so it cannot be installed beside gymnasium 1.x: BC and DAgger
are implemented here on SB3's own ``ActorCriticPolicy``.

Data collection.  Every episode is one training seed (``eval.seeds``, test seeds are
refused), flown by :class:`train.labelling.LabellingPolicy` in the rollout loop.  The
expert flies (``beta = 1``) or shadows the rollout: at every step it receives the
observation (so its UKFs, mode switch and NMPC warm start stay consistent) and its
action is the label; with probability ``beta`` the expert's action is executed,
otherwise the student's (DAgger).  ``beta`` of round ``i >= 1`` is
``beta0 * beta_decay^(i-1)``; round 0 is the expert's own data.  An episode that fails
(an exception, a non-finite action, the wall-time limit, a lost worker) is reported and
left out of the dataset; the run goes on.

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
``ep_speed``         (E,)       commanded speed drawn for the episode [m/s]; NaN: the task's own
``tracking``         (N,)       1 where the expert was in its track mode (uint8)
``velocity_actions`` (N, 4)     the ``velocity`` label of the expert's plan (absent without a plan)
``meta``             ()         JSON: env id and keywords, action type, obs_dim, depth grid, expert
===================  =========  ===========================================================

Training: the actor mean of an SB3 ``ActorCriticPolicy`` (MLP, hover-centred outputs:
the label is ``a_expert - hover``, ``hunt_env.actions.hover_action``) regresses the labels with MSE, inputs
normalised with the dataset's mean and variance (the same statistics a VecNormalize
would hold; saved in the zip).  DAgger retrains on the aggregate after every round,
warm-started from the previous student.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from eval.io import save_npz_atomic, write_json_atomic
from eval.rollout import EpisodeSpec, RolloutOptions, make_env, require_ray
from hunt_env.actions import hover_action
from hunt_env.cli import parse_args, to_config
from hunt_env.validation import check_at_least, check_in_range, check_pair, check_positive
from train.common import (
    TrainOptions,
    evaluate,
    obs_norm_dict,
    policy_meta,
    ppo_for_spaces,
    set_torch_threads,
    summarise,
    write_policy_zip,
)
from train.labelling import Labelling

__all__ = ["Args", "collect", "train_bc", "make_student", "save_student", "load_dataset", "save_dataset", "main"]

DATASET_FORMAT = "hunt-gym-dataset/1"
METHODS = ("bc", "dagger", "collect")
#: DAgger's coin of round >= 1 is seeded ``seed * COIN_SEED_STRIDE + episode seed``.
COIN_SEED_STRIDE = 7919
#: The commanded speed of a training episode is drawn from ``default_rng([SPEED_SEED, seed])``.
SPEED_SEED = 4231
#: Floor on the input variance: constant inputs (the command) must not blow up noise.
MIN_INPUT_VAR = 1e-4


@dataclass
class Args(TrainOptions, RolloutOptions):
    method: str = "bc"
    """bc, dagger, or collect (the expert dataset only, no student)"""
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
    seed_offset: int = 0
    """first training seed used (offset into the train suite)"""
    epochs: int = 40
    """BC epochs on the expert data"""
    dagger_epochs: int = 20
    """epochs after each DAgger round (warm-started)"""
    lr: float = 1e-3
    """Adam learning rate"""
    weight_decay: float = 0.0
    """Adam weight decay"""
    net_arch: tuple[int, ...] = (256, 256)
    activation: str = "relu"
    normalize: bool = True
    """normalise inputs with the dataset statistics"""
    speed_range: tuple[float, ...] = ()
    """(min, max) [m/s]: episodes not at the task's speed fly a speed drawn uniformly from it"""
    default_speed_share: float = 0.5
    """share of episodes at the task's own commanded speed when --speed-range is given"""
    noise_std: float = 0.0
    """DART: noise on the expert's executed action in its own episodes (normalised units)"""
    gate: float | None = None
    """expert-gated DAgger: the expert takes over past this action distance (None: beta coin)"""
    gate_growth: float = 1.5
    """the gate of round i is gate * gate_growth^(i-1)"""
    gate_speed_ref: float | None = None
    """[m/s]: an episode commanded faster than this has its gate scaled by ref / speed, so
    that the expert takes over sooner where a stray action costs more (None: one gate)"""
    takeover_steps: int = 25
    """steps the expert flies after a gated takeover"""
    dataset: str | None = None
    """reuse this expert dataset (.npz) instead of collecting round 0"""
    out: str = "runs/distill"
    """output folder (student zip, config, history)"""
    dataset_out: str | None = None
    """where the dataset is written (default <out>/<name>_data.npz)"""
    name: str | None = None
    """output name (default <method>_<env>_<action_type>)"""

    def __post_init__(self):
        super().__post_init__()
        if self.method not in METHODS:
            raise ValueError(f"--method must be one of {METHODS}, got {self.method!r}")
        if self.dataset is None:
            check_at_least("--episodes", self.episodes, 1)
        if not 0.0 <= self.beta0 <= 1.0 or not 0.0 <= self.beta_decay <= 1.0:
            raise ValueError("--beta0 and --beta-decay must be in [0, 1]")
        for name in ("dagger_rounds", "dagger_episodes", "epochs", "dagger_epochs", "seed_offset"):
            check_at_least(f"--{name.replace('_', '-')}", getattr(self, name), 0)
        if self.speed_range:
            check_pair("--speed-range", self.speed_range, 0.1, 20.0)
        check_in_range("--default-speed-share", self.default_speed_share, 0.0, 1.0)
        check_in_range("--noise-std", self.noise_std, 0.0, 1.0)
        if self.gate is not None:
            check_positive("--gate", self.gate)
        check_at_least("--gate-growth", self.gate_growth, 1.0)
        if self.gate_speed_ref is not None:
            check_positive("--gate-speed-ref", self.gate_speed_ref)
        check_at_least("--takeover-steps", self.takeover_steps, 1)

    @property
    def run_name(self) -> str:
        short = self.env.replace("Hunt", "").replace("-v0", "").lower()
        return self.name or f"{self.method}_{short}_{self.action_type}"


# --------------------------------------------------------------------------- collection
def collect(
    args: Args, seeds, rnd: int, beta: float, student: str | None = None, desc: str = "episodes"
) -> tuple[list[dict], list[dict]]:
    """Fly one round's episodes through the rollout loop (:func:`eval.rollout.run_episodes`
    with ``args``' workers, backend and timeout), labelled by ``args.expert``.

    :param seeds: the episodes' training seeds.
    :param rnd: the DAgger round (0: the expert flies every step).
    :param beta: probability that the expert's action is executed.
    :param student: ``policies.load`` spec of the student (rounds >= 1).
    :return: ``(episodes, failed)``: the dataset's episodes in seed order (layout of
        :func:`save_dataset`), and ``{"seed", "error"}`` of each failed episode (reported
        on stderr, left out of the dataset).
    """
    specs = []
    for s in seeds:
        coin_seed = s if rnd == 0 else args.seed * COIN_SEED_STRIDE + s
        kwargs = episode_kwargs(args, s)
        gate = None if args.gate is None or rnd == 0 else args.gate * args.gate_growth ** (rnd - 1)
        gate = speed_gate(gate, kwargs.get("speed"), args.gate_speed_ref)
        noise = args.noise_std if student is None else 0.0
        labelling = Labelling(args.expert, student, beta, coin_seed, gate, args.takeover_steps, noise)
        specs.append(
            EpisodeSpec(
                args.env,
                labelling.name,
                s,
                kwargs,
                timeout_s=args.episode_timeout,
                policy_factory=labelling,
            )
        )
    by_seed = {r["seed"]: r for r in args.run(specs, desc=desc)}
    episodes, failed = [], []
    for s in seeds:
        record = by_seed[int(s)]
        if record["status"] != "ok" or "episode_data" not in record:
            failed.append({"seed": int(s), "error": record["error"]})
            print(f"{desc}: episode seed {s} failed and is left out: {record['error']}", file=sys.stderr)
            continue
        episodes.append(_dataset_episode(record, rnd, beta))
    return episodes, failed


def speed_gate(gate: float | None, speed: float | None, ref: float | None) -> float | None:
    """The gate of an episode commanded at ``speed`` [m/s] (``None``: the task's own):
    ``gate * ref / speed`` above ``ref``, else ``gate`` (and ``None`` stays ``None``)."""
    if gate is None or ref is None or speed is None or speed <= ref:
        return gate
    return gate * ref / speed


def episode_kwargs(args: Args, seed: int) -> dict:
    """The ``gym.make`` keywords of training episode ``seed``: ``args.gym_kwargs``, and a
    commanded speed drawn from ``--speed-range`` for a ``1 - default_speed_share`` share."""
    kwargs = dict(args.gym_kwargs)
    if args.speed_range:
        rng = np.random.default_rng([SPEED_SEED, int(seed)])
        if rng.random() >= args.default_speed_share:
            kwargs["speed"] = float(rng.uniform(*args.speed_range))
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
        "seed": int(record["seed"]),
        "round": int(rnd),
        "beta": float(beta),
        "return": float(m["return"]),
        "success": bool(m["success"]),
        "termination": str(m["termination"]),
        "steps": int(m["steps"]),
    }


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
        "ep_speed": np.array([e.get("speed", math.nan) for e in episodes], np.float32),
        "meta": np.array(json.dumps({"format": DATASET_FORMAT, **meta})),
    }
    if all(e.get("tracking") is not None for e in episodes):
        arrays["tracking"] = np.concatenate([e["tracking"] for e in episodes]).astype(np.uint8)
    if all(e.get("velocity_actions") is not None for e in episodes):
        arrays["velocity_actions"] = np.concatenate([e["velocity_actions"] for e in episodes]).astype(np.float32)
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
    """Save the student as a self-contained SB3 PPO zip with ``hunt_gym.json`` (atomic):
    written, then its statistics and offset moved inside (:func:`train.convert.convert`),
    so ``PPO.load(zip).predict`` gives its action."""
    from train.convert import convert

    write_policy_zip(model, path, meta)
    convert(path, path)


def _norm_stats(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = obs.mean(axis=0, dtype=np.float64)
    var = np.maximum(obs.var(axis=0, dtype=np.float64), MIN_INPUT_VAR)
    return mean, var


def _normalise(obs, mean, var, clip=10.0):
    return np.clip((obs - mean) / np.sqrt(var + 1e-8), -clip, clip).astype(np.float32)


# --------------------------------------------------------------------------- main
class _Distillation:
    """One run's outputs and student: the paths, the dataset's meta, the model, fitting
    and saving (the steps :func:`main` calls in order)."""

    def __init__(self, args: Args):
        from policies.learned import flat_observation_info

        self.args = args
        name = args.run_name
        os.makedirs(args.out, exist_ok=True)
        self.zip_path = os.path.join(args.out, f"{name}.zip")
        self.data_path = args.dataset_out or os.path.join(args.out, f"{name}_data.npz")
        self.history_path = os.path.join(args.out, f"{name}_history.json")
        self.config = to_config(args)
        write_json_atomic(os.path.join(args.out, f"{name}_config.json"), self.config)
        self.probe = make_env(args.env, args.gym_kwargs)
        published = self.probe.unwrapped.published
        self.offset = hover_action(published.action_type, published.vehicle)
        obs_dim, grid, _ = flat_observation_info(self.probe)
        self.dataset_meta = {
            "env_id": args.env,
            "env_kwargs": args.gym_kwargs,
            "action_type": args.action_type,
            "obs_dim": obs_dim,
            "depth_grid": list(grid) if grid else None,
            "expert": args.expert,
        }
        self.model = make_student(obs_dim, args.net_arch, args.vf_arch, args.activation)

    def expert_data(self) -> tuple[list[dict], list[dict], int]:
        """Round 0: the expert's episodes (collected, or read from ``--dataset``), the
        failed ones, and the offset of the next training seed."""
        from eval.seeds import training_seeds

        args = self.args
        if args.dataset:
            arrays, meta = load_dataset(args.dataset)
            if meta.get("env_id") != args.env or meta.get("action_type") != args.action_type:
                raise SystemExit(
                    f"--dataset {args.dataset} holds {meta.get('env_id')} / {meta.get('action_type')} data, "
                    f"not {args.env} / {args.action_type}"
                )
            episodes = _episodes_from_arrays(arrays)
            return episodes, [], args.seed_offset + max(len(episodes), args.episodes)
        seeds = training_seeds(args.episodes, offset=args.seed_offset, caller="train.distill")
        episodes, failed = collect(args, seeds, 0, 1.0, desc=f"expert {args.env}")
        if not episodes:
            raise SystemExit(f"no expert episode completed; the first failure: {failed[0]['error']}")
        return episodes, failed, args.seed_offset + args.episodes

    def fit(self, episodes: list[dict], epochs: int, desc: str) -> tuple[list[float], dict | None]:
        """Train the student on ``episodes``; ``(losses, observation statistics)``."""
        args = self.args
        obs = np.concatenate([e["obs"] for e in episodes])
        # Policy-space labels, clipped to the Box that SB3 clips the policy's output to.
        act = np.clip(np.concatenate([e["actions"] for e in episodes]) - self.offset, -1.0, 1.0)
        if args.normalize:
            mean, var = _norm_stats(obs)
            x = _normalise(obs, mean, var)
            norm = obs_norm_dict(mean, var)
        else:
            x, norm = obs, None
        losses = train_bc(
            self.model.policy,
            x,
            act,
            epochs,
            args.batch_size,
            args.lr,
            args.weight_decay,
            args.seed,
            args.progress,
            desc,
        )
        return losses, norm

    def save(self, norm: dict | None, method: str) -> None:
        """The student zip, with its ``hunt_gym.json``."""
        args = self.args
        net_arch = {"pi": args.net_arch, "vf": args.vf_arch}
        meta = policy_meta(method, args.env, args.gym_kwargs, self.probe, net_arch, args.activation, norm, self.config)
        save_student(self.model, self.zip_path, meta)


def _round_summary(episodes: list[dict], failed: list[dict], rnd: int, beta: float, losses: list[float]) -> dict:
    mine = [e for e in episodes if e["round"] == rnd]
    return {
        "round": rnd,
        "beta": beta,
        "episodes": len(mine),
        "failed": len(failed),
        "samples": int(sum(len(e["obs"]) for e in mine)),
        "success_rate": float(np.mean([e["success"] for e in mine])) if mine else math.nan,
        "terminations": sorted({e["termination"] for e in mine}),
        "final_loss": losses[-1] if losses else math.nan,
        "total_samples": int(sum(len(e["obs"]) for e in episodes)),
    }


def _dagger_rounds(run: _Distillation, episodes: list[dict], next_offset: int, history: dict) -> None:
    """DAgger: each round flies the current student with the expert shadowing, adds the
    episodes to the dataset and retrains (warm-started)."""
    from eval.seeds import training_seeds

    args = run.args
    student = f"{args.method}:{os.path.abspath(run.zip_path)}"
    for rnd in range(1, args.dagger_rounds + 1):
        beta = args.beta0 * args.beta_decay ** (rnd - 1)
        seeds = training_seeds(args.dagger_episodes, offset=next_offset, caller="train.distill")
        next_offset += args.dagger_episodes
        new, failed = collect(args, seeds, rnd, beta, student, desc=f"DAgger round {rnd} (beta {beta:.3f})")
        episodes += new
        save_dataset(run.data_path, episodes, run.dataset_meta)
        losses, norm = run.fit(episodes, args.dagger_epochs, f"DAgger fit {rnd}")
        history["rounds"].append(_round_summary(episodes, failed, rnd, beta, losses))
        run.save(norm, "dagger")


def main(argv=None) -> dict:
    args = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m train.distill")
    if args.backend == "ray":
        require_ray()  # before any output is written
    set_torch_threads(args.torch_threads)
    t_start = time.perf_counter()
    run = _Distillation(args)
    try:
        episodes, failed, next_offset = run.expert_data()
        save_dataset(run.data_path, episodes, run.dataset_meta)
        if args.method == "collect":
            summary = {"dataset": run.data_path, "wall_s": time.perf_counter() - t_start, "failed": failed}
            summary.update(_round_summary(episodes, failed, 0, 1.0, []))
            write_json_atomic(run.history_path, summary)
            print(json.dumps(summary, default=str))
            return summary
        losses, norm = run.fit(episodes, args.epochs, "BC")
        history: dict = {"rounds": [_round_summary(episodes, failed, 0, 1.0, losses)]}
        run.save(norm, "bc" if args.method == "bc" else "dagger")
        if args.method == "dagger":
            _dagger_rounds(run, episodes, next_offset, history)
        history["wall_s"] = time.perf_counter() - t_start
        if args.eval_episodes:
            spec = f"{args.method}:{os.path.abspath(run.zip_path)}"
            records = evaluate(spec, args.env, args.gym_kwargs, args.eval_episodes, options=args)
            history["validation"] = summarise(records)
            history["validation_seeds"] = [r["seed"] for r in records]
    finally:
        run.probe.close()
    write_json_atomic(run.history_path, history)
    summary = {"student": run.zip_path, "dataset": run.data_path, **{k: history[k] for k in history if k != "rounds"}}
    print(json.dumps(summary, default=str))
    for r in history["rounds"]:
        print(json.dumps(r))
    return history


if __name__ == "__main__":
    main()
