"""Command lines from argument dataclasses (CleanRL's style without a dependency), for every
entry point of the package (it lives in the bottom floor so that ``hunt_env`` scripts use it too).

Each entry point declares a dataclass whose fields carry a one-line docstring under them;
:func:`parse_args` mirrors it on the command line (``snake_case`` -> ``--kebab-case``,
the docstring as help, the default shown) and returns an instance::

    @dataclass
    class Args:
        episodes: int = 50
        \"\"\"episodes to run\"\"\"

    args = parse_args(Args, description=__doc__)

A field without a default is a positional argument.  Supported field types: ``str``,
``int``, ``float``, ``bool`` (``--flag`` / ``--no-flag``),
``X | None`` of those, ``tuple[X, ...]`` (comma-separated) and ``dict`` (a JSON object).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import json
import textwrap
import types
import typing
from collections.abc import Sequence
from typing import Any, TypeVar

__all__ = ["parse_args", "field_docs", "to_config"]

T = TypeVar("T")


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (and of the dataclasses it derives
    from), read from their source."""
    docs: dict[str, str] = {}
    for klass in reversed([k for k in cls.__mro__ if dataclasses.is_dataclass(k)]):
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        for a, b in zip(body, body[1:]):
            if (
                isinstance(a, ast.AnnAssign)
                and isinstance(a.target, ast.Name)
                and isinstance(b, ast.Expr)
                and isinstance(b.value, ast.Constant)
                and isinstance(b.value.value, str)
            ):
                docs[a.target.id] = " ".join(b.value.value.split())
    return docs


def _strip_optional(tp) -> tuple[Any, bool]:
    args = typing.get_args(tp)
    if (typing.get_origin(tp) in (typing.Union, types.UnionType)) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            return rest[0], True
    return tp, False


def split_top_level(text: str) -> list[str]:
    """``text`` split at the commas outside brackets and braces, so that a list item may
    itself hold a JSON object (``hunt:{"nmpc": {"tilt_limit": 0.8, "cbf_rate": 5}},hover``)."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        if ch in "{[(":
            depth += 1
        elif ch in "}])":
            depth = max(depth - 1, 0)
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return parts


def _converter(tp, name: str):
    if tp in (str, int, float):
        return tp
    if tp is dict or typing.get_origin(tp) is dict:

        def parse_json(text: str) -> dict:
            try:
                value = json.loads(text)
            except json.JSONDecodeError as exc:
                raise argparse.ArgumentTypeError(f"--{name} must be a JSON object, got {text!r} ({exc.msg})") from None
            if not isinstance(value, dict):
                raise argparse.ArgumentTypeError(f"--{name} must be a JSON object, got {text!r}")
            return value

        return parse_json
    if typing.get_origin(tp) is tuple:
        item = _converter(typing.get_args(tp)[0], name)

        def parse_list(text: str) -> tuple:
            try:
                return tuple(item(v.strip()) for v in split_top_level(text) if v.strip())
            except ValueError:
                raise argparse.ArgumentTypeError(f"--{name} must be a comma-separated list, got {text!r}") from None

        return parse_list
    raise TypeError(f"unsupported argument type {tp!r} for field {name!r}")


def parse_args(
    cls: type[T], argv: Sequence[str] | None = None, description: str | None = None, prog: str | None = None
) -> T:
    """Parse ``argv`` into an instance of the dataclass ``cls`` (see the module docstring).

    A ``ValueError`` from the dataclass's ``__post_init__`` becomes a usage error (exit
    status 2 with the message).
    """
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    parser = argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    own = cls.__dict__.get("__annotations__", {})
    # The entry point's own options first, then those it derives (stable order within each).
    for f in sorted(dataclasses.fields(cls), key=lambda f: f.name not in own):
        tp, _ = _strip_optional(hints[f.name])
        help_text = docs.get(f.name, "").replace("%", "%%")  # argparse %-formats help strings
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            parser.add_argument(f.name, type=_converter(tp, f.name), help=help_text)  # required: positional
            continue
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if tp is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_text)
            continue
        shown = (
            json.dumps(default)
            if isinstance(default, dict)
            else ",".join(map(str, default))
            if isinstance(default, tuple)
            else default
        )
        parser.add_argument(
            flag,
            type=_converter(tp, f.name.replace("_", "-")),
            default=default,
            metavar=f.name.upper(),
            help=(
                help_text if default in (None, (), {}) or "default" in help_text else f"{help_text} (default: {shown})"
            ),
        )
    ns = parser.parse_args(argv)
    try:
        return cls(**vars(ns))
    except ValueError as exc:  # the dataclass's own validation: a usage error
        parser.error(str(exc))


def to_config(args: Any) -> dict:
    """The argument dataclass as a plain dict (written beside a run's outputs)."""
    return dataclasses.asdict(args)
