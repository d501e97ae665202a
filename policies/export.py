"""Students as ONNX graphs, run by onnxruntime (the ``onnx`` extra: ``pip install -e .[onnx]``).

::

    python -m policies.export --student checkpoints/<student>.zip --onnx [--out <file.onnx>]

writes ``<student>.onnx`` beside the zip (atomically), then checks it: the student flies
a short ``HuntForest-v0`` episode, and on those observations (state carried from step to
step) onnxruntime's outputs must equal :meth:`policies.students.StudentPolicy.step`'s
within ``--tol`` (1e-5), or the command fails.

The graph is the whole of ``StudentPolicy.step`` for one observation: the state entries'
normalisation and the inverse depth (:class:`policies.students.HuntExtractor`), the
encoder, the LSTM of a recurrent student, the actor MLP, the action offset
(:class:`policies.students.OffsetHead`) and the clip to ``[-1, 1]``:

==========  ========================  ==================================================
name        shape, float32            meaning
==========  ========================  ==================================================
``obs``     (1, D)                    the :class:`hunt_env.FlattenHuntObservation` vector
``h``       (layers, 1, hidden)       LSTM hidden state in (recurrent only; zeros at an
                                      episode start)
``c``       (layers, 1, hidden)       LSTM cell state in (recurrent only)
``action``  (1, 4)                    the mean action, clipped to ``[-1, 1]``
``h_out``   (layers, 1, hidden)       hidden state after the step (recurrent only)
``c_out``   (layers, 1, hidden)       cell state after the step (recurrent only)
==========  ========================  ==================================================

The file's metadata (``custom_metadata_map``) holds the zip's ``hunt_gym.json`` under
``hunt_gym.json`` with an ``onnx`` entry added (``recurrent``, ``state_shape``,
``exporter``, ``opset``), so :class:`OnnxStudent` flies it without the zip.

Export uses ``torch.onnx.export`` with the torch.export-based exporter (``dynamo=True``,
opset 18; it needs ``onnxscript``): the LSTM becomes one ONNX ``LSTM`` node.
``--exporter torchscript`` selects the legacy exporter (``dynamo=False``), which gives
the same graph without ``onnxscript``.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import logging
import os
import warnings
from dataclasses import dataclass

import numpy as np

from hunt_env.cli import parse_args
from hunt_env.validation import check_at_least, check_choice, check_positive
from policies.students import FlatStudent

__all__ = [
    "EXPORTERS",
    "OPSET",
    "ONNX_META_KEY",
    "student_graph",
    "student_to_onnx",
    "onnx_session",
    "OnnxStudent",
    "load_onnx",
    "record_flat_observations",
    "compare_onnx",
    "export_student",
    "Args",
    "main",
]

EXPORTERS = ("dynamo", "torchscript")
OPSET = 18
#: The metadata key of the student's ``hunt_gym.json`` inside the ``.onnx``.
ONNX_META_KEY = "hunt_gym.json"
_INSTALL_HINT = "pip install -e .[onnx]"
#: Seed of the episode the export is checked on (the one ``policies.bench`` records).
CHECK_SEED = 1_000_000


def _require(*modules: str) -> None:
    """Import ``modules`` or exit naming the missing one and the extra that installs it."""
    import importlib

    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise SystemExit(f"ONNX export needs {name!r}, which is not installed ({exc}): {_INSTALL_HINT}") from None


# --------------------------------------------------------------------------- the graph
def student_graph(sb3_policy):
    """The torch module that :func:`student_to_onnx` exports: ``StudentPolicy.step`` on
    one observation, ``(obs, h, c) -> (action, h_out, c_out)`` for a recurrent student
    and ``obs -> action`` for an MLP one.

    :param sb3_policy: a :class:`policies.students.HuntRecurrentPolicy` or
        :class:`policies.students.HuntMlpPolicy` (copied, left untouched).
    """
    import torch as th
    from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy

    class _Mlp(th.nn.Module):
        def __init__(self, p):
            super().__init__()
            self.extractor, self.mlp, self.head = p.pi_features_extractor, p.mlp_extractor, p.action_net

        def forward(self, obs):
            return th.clamp(self.head(self.mlp.forward_actor(self.extractor(obs))), -1.0, 1.0)

    class _Recurrent(_Mlp):
        def __init__(self, p):
            super().__init__(p)
            self.lstm = p.lstm_actor

        def forward(self, obs, h, c):
            out, (h_out, c_out) = self.lstm(self.extractor(obs)[None], (h, c))
            action = th.clamp(self.head(self.mlp.forward_actor(out[0])), -1.0, 1.0)
            return action, h_out, c_out

    p = copy.deepcopy(sb3_policy).eval()
    return (_Recurrent if isinstance(p, RecurrentActorCriticPolicy) else _Mlp)(p).eval()


@contextlib.contextmanager
def _quiet_logger(name: str):
    """``name``'s logger at ERROR for the block (the dynamo exporter's notes on optional
    packages such as torchvision)."""
    log = logging.getLogger(name)
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(level)


def _state_shape(sb3_policy) -> tuple[int, int, int] | None:
    lstm = getattr(sb3_policy, "lstm_actor", None)
    return None if lstm is None else (int(lstm.num_layers), 1, int(lstm.hidden_size))


def student_to_onnx(sb3_policy, meta: dict | None = None, exporter: str = "dynamo") -> bytes:
    """The serialised ONNX model of a student (module docstring), batch 1.

    :param sb3_policy: a :class:`policies.students.HuntRecurrentPolicy` or
        :class:`policies.students.HuntMlpPolicy`.
    :param meta: the checkpoint's ``hunt_gym.json``, stored in the file's metadata with
        the ``onnx`` entry added (``None``: only the ``onnx`` entry).
    :param exporter: ``dynamo`` (``torch.onnx.export(..., dynamo=True)``) or
        ``torchscript`` (``dynamo=False``).
    :raises SystemExit: if ``onnx`` (or, for ``dynamo``, ``onnxscript``) is missing.
    """
    check_choice("exporter", exporter, EXPORTERS)
    _require("onnx", *(("onnxscript",) if exporter == "dynamo" else ()))
    import onnx
    import torch as th

    graph = student_graph(sb3_policy)
    obs_dim = int(np.prod(sb3_policy.observation_space.shape))
    shape = _state_shape(sb3_policy)
    args: tuple = (th.zeros(1, obs_dim),)
    inputs, outputs = ["obs"], ["action"]
    if shape is not None:
        args += (th.zeros(shape), th.zeros(shape))
        inputs += ["h", "c"]
        outputs += ["h_out", "c_out"]
    with warnings.catch_warnings(), th.no_grad(), _quiet_logger("torch.onnx"):
        warnings.simplefilter("ignore")  # the exporters' deprecation and LSTM-weight notes
        if exporter == "dynamo":
            program = th.onnx.export(
                graph, args, input_names=inputs, output_names=outputs, opset_version=OPSET, dynamo=True, verbose=False
            )
            model = program.model_proto
        else:
            buffer = io.BytesIO()
            th.onnx.export(
                graph, args, buffer, input_names=inputs, output_names=outputs, opset_version=OPSET, dynamo=False
            )
            model = onnx.load_from_string(buffer.getvalue())
    info = dict(meta or {})
    info["onnx"] = {
        "recurrent": shape is not None,
        "state_shape": list(shape) if shape is not None else None,
        "exporter": exporter,
        "opset": OPSET,
        "inputs": inputs,
        "outputs": outputs,
    }
    onnx.helper.set_model_props(model, {ONNX_META_KEY: json.dumps(info, sort_keys=True)})
    onnx.checker.check_model(model)
    return model.SerializeToString()


# --------------------------------------------------------------------------- running it
def onnx_session(model: str | bytes, threads: int = 1):
    """An onnxruntime CPU ``InferenceSession`` of ``model`` (a path or the serialised
    bytes), ``threads`` intra-op threads and one inter-op thread.

    :raises SystemExit: if onnxruntime is missing.
    """
    _require("onnxruntime")
    import onnxruntime as ort

    check_at_least("threads", threads, 1)
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


class OnnxStudent(FlatStudent):
    """A student exported by :func:`student_to_onnx`, flown with onnxruntime (the
    :class:`policies.Policy` interface, the same numbers as
    :class:`policies.students.StudentPolicy` within 1e-5).

    ``act`` flattens the Dict observation (:class:`hunt_env.FlattenHuntObservation`, the
    file's depth grid) and carries the LSTM state to the next ``act``; ``reset`` clears
    it; ``predict`` takes and returns SB3's ``(h, c)`` NumPy pair instead.

    :param model: the ``.onnx`` path or its bytes.
    :param env: the environment it will fly (checked against the file's
        ``hunt_gym.json``; needed for Dict observations), or ``None``.
    :param threads: onnxruntime intra-op threads.
    :raises policies.learned.CheckpointError: a file without the student metadata, or
        made for another observation or action space than ``env``'s.
    """

    def __init__(self, model: str | bytes, env=None, threads: int = 1):
        from policies.learned import CheckpointError, check_compatible

        name = model if isinstance(model, str) else "<onnx bytes>"
        self.session = onnx_session(model, threads)
        props = self.session.get_modelmeta().custom_metadata_map
        if ONNX_META_KEY not in props:
            raise CheckpointError(
                f"unreadable ONNX student {name!r}: no {ONNX_META_KEY!r} metadata (not written by policies.export)"
            )
        meta = json.loads(props[ONNX_META_KEY])
        if env is not None and "obs_dim" in meta:
            check_compatible(meta, env, name)
        super().__init__(meta, env)
        io_info = self.meta["onnx"]
        self.recurrent = bool(io_info["recurrent"])
        self.state_shape = tuple(io_info["state_shape"]) if self.recurrent else None

    def step(self, flat: np.ndarray, state=None) -> tuple[np.ndarray, tuple | None]:
        """The action (1, 4) of one flat observation (D,) or (1, D), from ``state``
        (``(h, c)`` float32 arrays, ``None``: zeros) for a recurrent student; returns the
        new state (``None`` for an MLP one)."""
        feed = {"obs": np.ascontiguousarray(np.reshape(flat, (1, -1)), dtype=np.float32)}
        if not self.recurrent:
            return self.session.run(None, feed)[0], None
        if state is None:
            state = (np.zeros(self.state_shape, np.float32), np.zeros(self.state_shape, np.float32))
        feed["h"], feed["c"] = (np.ascontiguousarray(s, dtype=np.float32) for s in state)
        action, h, c = self.session.run(None, feed)
        return action, (h, c)


def load_onnx(arg: str, env) -> OnnxStudent:
    """Loader of an ``onnx:<file>`` spec (:class:`OnnxStudent`, one intra-op thread)."""
    from policies.learned import CheckpointError

    path = os.path.expanduser(arg)
    if not os.path.isfile(path):
        raise CheckpointError(f"policy spec {'onnx:' + arg!r}: no such file")
    return OnnxStudent(path, env)


# --------------------------------------------------------------------------- the check
def record_flat_observations(student, n: int = 50, seed: int = CHECK_SEED, env_id: str = "HuntForest-v0"):
    """The flattened observations of ``n`` steps flown by ``student`` itself (a
    :class:`policies.students.StudentPolicy`) in ``env_id`` with its action type, and
    whether each starts an episode (a finished episode is followed by the next seed's).

    :return: ``(flats (n, D) float32, episode_starts (n,) bool)``.
    """
    import gymnasium as gym

    import hunt_env  # noqa: F401  (registers the ids)
    from hunt_env import FlattenHuntObservation

    env = gym.make(env_id, action_type=student.meta["action_type"])
    try:
        grid = tuple(student.meta["depth_grid"]) if student.meta.get("depth_grid") else (12, 16)
        flatten = FlattenHuntObservation(env, depth_grid=grid)
        flats, starts, state = [], [], None
        obs, _ = env.reset(seed=seed)
        start = True
        while len(flats) < n:
            flat = flatten.observation(obs)
            flats.append(flat)
            starts.append(start)
            action, state = student.step(flat, None if start else state)
            obs, _, terminated, truncated, _ = env.step(action[0].astype(np.float32))
            start = bool(terminated or truncated)
            if start:
                seed += 1
                obs, _ = env.reset(seed=seed)
    finally:
        env.close()
    return np.asarray(flats, np.float32), np.asarray(starts, bool)


def compare_onnx(onnx_student: OnnxStudent, student, flats, episode_starts=None) -> dict:
    """The largest absolute differences between onnxruntime and
    :meth:`policies.students.StudentPolicy.step` over ``flats``, each carrying its own
    state from row to row (zeroed where ``episode_starts``).

    :return: ``{"steps", "action_max_abs_diff", "state_max_abs_diff"}`` (``state_...``
        0 for an MLP student).
    """
    starts = np.zeros(len(flats), bool) if episode_starts is None else np.asarray(episode_starts, bool)
    th_state = ox_state = None
    d_action = d_state = 0.0
    for flat, start in zip(flats, starts):
        if start:
            th_state = ox_state = None
        a_th, th_state = student.step(flat, th_state)
        a_ox, ox_state = onnx_student.step(flat, ox_state)
        d_action = max(d_action, float(np.max(np.abs(a_th - a_ox))))
        if th_state is not None:
            for s_th, s_ox in zip(th_state, ox_state):
                d_state = max(d_state, float(np.max(np.abs(s_th.numpy() - s_ox))))
    return {"steps": len(flats), "action_max_abs_diff": d_action, "state_max_abs_diff": d_state}


# --------------------------------------------------------------------------- the command
def _load_student(path: str):
    """The :class:`policies.students.StudentPolicy` of a zip, or ``SystemExit`` saying
    why the zip is not one."""
    from policies.learned import CheckpointError, load_learned, read_meta
    from policies.students import StudentPolicy

    try:
        meta = read_meta(path)
    except CheckpointError as exc:
        raise SystemExit(f"policies.export: {exc}") from None
    if meta is None or "student" not in meta:
        what = "a plain SB3 zip (no hunt_gym.json)" if meta is None else "an MLP policy of the older format"
        raise SystemExit(
            f"policies.export: {path!r} is not a student of policies.students: it is {what}, its hunt_gym.json "
            "has no 'student' entry; export a student written by python -m train.student"
        )
    try:
        student = load_learned(path)
    except CheckpointError as exc:
        raise SystemExit(f"policies.export: {exc}") from None
    if not isinstance(student, StudentPolicy):  # pragma: no cover - load_learned's contract
        raise SystemExit(f"policies.export: {path!r} did not load as a student")
    return student


def export_student(
    student_zip: str,
    out: str | None = None,
    exporter: str = "dynamo",
    check_steps: int = 50,
    seed: int = CHECK_SEED,
    tol: float = 1e-5,
) -> dict:
    """Write a student zip's ONNX graph and check it (module docstring).

    :param student_zip: a zip written by ``python -m train.student``.
    :param out: the ``.onnx`` path (``None``: the zip's path with ``.onnx``).
    :param exporter: see :func:`student_to_onnx`.
    :param check_steps: recorded ``HuntForest-v0`` observations checked.
    :param seed: their episode's seed.
    :param tol: the largest absolute difference allowed (action and state).
    :return: ``{"onnx", "bytes", "exporter", "recurrent", "steps", "action_max_abs_diff",
        "state_max_abs_diff", "tol"}``.
    :raises SystemExit: not a student, onnx / onnxruntime missing, or a difference
        above ``tol``.
    """
    from eval.io import write_bytes_atomic

    _require("onnx", "onnxruntime")
    student = _load_student(student_zip)
    out = out or os.path.splitext(student_zip)[0] + ".onnx"
    data = student_to_onnx(student.sb3_policy, student.meta, exporter)
    write_bytes_atomic(out, data)
    flats, starts = record_flat_observations(student, check_steps, seed)
    diff = compare_onnx(OnnxStudent(out), student, flats, starts)
    result = {
        "onnx": out,
        "bytes": len(data),
        "exporter": exporter,
        "recurrent": student.recurrent,
        **diff,
        "tol": tol,
    }
    worst = max(diff["action_max_abs_diff"], diff["state_max_abs_diff"])
    if not worst <= tol:
        raise SystemExit(
            f"policies.export: {out!r} differs from the torch student by {worst:.3g} over {diff['steps']} steps "
            f"(action {diff['action_max_abs_diff']:.3g}, state {diff['state_max_abs_diff']:.3g}), above {tol:g}"
        )
    return result


@dataclass
class Args:
    student: str | None = None
    """student zip (written by python -m train.student)"""
    onnx: bool = False
    """write the ONNX graph (the export format)"""
    out: str | None = None
    """the .onnx path (default: the zip's path with .onnx)"""
    exporter: str = "dynamo"
    """dynamo (torch.onnx.export dynamo=True) or torchscript (dynamo=False)"""
    check_steps: int = 50
    """recorded HuntForest-v0 observations the file is checked on"""
    seed: int = CHECK_SEED
    """seed of the checked episode"""
    tol: float = 1e-5
    """largest absolute difference to torch allowed (action and LSTM state)"""

    def __post_init__(self):
        if not self.student:
            raise ValueError("--student <zip> is required")
        if not self.onnx:
            raise ValueError("say which format to write: --onnx")
        check_choice("--exporter", self.exporter, EXPORTERS)
        check_at_least("--check-steps", self.check_steps, 1)
        check_positive("--tol", self.tol)


def main(argv=None) -> dict:
    a = parse_args(Args, argv, description=__doc__.split("\n\n")[0], prog="python -m policies.export")
    result = export_student(a.student, a.out, a.exporter, a.check_steps, a.seed, a.tol)
    print(
        f"wrote {result['onnx']} ({result['bytes']} bytes, {result['exporter']} exporter); onnxruntime vs torch over "
        f"{result['steps']} steps: max abs diff action {result['action_max_abs_diff']:.3g}, "
        f"LSTM state {result['state_max_abs_diff']:.3g} (tol {result['tol']:g})"
    )
    return result


if __name__ == "__main__":
    main()
