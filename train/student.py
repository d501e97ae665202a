"""Train a student of the HUNT expert: behaviour cloning and expert-gated DAgger, one
network for one or several tasks, recurrent (CNN + LSTM) or MLP, for the ``ctbr`` or
``velocity`` action type.  This is the one student trainer; its data comes from
``train.distill --method collect``.

::

    # the expert's data, one dataset per task (both action types' labels in each)
    python -m train.distill --method collect --env HuntForest-v0 --episodes 100 \
        --speed-range 2,8 --noise-std 0.05 --out runs/data --name expert_forest
    # the student, on every task's data, DAgger rounds on every task, selected on validation
    python -m train.student --data runs/data/expert_forest_data.npz,runs/data/expert_traverse_data.npz \
        --arch recurrent --action-type velocity --method dagger --out checkpoints --name dagger_all_velocity
    # the same from a Minari dataset (train.distill --minari hunt/forest-expert-v0; train.minari_data)
    python -m train.student --data minari:hunt/forest-expert-v0 --arch recurrent --action-type velocity --method bc
    # an MLP ctbr student of one task by BC (the memoryless ablation)
    python -m train.student --data runs/data/expert_traverse_data.npz --arch mlp --action-type ctbr \
        --method bc --epochs 60 --batch-size 256 --net-arch 256,256 --tracking-weight 1 --val-episodes 0

Reads top to bottom: arguments, the datasets (``train.distill``'s layout, one task each,
an ``.npz`` or a Minari dataset ``minari:<id>`` of :mod:`train.minari_data`;
the label column is the student's action type: ``actions`` of a ``ctbr`` dataset or its
``velocity_actions``), the student (:mod:`policies.students`: normalisation from the
data and the action type's hover offset inside the network), the fit, DAgger rounds,
selection on ``validation`` seeds, the zip.

The fit regresses the Gaussian mean onto the labels: the squared error summed over the
four action entries, a weighted mean over steps (steps of the expert's track mode
weighted by ``--tracking-weight``).  A recurrent student is trained on whole
episodes by truncated back-propagation through time: ``--batch-episodes`` episodes side
by side, cut into ``--seq-len`` windows, the LSTM state carried (detached) from one
window to the next, as the student carries it in flight.

DAgger (``--method dagger``): each round flies the current student on
``--dagger-episodes`` fresh training seeds per task with the expert shadowing
(:class:`train.labelling.Labelling`): the expert takes over for ``--takeover-steps``
when the student's action strays more than the gate from its own; the gate of round
``i`` is ``gate * gate_growth^(i-1)`` up to ``--gate-max`` (the student is trusted further as
it improves; the cap keeps the expert on a share of the flown steps); with
``--gate-speed-ref`` an episode commanded faster than it has the gate scaled by ref /
speed.  The refit after round ``i`` runs at ``lr * lr_decay^(i-1)``, so that late rounds
refine rather than overwrite;
``--lr-anneal`` lowers the rate along a cosine within each fit;
``--task-balance`` weights every task the same in the loss.
Commanded speeds are drawn as in the expert data (``--speed-range``).  The data is
aggregated and the student refitted (warm start) after every round; each round's
episodes are written beside its student (``<name>_rounds/round<i>_<env>_data.npz``), so
``--resume`` continues an interrupted run (or adds rounds to a finished one) losing
nothing; ``--init-from`` (with ``--init-round``) starts a new run from a finished one's
student instead of the BC fit, its DAgger rounds following on.  With
``--val-episodes`` every round's student is flown on that many validation seeds per
task, and the one with the highest mean success (then fewest crashes) is the output.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from eval.io import write_json_atomic
from eval.rollout import RolloutOptions, make_env, require_ray
from hunt_env.actions import action_type, hover_action
from hunt_env.cli import parse_args, to_config
from hunt_env.validation import check_at_least, check_choice, check_in_range, check_pair, check_positive
from train.common import evaluate, policy_meta, set_torch_threads, summarise, write_policy_zip

__all__ = ["Args", "load_task_data", "velocity_labels_from_ctbr", "make_student", "fit", "window_means", "main"]

ARCHS = ("recurrent", "mlp")
STUDENT_ACTION_TYPES = ("ctbr", "velocity")
#: Floor on the state entries' standard deviation (constant inputs such as the command).
MIN_INPUT_STD = 1e-2
#: DAgger's seeds start at this offset into the train suite (clear of the expert data's).
DAGGER_SEED_OFFSET = 1000
#: A DAgger episode's labelling coin is seeded ``seed * COIN_SEED_STRIDE + episode seed``.
COIN_SEED_STRIDE = 7919


@dataclass
class Args(RolloutOptions):
    data: tuple[str, ...] = ()
    """expert datasets, comma-separated, one per task: .npz files of train.distill --method collect, or Minari
    datasets as minari:<id> (train.minari_data)"""
    arch: str = "recurrent"
    """recurrent (CNN + LSTM) or mlp (the memoryless ablation)"""
    action_type: str = "velocity"
    """the student's action type: ctbr or velocity"""
    method: str = "dagger"
    """bc or dagger"""
    max_episodes: int = 0
    """use only each dataset's first N expert episodes (0: all)"""
    epochs: int = 15
    """epochs on the expert data"""
    dagger_epochs: int = 6
    """epochs after each DAgger round (warm-started)"""
    lr: float = 1e-3
    """Adam learning rate"""
    lr_decay: float = 1.0
    """the refit after DAgger round i runs at lr * lr_decay^(i-1) (1: the same every round)"""
    lr_anneal: bool = False
    """within each fit, the learning rate of epoch e of E follows a cosine from the fit's rate
    down to 5 % of it (evaluated at (e + 0.5) / E), so that the weights kept are a settled
    iterate rather than the last step at full rate"""
    task_balance: bool = False
    """weight each task's steps so that every task counts the same in the loss (the long
    Traverse and Canopy episodes otherwise outweigh the others)"""
    seq_len: int = 64
    """truncated-BPTT window [steps] (recurrent)"""
    batch_episodes: int = 16
    """episodes side by side in a recurrent batch"""
    batch_size: int = 512
    """minibatch size (mlp)"""
    lstm_hidden: int = 128
    """LSTM width (recurrent)"""
    net_arch: tuple[int, ...] = (128, 128)
    """actor MLP after the LSTM / features"""
    tracking_weight: float = 2.0
    """loss weight of the steps the expert spent in its track mode"""
    dagger_rounds: int = 4
    """DAgger rounds"""
    dagger_episodes: int = 8
    """episodes per task and round"""
    gate: float = 0.3
    """round 1's gate: the expert takes over past this action distance (normalised L2)"""
    gate_growth: float = 1.5
    """the gate of round i is gate * gate_growth^(i-1), at most --gate-max"""
    gate_max: float = math.inf
    """the largest gate (the expert keeps a share of the flown steps in later rounds)"""
    gate_speed_ref: float | None = None
    """[m/s]: a DAgger episode commanded faster than this has its round's gate scaled by
    ref / speed (the expert takes over sooner at speed; None: one gate per round)"""
    takeover_steps: int = 25
    """steps the expert flies after a takeover"""
    speed_range: tuple[float, ...] = (2.0, 8.0)
    """(min, max) [m/s] of the speeds drawn for DAgger episodes"""
    default_speed_share: float = 0.5
    """share of DAgger episodes at the task's own speed"""
    val_episodes: int = 10
    """validation episodes per task for selecting among rounds (0: the last round)"""
    val_speeds: tuple[float, ...] = ()
    """commanded speeds [m/s] of the validation episodes, every task flown at each (none:
    the task's own); the selection is on the mean over tasks and speeds"""
    expert: str = "hunt"
    """policies.load spec of the expert"""
    env_kwargs: dict = field(default_factory=dict)
    """further gym.make keywords of the DAgger and validation episodes, a JSON object"""
    seed: int = 0
    """seed of the network, the batches and the DAgger coins"""
    torch_threads: int = 2
    """torch threads of the fit"""
    out: str = "runs/students"
    """output folder"""
    name: str | None = None
    """output name (default <method>_all_<action_type>_<arch>)"""
    resume: bool = False
    """continue an interrupted run in --out: its saved rounds' students and DAgger data, then
    the rounds left (up to --dagger-rounds, which may be raised to add rounds)"""
    init_from: str | None = None
    """start from this train.student zip instead of the BC fit (same --arch, --action-type,
    widths); it is validated as round --init-round and DAgger continues from there"""
    init_round: int = 0
    """the round the --init-from student stands for: its gate and DAgger seeds come next"""

    def __post_init__(self):
        super().__post_init__()
        if not self.data:
            raise ValueError("--data needs at least one dataset (.npz from train.distill --method collect)")
        if "action_type" in self.env_kwargs:
            raise ValueError("give the action type with --action-type, not in --env-kwargs")
        check_choice("--arch", self.arch, ARCHS)
        check_choice("--action-type", self.action_type, STUDENT_ACTION_TYPES)
        check_choice("--method", self.method, ("bc", "dagger"))
        for name in ("max_episodes", "dagger_rounds", "val_episodes"):
            check_at_least(f"--{name.replace('_', '-')}", getattr(self, name), 0)
        for name in ("epochs", "dagger_epochs", "seq_len", "batch_episodes", "batch_size", "lstm_hidden"):
            check_at_least(f"--{name.replace('_', '-')}", getattr(self, name), 1)
        check_at_least("--dagger-episodes", self.dagger_episodes, 1)
        check_at_least("--takeover-steps", self.takeover_steps, 1)
        check_positive("--lr", self.lr)
        check_positive("--gate", self.gate)
        check_at_least("--gate-growth", self.gate_growth, 1.0)
        check_positive("--gate-max", self.gate_max)
        if self.gate_speed_ref is not None:
            check_positive("--gate-speed-ref", self.gate_speed_ref)
        check_in_range("--lr-decay", self.lr_decay, 1e-3, 1.0)
        check_at_least("--tracking-weight", self.tracking_weight, 0.0)
        check_pair("--speed-range", self.speed_range, 0.1, 20.0)
        for speed in self.val_speeds:
            check_in_range("--val-speeds", speed, 0.1, 20.0)
        if "speed" in self.env_kwargs and self.val_speeds:
            raise ValueError("give the validation speeds with --val-speeds or a speed in --env-kwargs, not both")
        check_in_range("--default-speed-share", self.default_speed_share, 0.0, 1.0)
        check_at_least("--init-round", self.init_round, 0)
        if self.init_round and not self.init_from:
            raise ValueError("--init-round needs --init-from (the student that stands for that round)")
        if self.init_from and self.resume:
            raise ValueError("--init-from starts a run and --resume continues one: give one of them")
        if self.init_from and not os.path.isfile(self.init_from):
            raise ValueError(f"--init-from {self.init_from!r}: no such file")

    @property
    def run_name(self) -> str:
        return self.name or f"{self.method}_all_{self.action_type}_{self.arch}"


# --------------------------------------------------------------------------- data
def load_task_data(paths, student_action_type: str, max_episodes: int = 0) -> tuple[list[dict], list[dict]]:
    """Every dataset's episodes with the labels of ``student_action_type``.

    :param paths: ``.npz`` files of ``train.distill``, or Minari datasets as
        ``minari:<id>`` (:func:`train.minari_data.load_data`: the same arrays).
    :return: ``(episodes, metas)``: episodes as ``{"env_id", "obs", "labels",
        "tracking", "seed", "round", "success"}``; one meta per dataset.
    :raises SystemExit: a dataset without labels of that action type, or mismatched
        observation layouts.
    """
    from train.distill import _episodes_from_arrays
    from train.minari_data import load_data

    episodes, metas = [], []
    for path in paths:
        arrays, meta = load_data(path)
        if meta["action_type"] == student_action_type:
            column = "actions"
        elif student_action_type == "velocity" and meta["action_type"] == "ctbr":
            column = "from_ctbr"
        elif student_action_type == "velocity" and "velocity_actions" in arrays:
            column = "velocity_actions"
        else:
            raise SystemExit(
                f"{path}: {meta['action_type']} data without {student_action_type} labels; collect it with "
                f"--action-type {student_action_type} or with the HUNT expert (velocity labels from its plan)"
            )
        if metas and meta["obs_dim"] != metas[0]["obs_dim"]:
            raise SystemExit(f"{path}: {meta['obs_dim']}-long observations, {paths[0]} has {metas[0]['obs_dim']}")
        mine = _episodes_from_arrays(arrays)
        expert = [e for e in mine if e["round"] == 0]
        if max_episodes:
            keep = {id(e) for e in expert[:max_episodes]}
            mine = [e for e in mine if e["round"] > 0 or id(e) in keep]
        for e in mine:
            if column == "from_ctbr":
                labels = velocity_labels_from_ctbr(e["obs"], e["actions"])
            else:
                labels = e["velocity_actions"] if column == "velocity_actions" else e["actions"]
            tracking = e["tracking"] if e.get("tracking") is not None else np.zeros(len(labels), np.uint8)
            episodes.append(
                {
                    "env_id": meta["env_id"],
                    "obs": e["obs"],
                    "labels": np.clip(labels, -1.0, 1.0),
                    "tracking": tracking,
                    "seed": e["seed"],
                    "round": e["round"],
                    "success": e["success"],
                }
            )
        metas.append(meta)
    return episodes, metas


def velocity_labels_from_ctbr(flat_obs: np.ndarray, ctbr_labels: np.ndarray, vehicle=None) -> np.ndarray:
    """The ``velocity`` labels (N, 4) float32 of ``ctbr`` labels on flat observations:
    the command the published velocity loop turns into each ``ctbr`` label at its
    observation's attitude and velocity (:func:`hunt_env.velocity_control.velocity_command_for`),
    which is the HUNT expert's ``velocity`` label (``velocity_label="inverse"``), so one
    ``ctbr`` dataset labels both students.  Datasets of the older ``lead`` label keep it
    in ``velocity_actions``; the ``ctbr`` labels supersede it.

    :param vehicle: the published vehicle (``None``: the default every task flies)."""
    from hunt_env.vehicle import VehicleParams
    from hunt_env.velocity_control import VELOCITY_CONTROL, velocity_commands_for
    from hunt_env.wrappers import flat_field

    veh = vehicle or VehicleParams()
    # The ctbr and velocity scalings of hunt_env.actions, on all rows at once.
    a = np.clip(np.asarray(ctbr_labels, dtype=float), -1.0, 1.0)
    collective = 0.5 * (a[:, 0] + 1.0) * 4 * veh.max_motor_thrust
    omega = a[:, 1:4] * np.asarray(veh.max_body_rate, dtype=float)
    v_H, yaw_rate = velocity_commands_for(
        veh, collective, omega, flat_field(flat_obs, "attitude"), flat_field(flat_obs, "velocity")
    )
    scale = np.array([*VELOCITY_CONTROL.max_velocity, VELOCITY_CONTROL.max_yaw_rate])
    return np.clip(np.column_stack([v_H, yaw_rate]) / scale, -1.0, 1.0).astype(np.float32)


def _dagger_episodes(run_episodes: list[dict], env_id: str) -> list[dict]:
    """DAgger episodes from :func:`train.distill.fly_labelled` in :func:`load_task_data`'s layout."""
    return [
        {
            "env_id": env_id,
            "obs": e["obs"],
            "labels": np.clip(e["actions"], -1.0, 1.0),
            "tracking": e["tracking"] if e.get("tracking") is not None else np.zeros(len(e["obs"]), np.uint8),
            "expert_acted": e["expert_acted"],
            "seed": e["seed"],
            "round": e["round"],
            "success": e["success"],
        }
        for e in run_episodes
    ]


# --------------------------------------------------------------------------- the student
def student_kwargs(args: Args, offset) -> dict:
    """The JSON ``policy_kwargs`` of the student (``hunt_gym.json``'s ``student``)."""
    kwargs = {
        "net_arch": {"pi": list(args.net_arch), "vf": [64]},
        "activation": "relu",
        "action_offset": [float(x) for x in offset],
        "features_extractor_kwargs": {"encoder": "cnn" if args.arch == "recurrent" else "flat"},
    }
    if args.arch == "recurrent":
        kwargs["lstm_hidden_size"] = int(args.lstm_hidden)
    return kwargs


def make_student(args: Args, obs_dim: int, offset, far: float):
    """An SB3 container (``RecurrentPPO`` or ``PPO``, no simulator behind it) holding a
    fresh student, and its JSON ``policy_kwargs``."""
    import torch as th
    from sb3_contrib import RecurrentPPO
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from policies.students import HuntMlpPolicy, HuntRecurrentPolicy
    from train.common import _SpacesEnv

    th.manual_seed(args.seed)
    kwargs = student_kwargs(args, offset)
    kwargs["features_extractor_kwargs"]["far"] = float(far)
    sb3_kwargs = dict(kwargs)
    sb3_kwargs["activation_fn"] = th.nn.ReLU
    sb3_kwargs.pop("activation")
    venv = DummyVecEnv([lambda: _SpacesEnv(obs_dim)])
    if args.arch == "recurrent":
        model = RecurrentPPO(HuntRecurrentPolicy, venv, policy_kwargs=sb3_kwargs, device="cpu", seed=args.seed)
    else:
        model = PPO(HuntMlpPolicy, venv, policy_kwargs=sb3_kwargs, device="cpu", seed=args.seed)
    return model, kwargs


def set_normalization(policy, episodes: list[dict]) -> None:
    """The state entries' mean and standard deviation over ``episodes``, into the network."""
    obs = np.concatenate([e["obs"] for e in episodes])
    std = np.maximum(obs.std(axis=0, dtype=np.float64), MIN_INPUT_STD)
    policy.features_extractor.set_normalization(obs.mean(axis=0, dtype=np.float64), std)


def _actor_parameters(policy) -> list:
    params = list(policy.features_extractor.parameters()) + list(policy.mlp_extractor.policy_net.parameters())
    params += list(policy.action_net.parameters())
    lstm = getattr(policy, "lstm_actor", None)
    return params + (list(lstm.parameters()) if lstm is not None else [])


def round_gate(args: Args, rnd: int) -> float:
    """DAgger round ``rnd``'s gate (``rnd`` >= 1): ``gate * gate_growth^(rnd-1)``, at most
    ``gate_max``."""
    return min(args.gate * args.gate_growth ** (rnd - 1), args.gate_max)


def round_lr(args: Args, rnd: int) -> float:
    """The learning rate of the fit after round ``rnd`` (0: the BC fit, at ``lr``)."""
    return args.lr * args.lr_decay ** max(rnd - 1, 0)


#: ``--lr-anneal``'s last rate, as a share of the fit's first.
LR_ANNEAL_FLOOR = 0.05


def epoch_lr(lr: float, epoch: int, epochs: int, anneal: bool) -> float:
    """The learning rate of ``epoch`` (0-based) of a fit of ``epochs`` starting at ``lr``:
    ``lr`` throughout, or with ``anneal`` a cosine from ``lr`` to ``LR_ANNEAL_FLOOR * lr``
    at the epoch's middle."""
    if not anneal:
        return lr
    u = (epoch + 0.5) / epochs
    return lr * (LR_ANNEAL_FLOOR + (1.0 - LR_ANNEAL_FLOOR) * 0.5 * (1.0 + math.cos(math.pi * u)))


def task_weights(episodes: list[dict]) -> dict[str, float]:
    """Per task, the loss weight of its steps that gives every task the same total weight
    (mean 1 over all steps): ``steps / (tasks * task's steps)``."""
    steps: dict[str, int] = {}
    for e in episodes:
        steps[e["env_id"]] = steps.get(e["env_id"], 0) + len(e["obs"])
    total = sum(steps.values())
    return {env_id: total / (len(steps) * n) for env_id, n in steps.items()}


def fit(policy, episodes: list[dict], args: Args, epochs: int, desc: str, lr: float | None = None) -> list[float]:
    """Regress the actor's mean onto the labels; the mean weighted loss of each epoch.

    A step's weight is ``tracking_weight`` in the expert's track mode (1 otherwise), times
    its task's :func:`task_weights` with ``task_balance``.  ``lr``: default ``args.lr``.
    """
    import torch as th
    from tqdm.auto import tqdm

    rng = np.random.default_rng(args.seed + len(episodes))
    lr = args.lr if lr is None else lr
    opt = th.optim.Adam(_actor_parameters(policy), lr=lr)
    per_task = task_weights(episodes) if args.task_balance else {}
    data = [
        (
            th.as_tensor(e["obs"]),
            th.as_tensor(e["labels"], dtype=th.float32),
            th.as_tensor(
                per_task.get(e["env_id"], 1.0) * (1.0 + (args.tracking_weight - 1.0) * e["tracking"].astype(np.float32))
            ),
        )
        for e in episodes
    ]
    step = _recurrent_epoch if hasattr(policy, "lstm_actor") else _mlp_epoch
    policy.train()
    history = []
    bar = tqdm(range(epochs), desc=desc, unit="epoch", disable=not args.progress)
    t0 = time.perf_counter()
    for epoch in bar:
        for group in opt.param_groups:
            group["lr"] = epoch_lr(lr, epoch, epochs, args.lr_anneal)
        history.append(step(policy, opt, data, args, rng))
        bar.set_postfix(loss=f"{history[-1]:.4f}")
        if not args.progress:  # a log line per epoch where no bar is drawn
            elapsed = round(time.perf_counter() - t0, 1)
            line = {"fit": desc, "epoch": epoch + 1, "of": epochs, "lr": opt.param_groups[0]["lr"]}
            print(json.dumps({**line, "loss": round(history[-1], 6), "elapsed_s": elapsed}), flush=True)
    policy.eval()
    return history


def _weighted_mse(pred, y, w):
    return (w * ((pred - y) ** 2).sum(dim=-1)).sum(), w.sum()


def _mlp_epoch(policy, opt, data, args: Args, rng) -> float:
    import torch as th

    X = th.cat([d[0] for d in data])
    Y = th.cat([d[1] for d in data])
    W = th.cat([d[2] for d in data])
    order = th.as_tensor(rng.permutation(len(X)))
    total, weight = 0.0, 0.0
    for start in range(0, len(X), args.batch_size):
        idx = order[start : start + args.batch_size]
        latent = policy.mlp_extractor.forward_actor(policy.features_extractor(X[idx]))
        loss_sum, w_sum = _weighted_mse(policy.action_net(latent), Y[idx], W[idx])
        opt.zero_grad()
        (loss_sum / w_sum.clamp(min=1e-6)).backward()
        opt.step()
        total, weight = total + loss_sum.item(), weight + w_sum.item()
    return total / max(weight, 1e-9)


def _recurrent_epoch(policy, opt, data, args: Args, rng) -> float:
    """One epoch of truncated BPTT over whole episodes (module docstring)."""
    from torch.nn.utils.rnn import pad_sequence

    order = rng.permutation(len(data))
    # Episodes of similar length side by side (less padding), the groups in random order.
    pool = 8 * args.batch_episodes
    batches = []
    for start in range(0, len(order), pool):
        chunk = sorted(order[start : start + pool], key=lambda i: len(data[i][0]))
        batches += [chunk[i : i + args.batch_episodes] for i in range(0, len(chunk), args.batch_episodes)]
    rng.shuffle(batches)
    total, weight = 0.0, 0.0
    for batch in batches:
        X = pad_sequence([data[i][0] for i in batch], batch_first=True)  # (B, T, D)
        Y = pad_sequence([data[i][1] for i in batch], batch_first=True)
        W = pad_sequence([data[i][2] for i in batch], batch_first=True)  # padding weighs 0
        B, T, _ = X.shape
        state = None
        for t0 in range(0, T, args.seq_len):
            x = X[:, t0 : t0 + args.seq_len]
            L = x.shape[1]
            pred, state = window_means(policy, x, state)
            loss_sum, w_sum = _weighted_mse(pred, Y[:, t0 : t0 + L].reshape(B * L, -1), W[:, t0 : t0 + L].reshape(-1))
            if w_sum.item() > 0:
                opt.zero_grad()
                (loss_sum / w_sum).backward()
                opt.step()
            total, weight = total + loss_sum.item(), weight + w_sum.item()
            state = (state[0].detach(), state[1].detach())
    return total / max(weight, 1e-9)


def window_means(policy, x, state=None):
    """The recurrent actor's mean actions over a window ``x`` (B, L, D) of B episodes side
    by side, from the LSTM ``state`` (``None``: zeros): ``(means (B * L, 4) in episode-major
    order, state after the window)``.  Step by step in flight this is
    :meth:`policies.students.StudentPolicy.step` (before its clip)."""
    import torch as th

    lstm = policy.lstm_actor
    B, L, D = x.shape
    if state is None:
        shape = (lstm.num_layers, B, lstm.hidden_size)
        state = (th.zeros(shape), th.zeros(shape))
    features = policy.features_extractor(x.reshape(B * L, D)).reshape(B, L, -1).transpose(0, 1)
    out, state = lstm(features, state)
    latent = policy.mlp_extractor.forward_actor(out.transpose(0, 1).reshape(B * L, -1))
    return policy.action_net(latent), state


# --------------------------------------------------------------------------- the run
class _StudentRun:
    """One run's student, outputs, saving and validation (the steps :func:`main` calls)."""

    def __init__(self, args: Args, metas: list[dict]):
        from policies.learned import flat_observation_info

        self.args = args
        self.env_ids = list(dict.fromkeys(m["env_id"] for m in metas))  # a task may come in several files
        os.makedirs(args.out, exist_ok=True)
        name = args.run_name
        self.zip_path = os.path.join(args.out, f"{name}.zip")
        self.history_path = os.path.join(args.out, f"{name}_history.json")
        self.candidates = os.path.join(args.out, f"{name}_rounds")
        os.makedirs(self.candidates, exist_ok=True)
        self.config = to_config(args)
        write_json_atomic(os.path.join(args.out, f"{name}_config.json"), self.config)
        self.probe = make_env(self.env_ids[0], {"action_type": args.action_type})
        published = self.probe.unwrapped.published
        obs_dim, _, _ = flat_observation_info(self.probe)
        if obs_dim != metas[0]["obs_dim"]:
            raise SystemExit(f"the datasets hold {metas[0]['obs_dim']}-long observations, the env gives {obs_dim}")
        self.obs_dim = obs_dim
        self.offset = hover_action(args.action_type, published.vehicle)
        self.model, self.kwargs = make_student(args, obs_dim, self.offset, published.camera.far)
        self.policy = self.model.policy

    def save(self, path: str, method: str) -> None:
        args = self.args
        meta = policy_meta(
            method,
            self.env_ids[0] if len(self.env_ids) == 1 else "multi-task",
            {"action_type": args.action_type},
            self.probe,
            self.kwargs["net_arch"],
            "relu",
            None,
            self.config,
        )
        meta["env_ids"] = list(self.env_ids)
        meta["student"] = {
            "policy_class": type(self.policy).__name__,
            "policy_kwargs": self.kwargs,
            "recurrent": args.arch == "recurrent",
        }
        write_policy_zip(self.model, path, meta)

    def load_weights(self, path: str) -> None:
        """The weights of a saved round (``--resume``)."""
        from stable_baselines3.common.save_util import load_from_zip_file

        _, params, _ = load_from_zip_file(path, load_data=False, device="cpu")
        self.policy.load_state_dict(params["policy"])

    def init_from(self, path: str) -> None:
        """The weights of another run's student (``--init-from``), after checking that it
        is the same network for the same action type.

        :raises SystemExit: naming what differs.
        """
        from policies.learned import read_meta

        meta = read_meta(path)
        student = (meta or {}).get("student")
        if student is None:
            raise SystemExit(f"--init-from {path}: not a train.student zip (no 'student' entry in its hunt_gym.json)")
        wanted = {"policy_class": type(self.policy).__name__, "action_type": self.args.action_type,
                  "policy_kwargs": json.loads(json.dumps(self.kwargs))}  # fmt: skip
        found = {"policy_class": student["policy_class"], "action_type": meta.get("action_type"),
                 "policy_kwargs": student["policy_kwargs"]}  # fmt: skip
        for key, value in wanted.items():
            if found[key] != value:
                raise SystemExit(f"--init-from {path}: its {key} is {found[key]!r}, this run builds {value!r}")
        if meta.get("obs_dim") != self.obs_dim:
            found_dim = meta.get("obs_dim")
            raise SystemExit(f"--init-from {path}: {found_dim}-long observations, the datasets' are {self.obs_dim}")
        self.load_weights(path)

    def validate(self, path: str, method: str) -> dict:
        """Per task summary on ``--val-episodes`` validation seeds, and their mean success
        (with ``--val-speeds``, per task and speed, keyed ``"<env id>@<speed>"``)."""
        args = self.args
        per_task = {}
        for env_id in self.env_ids:
            for speed in args.val_speeds or (None,):
                kwargs = {**args.env_kwargs, "action_type": args.action_type}
                if speed is not None:
                    kwargs["speed"] = float(speed)
                records = evaluate(f"{method}:{os.path.abspath(path)}", env_id, kwargs, args.val_episodes, options=args)
                per_task[env_id if speed is None else f"{env_id}@{speed:g}"] = summarise(records)
        success = float(np.mean([s["success_rate"] for s in per_task.values()]))
        crashes = int(sum(s["crashes"] for s in per_task.values()))
        return {"mean_success": success, "crashes": crashes, "tasks": per_task}


def speed_gate(gate: float, speed: float | None, ref: float | None) -> float:
    """The gate of a DAgger episode commanded at ``speed`` [m/s] (``None``: the task's
    own): ``gate * ref / speed`` above ``ref`` (``--gate-speed-ref``), else ``gate``."""
    if ref is None or speed is None or speed <= ref:
        return gate
    return gate * ref / speed


def _dagger_round(run: _StudentRun, episodes: list[dict], rnd: int, student_path: str) -> tuple[list, list]:
    """Fly round ``rnd`` on every task (expert-gated) and return its episodes and failures."""
    from eval.seeds import training_seeds
    from train import distill
    from train.labelling import Labelling

    args = run.args
    student = f"dagger:{os.path.abspath(student_path)}"
    gym_kwargs = {**args.env_kwargs, "action_type": args.action_type}
    new, failed = [], []
    for env_id in run.env_ids:
        offset = DAGGER_SEED_OFFSET + (rnd - 1) * args.dagger_episodes
        flights = []
        for s in training_seeds(args.dagger_episodes, offset=offset, caller="train.student"):
            kwargs = distill.episode_kwargs(gym_kwargs, s, args.speed_range, args.default_speed_share)
            gate = speed_gate(round_gate(args, rnd), kwargs.get("speed"), args.gate_speed_ref)
            coin = args.seed * COIN_SEED_STRIDE + s
            flights.append((s, kwargs, Labelling(args.expert, student, 0.0, coin, gate, args.takeover_steps)))
        got, bad = distill.fly_labelled(args, env_id, flights, rnd, desc=f"DAgger round {rnd} {env_id}")
        if got:  # the round's data on disk, so that --resume loses nothing
            meta = {"env_id": env_id, "env_kwargs": {}, "action_type": args.action_type, "obs_dim": run.obs_dim,
                    "depth_grid": None, "expert": args.expert}  # fmt: skip
            distill.save_dataset(_round_data_path(run, rnd, env_id), got, meta)
        new += _dagger_episodes(got, env_id)
        failed += bad
    return new, failed


def _round_data_path(run: _StudentRun, rnd: int, env_id: str) -> str:
    return os.path.join(run.candidates, f"round{rnd}_{env_id}_data.npz")


def _resume_state(run: _StudentRun) -> tuple[int, list[dict], dict] | None:
    """``(last finished round, its DAgger episodes, the history so far)`` of an
    interrupted run in ``--out`` (``None``: nothing to resume)."""
    import glob

    progress = os.path.join(run.candidates, "progress.json")
    if not os.path.exists(progress):
        return None
    with open(progress) as fh:
        history = json.load(fh)
    last = int(history["rounds"][-1]["round"])
    files = sorted(glob.glob(os.path.join(run.candidates, "round*_*_data.npz")))
    files = [f for f in files if int(os.path.basename(f)[5:].split("_", 1)[0]) <= last]
    episodes, _ = load_task_data(files, run.args.action_type) if files else ([], [])
    return last, episodes, history


def _round_summary(episodes, new, failed, rnd, losses, validation, gate) -> dict:
    return {
        "round": rnd,
        "gate": gate,
        "episodes": len(new),
        "failed": len(failed),
        "samples": int(sum(len(e["obs"]) for e in new)),
        "expert_share": float(np.mean(np.concatenate([e.get("expert_acted", np.ones(1)) for e in new])))
        if new and "expert_acted" in new[0]
        else None,
        "success_rate": float(np.mean([e["success"] for e in new])) if new else math.nan,
        "final_loss": losses[-1] if losses else math.nan,
        "total_samples": int(sum(len(e["obs"]) for e in episodes)),
        "validation": validation,
    }


def main(argv=None) -> dict:
    args = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m train.student")
    if args.backend == "ray":
        require_ray()
    set_torch_threads(args.torch_threads)
    action_type(args.action_type)
    t_start = time.perf_counter()
    episodes, metas = load_task_data(args.data, args.action_type, args.max_episodes)
    run = _StudentRun(args, metas)
    method = "bc" if args.method == "bc" else "dagger"
    history: dict = {"rounds": [], "expert_episodes": {m["env_id"]: 0 for m in metas}}
    for e in episodes:
        history["expert_episodes"][e["env_id"]] += int(e["round"] == 0)
    best, path, first, losses = None, "", 0, []
    try:
        set_normalization(run.policy, episodes)
        resumed = _resume_state(run) if args.resume else None
        if resumed is not None:
            last, dagger_episodes, history = resumed
            episodes += dagger_episodes
            path = os.path.join(run.candidates, f"round{last}.zip")
            run.load_weights(path)
            first = last + 1
            for r in history["rounds"]:
                v = r.get("validation")
                key = (v["mean_success"], -v["crashes"]) if v else (r["round"], 0)
                if best is None or key >= best[0]:
                    best = (key, r["round"], os.path.join(run.candidates, f"round{r['round']}.zip"))
            print(json.dumps({"resumed_after_round": last, "dagger_episodes": len(dagger_episodes)}))
        elif args.init_from:
            run.init_from(args.init_from)
            first = args.init_round
            history["init_from"] = {"path": args.init_from, "round": args.init_round}
        else:
            losses = fit(run.policy, episodes, args, args.epochs, "BC")
        for rnd in range(first, (args.dagger_rounds if method == "dagger" else 0) + 1):
            new, failed, gate = [], [], None
            if rnd > 0 and not (args.init_from and rnd == args.init_round):
                gate = round_gate(args, rnd)
                new, failed = _dagger_round(run, episodes, rnd, path)
                episodes += new
                losses = fit(run.policy, episodes, args, args.dagger_epochs, f"DAgger fit {rnd}", round_lr(args, rnd))
            path = os.path.join(run.candidates, f"round{rnd}.zip")
            run.save(path, method)
            validation = run.validate(path, method) if args.val_episodes else None
            history["rounds"].append(_round_summary(episodes, new, failed, rnd, losses, validation, gate))
            write_json_atomic(os.path.join(run.candidates, "progress.json"), history)
            print(json.dumps({k: v for k, v in history["rounds"][-1].items() if k != "validation"}, default=str))
            if validation is not None:
                per_task = {e: v["success_rate"] for e, v in validation["tasks"].items()}
                line = {
                    "round": rnd,
                    "validation_success": validation["mean_success"],
                    "crashes": validation["crashes"],
                }
                print(json.dumps({**line, "per_task": per_task}))
            key = (validation["mean_success"], -validation["crashes"]) if validation else (rnd, 0)
            if best is None or key >= best[0]:
                best = (key, rnd, path)
    finally:
        run.probe.close()
    with open(best[2], "rb") as fh:
        from eval.io import write_bytes_atomic

        write_bytes_atomic(run.zip_path, fh.read())
    history["selected_round"] = best[1]
    history["wall_s"] = time.perf_counter() - t_start
    write_json_atomic(run.history_path, history)
    print(json.dumps({"student": run.zip_path, "selected_round": best[1], "wall_s": history["wall_s"]}))
    return history


if __name__ == "__main__":
    main()
