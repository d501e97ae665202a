"""Crash-safe output files: atomic writes, fsynced JSON lines, tolerant reading.

* :func:`write_json_atomic` / :func:`write_text_atomic` / :func:`save_npz_atomic`: a
  temporary file in the same directory, flushed and fsynced, then ``os.replace``: a
  reader sees the old file or the new one, never half of one.
* :func:`append_jsonl`: one record per line, written with a single ``write`` then
  ``flush`` + ``fsync``; an interruption loses at most the line being written, and
  :func:`read_jsonl` drops (and with ``repair=True`` truncates) such a partial last line.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterable
from typing import Any

import numpy as np

__all__ = [
    "to_jsonable",
    "dumps",
    "write_text_atomic",
    "write_bytes_atomic",
    "write_json_atomic",
    "save_npz_atomic",
    "append_jsonl",
    "read_jsonl",
    "open_run_folder",
]


def to_jsonable(x: Any) -> Any:
    """Plain JSON types: numpy scalars and arrays to Python, NaN and inf to ``None``."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    if hasattr(x, "value") and isinstance(x.value, str):  # enums (modes)
        return x.value
    return x


def dumps(x: Any, indent: int | None = None) -> str:
    """``json.dumps`` of :func:`to_jsonable` with sorted keys (byte-stable output)."""
    return json.dumps(to_jsonable(x), sort_keys=True, indent=indent, allow_nan=False)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()  # what open() would give; mkstemp makes 0600


def _atomic(path: str, write, mode: str, suffix: str) -> str:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=d)
    try:
        os.chmod(tmp, _FILE_MODE)
        with os.fdopen(fd, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_text_atomic(path: str, text: str) -> str:
    """Write ``text`` to ``path`` atomically (temporary file, fsync, ``os.replace``)."""
    return _atomic(path, lambda f: f.write(text), "w", os.path.splitext(path)[1])


def write_bytes_atomic(path: str, data: bytes) -> str:
    """Write ``data`` to ``path`` atomically (temporary file, fsync, ``os.replace``)."""
    return _atomic(path, lambda f: f.write(data), "wb", os.path.splitext(path)[1])


def write_json_atomic(path: str, obj: Any) -> str:
    """Write ``obj`` as indented, key-sorted JSON to ``path`` atomically."""
    return write_text_atomic(path, dumps(obj, indent=2) + "\n")


def save_npz_atomic(path: str, arrays: dict[str, np.ndarray]) -> str:
    """``np.savez_compressed`` to ``path`` atomically (no pickled objects)."""
    return _atomic(path, lambda f: np.savez_compressed(f, **arrays), "wb", ".npz")


def append_jsonl(path: str, records: Iterable[dict]) -> None:
    """Append records as JSON lines; each line is one write, flushed and fsynced."""
    with open(path, "a", encoding="utf-8") as f:
        for rec in records:
            f.write(dumps(rec) + "\n")
            f.flush()
            os.fsync(f.fileno())


def read_jsonl(path: str, repair: bool = False) -> list[dict]:
    """Records of a JSON-lines file; ``[]`` if it does not exist.

    A line is written whole with its newline, so text after the last newline is what an
    interrupted write left behind: it is dropped, and with ``repair=True`` cut from the
    file so that appending continues on a clean line.

    :raises ValueError: for a complete line that is not JSON (not this package's
        output), naming the line.
    """
    if not os.path.exists(path):
        return []
    with open(path, "rb") as f:
        data = f.read()
    records, pos = [], 0
    while True:
        nl = data.find(b"\n", pos)
        if nl < 0:  # what follows the last newline is a partial write (or nothing)
            break
        line = data[pos:nl]
        if line.strip():
            try:
                records.append(json.loads(line))
            except ValueError as exc:
                n = data.count(b"\n", 0, pos) + 1
                raise ValueError(f"{path}: line {n} is not valid JSON ({exc})") from None
        pos = nl + 1
    if repair and pos < len(data):
        with open(path, "r+b") as f:
            f.truncate(pos)
    return records


def open_run_folder(out: str, resume: bool, config: dict, identity_fields: Iterable[str]) -> tuple[str, str]:
    """Create the run folder ``out`` and return its ``(config.json, episodes.jsonl)``
    paths, or raise a ``ValueError`` saying why this run may not write there.

    Without ``resume`` the folder must not hold episodes yet; with it, the identity fields
    of the folder's ``config.json`` (if any) must equal ``config``'s (compared as JSON, so
    tuples equal the lists the file holds).

    :param out: the run's folder (``config.json`` and ``episodes.jsonl`` inside).
    :param resume: the user asked to continue the run in ``out``.
    :param config: this run's configuration (what ``config.json`` will hold).
    :param identity_fields: the keys that must match for two runs to be one.
    """
    os.makedirs(out, exist_ok=True)
    config_path = os.path.join(out, "config.json")
    jsonl_path = os.path.join(out, "episodes.jsonl")
    if not resume:
        if os.path.exists(jsonl_path) and os.path.getsize(jsonl_path) > 0:
            raise ValueError(
                f"{out} already holds a run ({jsonl_path}); pass --resume to continue it or choose another --out"
            )
    elif os.path.exists(config_path):
        with open(config_path) as f:
            previous = json.load(f)
        mine = json.loads(dumps(config))
        differ = [k for k in identity_fields if previous.get(k) != mine.get(k)]
        if differ:
            detail = ", ".join(f"{k}: {previous.get(k)!r} there, {mine.get(k)!r} here" for k in differ)
            raise ValueError(f"--resume: {out} holds a different run ({detail}); choose another --out")
    return config_path, jsonl_path
