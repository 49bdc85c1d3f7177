"""``--set PATH=VALUE``: any leaf of the nested :class:`TransferConfig`, at any depth, its value
parsed by the leaf's annotated type, for every command; the budget flags are aliases of leaves.

Design notes: docs/design_notes/experiments.md#experimentsoverridespy
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from typing import Any

from dpt_jax.transfer.config import TransferConfig
from experiments.cli import CLIError

_TRUE, _FALSE, _NONE = ("true", "yes", "1", "on"), ("false", "no", "0", "off"), ("none", "null")


def add_set(p: argparse.ArgumentParser) -> None:
    """``--set PATH=VALUE`` (repeatable)."""
    p.add_argument(
        "--set", action="append", default=[], metavar="PATH=VALUE", dest="overrides",
        help="set any TransferConfig leaf, at any depth, e.g. eval.infer_steps=0, "
        "batch.ddqn.num_episodes=50, eval.infer_multistart=false, batch.ddqn.hidden=64,64, "
        "eval.infer_learning_rate=none; repeatable; the stages it changes retrain",
    )


def split(texts: list[str]) -> list[tuple[str, str]]:
    """``["eval.infer_steps=0"]`` as ``[("eval.infer_steps", "0")]``, or a CLIError."""
    out = []
    for text in texts:
        path, sep, value = (part.strip() for part in text.partition("="))
        if not sep or not path:
            raise CLIError(f"--set: expected PATH=VALUE, e.g. eval.infer_steps=0, got {text!r}")
        out.append((path, value))
    return out


def parse_value(text: str, kind: Any, path: str, where: str = "--set") -> Any:
    """``text`` as a value of the annotated type ``kind`` (a CLIError saying what was expected)."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if type(None) in args and text.lower() in _NONE:
            return None
        if len(inner) == 1:
            return parse_value(text, inner[0], path, where)
    if kind is bool:
        if text.lower() in _TRUE + _FALSE:
            return text.lower() in _TRUE
        raise CLIError(f"{where} {path}={text}: expected true or false")
    if kind in (int, float, str):
        try:
            return kind(text)
        except ValueError:
            raise CLIError(f"{where} {path}={text}: expected {kind.__name__}") from None
    if origin is tuple:
        item = args[0]
        parts = [p.strip() for p in text.strip("()[] ").split(",") if p.strip()]
        return tuple(parse_value(p, item, path, where) for p in parts)
    raise CLIError(f"{where} {path}: a {kind} cannot be set from the command line")


def apply(
    config: TransferConfig, pairs: list[tuple[str, Any]], where: str = "--set"
) -> TransferConfig:
    """``config`` with each ``(path, text or value)`` set, texts parsed by the leaf's type; a
    CLIError names ``where`` (the option) and the path (unknown, out of range) in one line."""
    for path, value in pairs:
        try:
            kind = config.leaf_type(path)
            if dataclasses.is_dataclass(config.leaf(path)):
                raise CLIError(f"{where} {path}: a group, set its fields ({path}.FIELD=VALUE)")
            if isinstance(value, str):
                value = parse_value(value, kind, path, where)
            config = config.replace(**{path: value})
        except (TypeError, ValueError) as err:
            raise CLIError(f"{where} {path}: {err}") from None
    return config
