"""PPO (stable-baselines3) on the flattened observation of a ``Hunt*-v0`` environment.

::

    python -m train.ppo --env HuntForest-v0 --action-type ctbr --total-timesteps 100000 \
        --out runs/ppo_forest_ctbr
    python -m train.ppo ... --resume runs/ppo_forest_ctbr/checkpoints/ppo_50000_steps.zip
    python -m train.ppo ... --init-from checkpoints/dagger_all_ctbr/model.zip   # fine-tune a student
    python -m train.ppo --env HuntForest-v0 --action-type velocity \
        --init-from checkpoints/dagger_all_velocity/model.zip --critic-warmup-steps 20000  # RecurrentPPO
    python -m train.ppo ... --curriculum --curriculum-window 50              # denser and faster as it learns
    python -m train.ppo ... --safety-filter --filter-penalty 1.0             # safe RL: through the CBF filter
    python -m train.ppo --env HuntForest-v0 --action-type thrusts --reward adversary --safety-filter \
        --filter-penalty 0 --env-kwargs '{"realism": "field", "time_limit": 10}'   # a learned adversary
    python -m train.ppo --env HuntTraverse-v0 --action-type velocity --action-centre cruise  # zero action: ahead
    python -m train.ppo --env HuntTraverse-v0 --action-type velocity --action-centre cruise \
        --env-kwargs '{"ctrl_freq": 10, "depth_rate": 10}' --gamma 0.99  # decide at 10 Hz

Reads top to bottom: arguments, the vectorised environment (``SubprocVecEnv``,
hover-centred actions, :class:`hunt_env.FlattenHuntObservation`, training seeds only,
``Monitor``, ``VecNormalize``), the model (fresh, a resumed checkpoint, or a distilled
student), callbacks (atomic checkpoints, the learning curve, the curriculum), ``learn``,
and the outputs.

Outputs in ``--out``: ``config.json`` (this run's arguments), ``model.zip`` (the final
policy, loadable as ``ppo:<out>/model.zip``, with ``hunt_gym.json`` inside),
``model_vecnormalize.pkl`` (SB3's VecNormalize, for resuming), ``checkpoints/`` (every
``--checkpoint-freq`` steps, each zip with its ``_vecnormalize.pkl``, written to a
temporary file and renamed, so an interrupted run never leaves a half-written one),
``episodes.csv`` (every training episode: steps, return, success, termination),
``learning_curve.csv`` and ``learning_curve.png`` (success rate and mean return of the
training episodes in bins of steps), and ``tb/`` (TensorBoard logs, when tensorboard is
installed: ``pip install -e ".[tensorboard]"``).

``--curriculum`` adds :class:`train.curriculum.CurriculumCallback` with its default
levels (:data:`train.curriculum.DEFAULT_LEVELS`: forest density 0.02 -> 0.13 trees/m^2
and commanded speed 1 -> 4 m/s; speed only on tasks without a forest) or those of
``--curriculum-levels`` (``density:speed`` pairs, e.g. ``0.02:2,0.08:2,0.132:2``: density
alone at the task's speed): one level up when
at least ``--curriculum-promote`` (70 %) of the last ``--curriculum-window`` training episodes succeeded, one down
below ``--curriculum-demote`` (30 %; 0: never down, so that the learner is not sent back
to a level it may have forgotten).  The environments fly the start level from their first episode.  Every change
is a row of ``curriculum.csv``; where it ended is ``result.json``'s ``curriculum`` (level,
density, speed, changes) and every checkpoint's ``hunt_gym.json`` (``train.curriculum``),
so ``--resume --curriculum`` continues at the checkpoint's level.

``--init-from`` a self-contained student (:mod:`policies.students`, ``student`` in its
``hunt_gym.json``) trains its own network, class and keywords: sb3-contrib's
``RecurrentPPO`` for a recurrent one, PPO otherwise; the VecNormalize then normalises
rewards only (the inputs are normalised inside the network), the environments take its
actions as they are (the hover offset is in its action head, so no
:class:`train.common.HoverOffsetAction`), and the saved zips keep the
``student`` entry, so ``policies.load`` and ``RecurrentPPO.load(zip).predict`` fly them
alike.  Its critic is untrained: ``--critic-warmup-steps`` freezes the actor for that
many steps while the value function learns.

``--safety-filter`` (safe RL) trains through the CBF safety filter
(:class:`policies.safety_filter.SafetyFilterWrapper`): the learner's action is what the
filter admits, and the reward loses ``--filter-penalty`` per unit of correction
(:class:`train.common.FilterPenalty`).  ``episodes.csv`` then also counts, per episode,
the steps the filter changed and found infeasible and the penalty paid;
``result.json``'s ``training`` sums the training episodes' crashes either way, and
``--eval-episodes`` evaluates the final policy with and without the filter.  The saved
policy is the learner alone: fly it with the filter on (``eval.run --safety-filter``) as it was
trained.

``--clearance-penalty`` and ``--view-penalty`` add training-only shaping on ground
truth the learner never observes (:class:`train.common.ShapingPenalty`): per metre
flown, a cost for flying within ``--clearance-margin`` metres of an obstacle (linear
down to contact) and for flying in a horizontal direction outside the depth camera's
view; an episode loses at most ``--shaping-cap``, which must leave crash < timeout <
success in return.  The environment's reward and the leaderboard stay as they are, and
``episodes.csv`` gains the episode's ``shaping_penalty``.
``--target-kl`` stops an update's epochs early when the policy has moved that far
(SB3's ``target_kl``).  ``--lr-final`` anneals the learning rate linearly over this
command's steps, from ``--learning-rate`` at its first (a resumed checkpoint's step) to
``--lr-final`` at ``--total-timesteps`` (:func:`learning_rate`).

Rollouts are flown inside the environments' workers by default, each with a copy of the
policy (:class:`train.rollouts.WorkerPPO`, ``--rollouts workers``), instead of SB3's lock
step (``--rollouts lockstep``), in which the learner steps every environment at every
step and the cores wait on the slowest; the saved zips are ordinary PPO zips either way.
Within a rollout the observation statistics are those of its start, and a curriculum
level reaches the environments at the next rollout (``train.rollouts`` lists the
differences).  A recurrent student trains in lock step (``--rollouts auto``, the default,
picks it); ``config.json`` records the collection flown.

``--env-kwargs`` reach every training environment's ``gym.make`` and are recorded in the
saved zips' ``hunt_gym.json`` (``env_kwargs``); a board flies every policy on the
registered task whatever its training keywords (:func:`eval.entries.discover_policies`),
so a policy trained at ``ctrl_freq=10`` is scored at the default 50 Hz unless the board
is given the keywords too (``eval.leaderboard --env-kwargs``).

``--resume`` continues the step count of a checkpoint (``reset_num_timesteps=False``)
up to ``--total-timesteps``, with this command's PPO keywords (learning rate, rollout
and batch sizes, epochs, discount, GAE lambda, clip range, entropy coefficient, target
KL); the reward's shaping is this command's too.  A
checkpoint for another observation or action space, or an unreadable file, fails with a
message saying which.
"""

from __future__ import annotations

import csv
import importlib.util
import io
import json
import os
import time
from dataclasses import dataclass, replace

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from eval.io import write_bytes_atomic, write_json_atomic, write_text_atomic
from eval.rollout import RolloutOptions, make_env
from hunt_env.cli import parse_args, to_config
from hunt_env.validation import check_at_least, check_choice
from policies.learned import CheckpointError, check_compatible, read_meta
from train.common import (
    ACTION_CENTRES,
    FILTER_INFO_KEYS,
    REWARDS,
    Shaping,
    TrainOptions,
    env_factory,
    episode_info_keys,
    evaluate,
    obs_norm_dict,
    policy_meta,
    set_torch_threads,
    summarise,
    write_policy_zip,
    write_vecnormalize,
)
from train.rollouts import ROLLOUT_MODES

__all__ = ["Args", "main", "build_model", "binned_episodes", "collection", "learning_curve"]


@dataclass
class Args(TrainOptions):
    total_timesteps: int = 100_000
    """environment steps in all (a resumed run continues up to this)"""
    n_envs: int = 2
    """parallel environments (SubprocVecEnv; 1 = DummyVecEnv)"""
    n_steps: int = 1024
    """rollout steps per environment and update"""
    n_epochs: int = 10
    """epochs per update"""
    learning_rate: float = 3e-4
    """Adam learning rate"""
    lr_final: float | None = None
    """anneal the learning rate linearly from --learning-rate at this command's first step
    (a resumed run's checkpoint step) to this at --total-timesteps (none: constant)"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    clip_range: float = 0.2
    """PPO clip range"""
    ent_coef: float = 0.0
    """entropy bonus"""
    log_std_init: float = -1.0
    """initial log standard deviation of the Gaussian (std 0.37)"""
    norm_reward: bool = True
    """VecNormalize also normalises rewards"""
    checkpoint_freq: int = 25_000
    """steps between checkpoints (0: none)"""
    curve_bin: int = 5_000
    """steps per learning-curve bin"""
    resume: str | None = None
    """continue from this checkpoint zip"""
    init_from: str | None = None
    """start from a distilled student's zip (train.student, or an older train.distill one); its network
    replaces --net-arch, --vf-arch and --activation (a recurrent student trains with
    sb3-contrib's RecurrentPPO)"""
    critic_warmup_steps: int = 0
    """steps at the start during which only the value function learns (the actor, its
    features and log-std frozen): a distilled student's critic starts untrained"""
    out: str = "runs/ppo"
    """output folder"""
    tensorboard: bool = True
    """TensorBoard logs in <out>/tb when tensorboard is installed"""
    progress_bar: bool = True
    """SB3's progress bar (needs tqdm and rich)"""
    verbose: int = 0
    """SB3 verbosity"""
    curriculum: bool = False
    """raise forest density and commanded speed with the training success rate (train.curriculum)"""
    curriculum_window: int = 50
    """finished training episodes per curriculum decision"""
    curriculum_promote: float = 0.7
    """move one level up when the window's success is at least this"""
    curriculum_demote: float = 0.3
    """move one level down when the window's success falls below this (0: never down;
    below --curriculum-promote)"""
    curriculum_levels: tuple[str, ...] = ()
    """the curriculum's levels from easy to hard as density:speed pairs [trees/m^2 : m/s],
    e.g. 0.02:2,0.08:2,0.132:2 (none: train.curriculum.DEFAULT_LEVELS)"""
    safety_filter: bool = False
    """safe RL: train with the CBF safety filter on the actions (policies.safety_filter) and
    a reward penalty on its corrections (train.common.FilterPenalty)"""
    filter_penalty: float = 1.0
    """with --safety-filter: reward lost per step per unit of |executed - proposed|_2"""
    clearance_penalty: float = 0.0
    """training-only shaping (train.common.ShapingPenalty): reward lost per metre flown at
    an obstacle's surface, falling linearly to 0 at --clearance-margin (0: off)"""
    clearance_margin: float = 1.0
    """with --clearance-penalty: the clearance [m] from the body centre below which it starts"""
    view_penalty: float = 0.0
    """training-only shaping: reward lost per metre flown in a horizontal direction the
    depth camera does not see (0: off)"""
    shaping_cap: float = 5.0
    """the most an episode loses to --clearance-penalty and --view-penalty together (below
    the gap between the task's crash, timeout and success returns)"""
    target_kl: float | None = None
    """stop an update's epochs early once the approximate KL to the rollout's policy
    passes 1.5x this (SB3's target_kl; none: all --n-epochs)"""
    rollouts: str = "auto"
    """how rollouts are collected: workers (train.rollouts.WorkerPPO: each environment's
    worker flies its n_steps with a copy of the policy; feed-forward policies only),
    lockstep (SB3's PPO: the learner steps every environment each step), or auto (workers
    for a feed-forward policy, lockstep for a recurrent student)"""
    reward: str = "task"
    """what the learner is paid for: task (the environment's reward) or adversary (train.adversary: crashing the
    vehicle through the safety filter, on ground truth; give --safety-filter --filter-penalty 0)"""
    action_centre: str = "hover"
    """what the learner's zero action flies: hover, or cruise (velocity only: ahead at the
    task's speed, train.common.centre_action); the offset is saved in the policy"""

    def __post_init__(self):
        super().__post_init__()
        for name in ("total_timesteps", "n_envs", "n_steps", "n_epochs", "curve_bin", "curriculum_window"):
            check_at_least(f"--{name.replace('_', '-')}", getattr(self, name), 1)
        check_at_least("--critic-warmup-steps", self.critic_warmup_steps, 0)
        check_at_least("--filter-penalty", self.filter_penalty, 0.0)
        for name in ("clearance_penalty", "view_penalty", "shaping_cap"):
            check_at_least(f"--{name.replace('_', '-')}", getattr(self, name), 0.0)
        if not self.clearance_margin > 0.0:
            raise ValueError(f"--clearance-margin must be > 0 m, got {self.clearance_margin}")
        if self.lr_final is not None and not 0.0 <= self.lr_final <= self.learning_rate:
            raise ValueError(f"--lr-final must lie in [0, --learning-rate {self.learning_rate}], got {self.lr_final}")
        if self.target_kl is not None and not self.target_kl > 0.0:
            raise ValueError(f"--target-kl must be > 0, got {self.target_kl}")
        if self.resume and self.init_from:
            raise ValueError("--resume and --init-from exclude each other")
        if self.rollouts not in ("auto", *ROLLOUT_MODES):
            raise ValueError(f"--rollouts must be one of auto, {', '.join(ROLLOUT_MODES)}, got {self.rollouts!r}")
        if self.action_centre not in ACTION_CENTRES:
            raise ValueError(f"--action-centre must be one of {', '.join(ACTION_CENTRES)}, got {self.action_centre!r}")
        if self.action_centre == "cruise":
            if self.action_type != "velocity":
                raise ValueError("--action-centre cruise needs --action-type velocity")
            if self.init_from:
                raise ValueError("--action-centre cruise and --init-from exclude each other (a student has its offset)")
        check_choice("--reward", self.reward, REWARDS)
        if self.reward == "adversary" and (self.curriculum or self.shaping() is not None):
            raise ValueError("--reward adversary excludes --curriculum and the shaping penalties (they pay the task)")
        if self.curriculum_levels and not self.curriculum:
            raise ValueError("--curriculum-levels needs --curriculum")
        if self.curriculum:
            self.curriculum_config()  # checked here, before any environment starts

    def shaping(self):
        """The :class:`train.common.Shaping` of the shaping options, or ``None`` when off."""
        shaping = Shaping(self.clearance_penalty, self.clearance_margin, self.view_penalty, self.shaping_cap)
        return shaping if shaping.active else None

    def curriculum_config(self):
        """The :class:`train.curriculum.CurriculumConfig` of the ``--curriculum-*`` options."""
        from train.curriculum import CurriculumConfig

        try:
            config = CurriculumConfig(
                window=self.curriculum_window, promote=self.curriculum_promote, demote=self.curriculum_demote
            )
        except ValueError as exc:
            raise ValueError(f"--curriculum-promote / --curriculum-demote: {exc}") from None
        if self.curriculum_levels:
            config = replace(config, levels=curriculum_levels(self.curriculum_levels))
        return config


def curriculum_levels(pairs) -> tuple[tuple[float, float], ...]:
    """``("0.02:2", "0.08:3")`` -> ``((0.02, 2.0), (0.08, 3.0))``, checked as
    :class:`train.curriculum.CurriculumConfig` checks its levels.

    :raises ValueError: naming the pair that is not ``density:speed``.
    """
    from train.curriculum import CurriculumConfig

    levels = []
    for pair in pairs:
        density, sep, speed = str(pair).partition(":")
        try:
            levels.append((float(density), float(speed)))
        except ValueError:
            raise ValueError(f"--curriculum-levels: {pair!r} is not density:speed (e.g. 0.08:2)") from None
        if not sep:
            raise ValueError(f"--curriculum-levels: {pair!r} is not density:speed (e.g. 0.08:2)")
    return CurriculumConfig(levels=tuple(levels)).levels


# --------------------------------------------------------------------------- helpers
def _vecnormalize_path(zip_path: str) -> str:
    return os.path.splitext(zip_path)[0] + "_vecnormalize.pkl"


def _validate_checkpoint(path: str, probe_env, what: str) -> dict | None:
    """Readable and made for this observation and action space, else SystemExit with
    the reason (which of the three)."""
    try:
        meta = read_meta(path)
        if meta is not None:
            check_compatible(meta, probe_env, path)
        return meta
    except CheckpointError as exc:
        raise SystemExit(f"{what}: {exc}") from None


def _save_checkpoint(model, path: str, meta_fn) -> None:
    """Policy zip (with hunt_gym.json) and its VecNormalize, each written atomically."""
    write_policy_zip(model, path, meta_fn(model))
    venv = model.get_vec_normalize_env()
    if venv is not None:
        write_vecnormalize(venv, _vecnormalize_path(path))


#: ``episodes.csv``'s columns of every run (then those of :func:`train.common.episode_info_keys`).
EPISODE_COLUMNS = ("timesteps", "return", "length", "is_success", "termination", "wall_s")


def _extra_keys(args: Args) -> tuple[str, ...]:
    return episode_info_keys(args.safety_filter, args.shaping() is not None)


def _episode_columns(args: Args) -> list[str]:
    """``episodes.csv``'s header: the filter's counts and the shaping's total when this run
    has them."""
    return [*EPISODE_COLUMNS, *_extra_keys(args)]


def _check_episode_log(args: Args, episodes_csv: str) -> None:
    """Refuse to append to an ``episodes.csv`` with other columns (before anything is written)."""
    if not os.path.exists(episodes_csv):
        return
    header = _episode_columns(args)
    with open(episodes_csv, newline="") as fh:
        old = next(csv.reader(fh), header)
    if old != header:
        raise SystemExit(
            f"{episodes_csv} has the columns {old}, this run writes {header} "
            "(--safety-filter or the shaping differ): give another --out"
        )


def _make_callbacks(args: Args, meta_fn, episodes_csv: str):
    from stable_baselines3.common.callbacks import BaseCallback

    header = _episode_columns(args)
    extra_keys = _extra_keys(args)

    class AtomicCheckpoint(BaseCallback):
        """SB3's CheckpointCallback, but temp file + rename, and hunt_gym.json inside."""

        def __init__(self, freq: int, folder: str):
            super().__init__()
            self.freq, self.folder = freq, folder
            self._next = None

        def _on_step(self) -> bool:
            if self.freq <= 0:
                return True
            if self._next is None:
                self._next = (self.num_timesteps // self.freq + 1) * self.freq
            if self.num_timesteps >= self._next:
                path = os.path.join(self.folder, f"ppo_{self.num_timesteps}_steps.zip")
                _save_checkpoint(self.model, path, meta_fn)
                self._next += self.freq
            return True

    class EpisodeLog(BaseCallback):
        """One CSV row per finished training episode (Monitor's ``episode`` info)."""

        def _on_training_start(self) -> None:
            new = not os.path.exists(episodes_csv)
            self._fh = open(episodes_csv, "a", newline="")
            self._w = csv.writer(self._fh)
            if new:
                self._w.writerow(header)

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                ep = info.get("episode")
                if ep is not None:
                    self._w.writerow(
                        [
                            self.num_timesteps,
                            f"{ep['r']:.3f}",
                            ep["l"],
                            int(bool(info.get("is_success"))),
                            info.get("termination"),
                            f"{ep['t']:.1f}",
                            *(f"{float(info[k]):.3f}" for k in extra_keys),
                        ]
                    )
            return True

        def _on_rollout_end(self) -> None:
            self._fh.flush()

        def _on_training_end(self) -> None:
            self._fh.close()

    return [AtomicCheckpoint(args.checkpoint_freq, os.path.join(args.out, "checkpoints")), EpisodeLog()]


class CriticWarmup(BaseCallback):
    """Freezes the actor (its features extractor, LSTM, MLP, action head and log-std)
    until ``steps`` environment steps, so that the first updates fit the value function to
    the policy being fine-tuned instead of moving the policy on an untrained critic's
    advantages.  A features extractor shared with the critic is frozen for both."""

    def __init__(self, steps: int):
        super().__init__()
        self.steps = int(steps)
        self.frozen: list = []

    def _actor_parameters(self) -> list:
        p = self.model.policy
        modules = [p.pi_features_extractor, p.mlp_extractor.policy_net, p.action_net]
        if getattr(p, "lstm_actor", None) is not None:
            modules.append(p.lstm_actor)
        return [q for m in modules for q in m.parameters()] + [p.log_std]

    def _on_training_start(self) -> None:
        if self.num_timesteps < self.steps:
            self.frozen = [q for q in self._actor_parameters() if q.requires_grad]
            for q in self.frozen:
                q.requires_grad_(False)

    def _release(self) -> None:
        for q in self.frozen:
            q.requires_grad_(True)
        self.frozen = []

    def _on_step(self) -> bool:
        if self.frozen and self.num_timesteps >= self.steps:
            self._release()
        return True

    def _on_training_end(self) -> None:
        self._release()


def training_summary(episodes_csv: str) -> dict:
    """What the training episodes did (``episodes.csv``): their count, success and crash
    rates, terminations and, with ``--safety-filter``, the filter's totals."""
    with open(episodes_csv) as fh:
        rows = list(csv.DictReader(fh))
    terms = [r["termination"] for r in rows]
    out = {
        "episodes": len(rows),
        "success_rate": float(np.mean([int(r["is_success"]) for r in rows])) if rows else float("nan"),
        "crash_rate": float(np.mean([t not in ("success", "timeout") for t in terms])) if rows else float("nan"),
        "terminations": {t: terms.count(t) for t in sorted(set(terms))},
    }
    for key in FILTER_INFO_KEYS:
        if rows and key in rows[0]:
            out[f"{key}_total"] = float(sum(float(r[key]) for r in rows))
    return out


def binned_episodes(episodes_csv: str, bin_steps: int) -> list[dict]:
    """The training episodes of ``episodes_csv`` in bins of ``bin_steps`` (by the step at
    which each episode ended): per bin its last step, episodes, success rate, mean return
    and crash rate (every end but success and timeout).  A last bin shorter than half of
    ``bin_steps`` (training stopped just past a bin's end) joins the bin before, so that
    no point of the curve stands on a handful of episodes."""
    rows = []
    with open(episodes_csv) as fh:
        for r in csv.DictReader(fh):
            rows.append((int(r["timesteps"]), float(r["return"]), int(r["is_success"]), r["termination"]))
    if not rows:
        return []
    top = max(t for t, *_ in rows)
    edges = list(range(0, top, bin_steps)) + [top]  # bins (edges[i], edges[i + 1]]
    if len(edges) > 2 and edges[-1] - edges[-2] < bin_steps / 2:
        del edges[-2]
    curve = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        b = [x for x in rows if lo < x[0] <= hi]
        if b:
            curve.append(
                {
                    "timesteps": hi,
                    "episodes": len(b),
                    "success_rate": float(np.mean([x[2] for x in b])),
                    "mean_return": float(np.mean([x[1] for x in b])),
                    "crash_rate": float(np.mean([x[3] not in ("success", "timeout") for x in b])),
                }
            )
    return curve


def learning_curve(episodes_csv: str, bin_steps: int, csv_out: str, png_out: str | None) -> list[dict]:
    """Success rate and mean return of the training episodes per bin of ``bin_steps``
    (:func:`binned_episodes`); CSV and, with matplotlib, a PNG."""
    curve = binned_episodes(episodes_csv, bin_steps)
    text = io.StringIO(newline="")
    w = csv.DictWriter(text, ["timesteps", "episodes", "success_rate", "mean_return", "crash_rate"])
    w.writeheader()
    w.writerows(curve)
    write_text_atomic(csv_out, text.getvalue())
    if png_out and curve and importlib.util.find_spec("matplotlib"):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker

        t = [c["timesteps"] for c in curve]
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
        ax[0].plot(t, [c["mean_return"] for c in curve], marker="o")
        ax[0].set(xlabel="environment steps", ylabel="mean episode return", title="return")
        ax[1].plot(t, [c["success_rate"] for c in curve], marker="o", label="success")
        ax[1].plot(t, [c["crash_rate"] for c in curve], marker="x", label="crash")
        ax[1].set(xlabel="environment steps", ylabel="rate", ylim=(-0.05, 1.05), title="training episodes")
        ax[1].legend()
        for a in ax:  # 100 000 steps as "100k": plain tick labels run into each other
            a.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1000:g}k"))
        fig.tight_layout()
        png = io.BytesIO()
        fig.savefig(png, format="png", dpi=90)
        write_bytes_atomic(png_out, png.getvalue())
        plt.close(fig)
    return curve


def build_model(args: Args, venv, student_meta: dict | None = None):
    """A fresh PPO, or one whose policy is the student's (``--init-from``)."""
    import torch as th

    if student_meta is not None:
        net_arch = dict(student_meta["net_arch"])
        activation = student_meta["activation"]
    else:
        net_arch = {"pi": list(args.net_arch), "vf": list(args.vf_arch)}
        activation = args.activation
    policy_kwargs = dict(
        net_arch=net_arch,
        activation_fn={"relu": th.nn.ReLU, "tanh": th.nn.Tanh}[activation],
        log_std_init=args.log_std_init,
    )
    model = _algorithm(args, None)("MlpPolicy", venv, policy_kwargs=policy_kwargs, **_algorithm_kwargs(args))
    return model, net_arch, activation


def learning_rate(args: Args, start_step: int = 0):
    """The command's learning rate: ``--learning-rate``, or with ``--lr-final`` SB3's
    :class:`LinearSchedule` from it at ``start_step`` to ``--lr-final`` at
    ``--total-timesteps``.

    SB3 hands a schedule the progress remaining of the whole count, ``1 - step / total``;
    a resumed run starts part way, at ``p0 = 1 - start_step / total``, so the schedule's
    value at progress 1 is extrapolated to make it give ``--learning-rate`` at ``p0``.
    """
    if args.lr_final is None:
        return args.learning_rate
    from stable_baselines3.common.utils import LinearSchedule

    p0 = 1.0 - start_step / args.total_timesteps
    if p0 <= 0.0:  # nothing left to train: the final rate
        return args.lr_final
    start = args.lr_final + (args.learning_rate - args.lr_final) / p0
    return LinearSchedule(start, args.lr_final, 1.0)


def _algorithm_kwargs(args: Args) -> dict:
    """The PPO keywords of the command line (every model this command builds)."""
    return dict(
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        learning_rate=learning_rate(args),
        gamma=args.gamma,
        gae_lambda=args.gae_lambda,
        clip_range=args.clip_range,
        ent_coef=args.ent_coef,
        target_kl=args.target_kl,
        tensorboard_log=os.path.join(args.out, "tb")
        if args.tensorboard and importlib.util.find_spec("tensorboard")
        else None,
        seed=args.seed,
        device="cpu",
        verbose=args.verbose,
    )


def _recurrent(meta: dict | None) -> bool:
    return meta is not None and bool((meta.get("student") or {}).get("recurrent"))


def collection(rollouts: str, recurrent: bool) -> str:
    """The rollout collection ``--rollouts`` asks for: ``auto`` is ``workers`` for a
    feed-forward policy (the faster one) and ``lockstep`` for a recurrent student (whose
    LSTM state the workers' copies do not carry)."""
    if rollouts != "auto":
        return rollouts
    return "lockstep" if recurrent else "workers"


def _algorithm(args: Args, meta: dict | None):
    """PPO (:class:`train.rollouts.WorkerPPO` with ``--rollouts workers``), or
    sb3-contrib's RecurrentPPO for a recurrent student's checkpoint."""
    if _recurrent(meta):
        from sb3_contrib import RecurrentPPO

        return RecurrentPPO
    if args.rollouts == "workers":
        from train.rollouts import WorkerPPO

        return WorkerPPO
    from stable_baselines3 import PPO

    return PPO


def _student_model(args: Args, venv, student_meta: dict):
    """PPO (RecurrentPPO for a recurrent student) whose policy is the self-contained
    student's class, keywords and weights (its input normalisation and action offset
    inside the network), log-std reset to ``--log-std-init``."""
    import torch as th
    from stable_baselines3.common.save_util import load_from_zip_file

    from policies.students import student_class

    cls, kwargs = student_class(student_meta)
    model = _algorithm(args, student_meta)(
        cls, venv, policy_kwargs={**kwargs, "log_std_init": args.log_std_init}, **_algorithm_kwargs(args)
    )
    _, params, _ = load_from_zip_file(args.init_from, load_data=False, device="cpu")
    state = params["policy"]
    state["log_std"] = th.full_like(model.policy.log_std, args.log_std_init)
    model.policy.load_state_dict(state)
    net_arch = student_meta["student"]["policy_kwargs"].get("net_arch", student_meta["net_arch"])
    return model, net_arch, student_meta["activation"]


def _resume(args: Args, venv, resume_meta: dict | None):
    """The ``--resume`` checkpoint on ``venv``, with the VecNormalize saved beside it (a
    fresh one when there is none): ``(venv, model, net_arch, activation)``."""
    from stable_baselines3.common.utils import FloatSchedule
    from stable_baselines3.common.vec_env import VecNormalize

    vn_path = _vecnormalize_path(args.resume)
    inside = resume_meta is not None and "student" in resume_meta  # the network normalises its inputs
    venv = (
        VecNormalize.load(vn_path, venv)
        if os.path.exists(vn_path)
        else VecNormalize(venv, norm_obs=not inside, norm_reward=args.norm_reward)
    )
    # The command line's training keywords replace the checkpoint's (SB3's load rebuilds
    # the schedules and the rollout buffer from them); the learning rate is set after the
    # load, as its anneal starts at the checkpoint's step.
    keep = (
        "n_steps",
        "batch_size",
        "n_epochs",
        "gamma",
        "gae_lambda",
        "clip_range",
        "ent_coef",
        "target_kl",
    )
    overrides = {k: v for k, v in _algorithm_kwargs(args).items() if k in keep}
    try:
        model = _algorithm(args, resume_meta).load(args.resume, env=venv, device="cpu", **overrides)
    except (ValueError, KeyError, RuntimeError) as exc:
        raise SystemExit(f"--resume: unreadable checkpoint {args.resume!r}: {exc}") from None
    saved_steps = int(((resume_meta or {}).get("train") or {}).get("num_timesteps", 0))
    if model.num_timesteps == 0 and saved_steps > 0:  # a train.convert zip keeps its count in hunt_gym.json only
        model.num_timesteps = saved_steps
    model.learning_rate = learning_rate(args, model.num_timesteps)
    model.lr_schedule = FloatSchedule(model.learning_rate)
    net_arch = (resume_meta or {}).get("net_arch")
    activation = (resume_meta or {}).get("activation", args.activation)
    if args.tensorboard and importlib.util.find_spec("tensorboard"):
        model.tensorboard_log = os.path.join(args.out, "tb")
    return venv, model, net_arch, activation


def _start(args: Args, venv, student_meta: dict | None):
    """A fresh model on a fresh VecNormalize, or (``--init-from``) one whose policy and
    input statistics are the student's: ``(venv, model, net_arch, activation)``.  A
    self-contained student (``student`` in its metadata) normalises inside its network:
    the VecNormalize then normalises rewards only."""
    import torch as th
    from stable_baselines3.common.save_util import load_from_zip_file
    from stable_baselines3.common.vec_env import VecNormalize

    if student_meta is not None and "student" in student_meta:
        venv = VecNormalize(venv, norm_obs=False, norm_reward=args.norm_reward, gamma=args.gamma)
        model, net_arch, activation = _student_model(args, venv, student_meta)
        return venv, model, net_arch, activation
    venv = VecNormalize(venv, norm_obs=True, norm_reward=args.norm_reward, clip_obs=10.0, gamma=args.gamma)
    model, net_arch, activation = build_model(args, venv, student_meta)
    if student_meta is not None:
        _, params, _ = load_from_zip_file(args.init_from, load_data=False, device="cpu")
        state = params["policy"]
        state["log_std"] = th.full_like(model.policy.log_std, args.log_std_init)
        model.policy.load_state_dict(state)
        norm = student_meta.get("obs_norm")
        if norm:  # the student's input statistics, then PPO's running update
            venv.obs_rms.mean = np.asarray(norm["mean"], np.float64)
            venv.obs_rms.var = np.asarray(norm["var"], np.float64)
            venv.obs_rms.count = 1e4
    return venv, model, net_arch, activation


def _curriculum(args: Args, probe, resume_meta: dict | None):
    """The ``--curriculum`` callback: default levels (speed only without a forest), at
    the ``--resume`` checkpoint's level when it has one."""
    from train.curriculum import CurriculumCallback

    config = args.curriculum_config()
    if probe.unwrapped.spec_task.scene != "forest":
        config = config.speeds_only()
    saved = ((resume_meta or {}).get("train") or {}).get("curriculum")
    if saved is not None:
        levels = tuple(tuple(lv) for lv in saved["levels"])
        if levels != config.levels:
            raise SystemExit(
                f"--resume: the checkpoint's curriculum levels {saved['levels']} differ from this run's "
                f"{[list(lv) for lv in config.levels]}"
            )
        config = replace(config, start_level=int(saved["level"]))
    return CurriculumCallback(
        config,
        csv_path=os.path.join(args.out, "curriculum.csv"),
        verbose=args.verbose,
        levels_between_rollouts=args.rollouts == "workers",
    )


def _meta_function(args: Args, probe, config: dict, net_arch, activation: str, curriculum=None, student=None):
    """``model -> hunt_gym.json`` of a checkpoint (its VecNormalize's statistics, steps,
    the curriculum's state; for a fine-tuned self-contained student its ``student`` entry,
    so that :func:`policies.load` flies it as one)."""

    def meta_fn(m):
        vn = m.get_vec_normalize_env()
        norm = None
        if vn is not None and vn.norm_obs:
            norm = obs_norm_dict(vn.obs_rms.mean, vn.obs_rms.var, vn.epsilon, vn.clip_obs)
        train_config = {**config, "num_timesteps": m.num_timesteps}
        if curriculum is not None:
            train_config["curriculum"] = curriculum.state()
        meta = policy_meta(
            "ppo", args.env, args.gym_kwargs, probe, net_arch, activation, norm, train_config, centre=args.action_centre
        )
        if student is not None:
            meta["student"] = dict(student)
        return meta

    return meta_fn


def _learn(args: Args, model, meta_fn, episodes_csv: str, curriculum=None) -> None:
    """``model.learn`` up to ``--total-timesteps`` with the checkpoint and episode-log
    callbacks (and the curriculum's)."""
    remaining = args.total_timesteps - model.num_timesteps
    progress = args.progress_bar and all(importlib.util.find_spec(m) for m in ("tqdm", "rich"))
    if remaining > 0:
        callbacks = _make_callbacks(args, meta_fn, episodes_csv) + ([curriculum] if curriculum is not None else [])
        if args.critic_warmup_steps > model.num_timesteps:
            callbacks.append(CriticWarmup(args.critic_warmup_steps))
        model.learn(
            total_timesteps=remaining,
            callback=callbacks,
            reset_num_timesteps=not bool(args.resume),
            progress_bar=progress,
            tb_log_name="ppo",
        )


# --------------------------------------------------------------------------- main
def main(argv=None) -> dict:
    args = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m train.ppo")
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    set_torch_threads(args.torch_threads)
    t_start = time.perf_counter()
    _check_episode_log(args, os.path.join(args.out, "episodes.csv"))
    config = to_config(args)
    probe = make_env(args.env, args.gym_kwargs)
    try:
        if args.shaping() is not None:  # its cap against this task's returns, before any worker starts
            try:
                args.shaping().check_cap(probe.unwrapped.task)
            except ValueError as exc:
                raise SystemExit(f"--shaping-cap: {exc}") from None
        # Checkpoints are checked before any worker process starts.
        resume_meta = _validate_checkpoint(args.resume, probe, "--resume") if args.resume else None
        student_meta = _validate_checkpoint(args.init_from, probe, "--init-from") if args.init_from else None
        if args.init_from and student_meta is None:
            raise SystemExit(f"--init-from: {args.init_from!r} has no hunt_gym.json; it is not a distilled student")

        recurrent = _recurrent(resume_meta if args.resume else student_meta)
        if args.rollouts == "workers" and recurrent:
            raise SystemExit("--rollouts workers flies feed-forward policies; a recurrent student needs lockstep")
        args = replace(args, rollouts=collection(args.rollouts, recurrent))
        config = to_config(args)  # the collection flown, not "auto"
        if args.resume:
            trained_with = bool(((resume_meta or {}).get("train") or {}).get("safety_filter", False))
            if trained_with != args.safety_filter:
                raise SystemExit(
                    f"--resume: the checkpoint was trained {'with' if trained_with else 'without'} the safety filter; "
                    f"give {'--safety-filter' if trained_with else 'no --safety-filter'} to continue it"
                )
            centred = ((resume_meta or {}).get("train") or {}).get("action_centre", "hover")
            if centred != args.action_centre:
                raise SystemExit(f"--resume: the checkpoint was trained with --action-centre {centred}; give it")
        # Everything is checked: the run's folder and config.
        os.makedirs(os.path.join(args.out, "checkpoints"), exist_ok=True)
        write_json_atomic(os.path.join(args.out, "config.json"), config)
        penalty = args.filter_penalty if args.safety_filter else None
        # A self-contained student (and PPO fine-tuned from one) adds the hover action in
        # its own action head: the environments then take its output as it is.
        offset = "student" not in ((resume_meta if args.resume else student_meta) or {})
        fns = [
            env_factory(
                args.env,
                args.gym_kwargs,
                rank,
                args.seed,
                "train.ppo",
                penalty,
                offset,
                args.action_centre,
                args.shaping(),
                args.rollouts == "workers",
                args.reward,
            )
            for rank in range(args.n_envs)
        ]
        venv = SubprocVecEnv(fns, start_method="spawn") if args.n_envs > 1 else DummyVecEnv(fns)
        try:
            if args.resume:
                venv, model, net_arch, activation = _resume(args, venv, resume_meta)
            else:
                venv, model, net_arch, activation = _start(args, venv, student_meta)
            curriculum = _curriculum(args, probe, resume_meta) if args.curriculum else None
            if curriculum is not None:  # before learn's first reset: the first episodes fly the start level
                curriculum.apply(venv, episodes_in_flight=False)
            student = ((resume_meta if args.resume else student_meta) or {}).get("student")
            meta_fn = _meta_function(args, probe, config, net_arch, activation, curriculum, student)
            episodes_csv = os.path.join(args.out, "episodes.csv")
            _learn(args, model, meta_fn, episodes_csv, curriculum)
            final = os.path.join(args.out, "model.zip")
            _save_checkpoint(model, final, meta_fn)
        finally:
            venv.close()
    finally:
        probe.close()
    result = {"model": final, "num_timesteps": int(model.num_timesteps), "wall_s": time.perf_counter() - t_start}
    if curriculum is not None:
        result["curriculum"] = curriculum.state()
    if os.path.exists(episodes_csv):
        curve = learning_curve(
            episodes_csv,
            args.curve_bin,
            os.path.join(args.out, "learning_curve.csv"),
            os.path.join(args.out, "learning_curve.png"),
        )
        result["curve_end"] = curve[-1] if curve else None
        result["training"] = training_summary(episodes_csv)
    if args.eval_episodes:
        options = RolloutOptions(workers=args.n_envs, progress=args.progress_bar)
        spec = f"ppo:{os.path.abspath(final)}"
        result["validation"] = summarise(evaluate(spec, args.env, args.gym_kwargs, args.eval_episodes, options=options))
        if args.safety_filter:  # the policy flown as trained, too
            recs = evaluate(spec, args.env, args.gym_kwargs, args.eval_episodes, safety_filter=True, options=options)
            result["validation_filter"] = summarise(recs)
    write_json_atomic(os.path.join(args.out, "result.json"), result)
    print(json.dumps(result, default=str))
    return result


if __name__ == "__main__":
    main()
