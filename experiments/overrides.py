"""``--set PATH=VALUE``: the one way to set a :class:`TransferConfig` leaf, at any depth, for every
command; the value is parsed by the leaf's annotated type and its range checked by the
configuration itself. The convenience flags (``--runs``, ...) are :data:`ALIASES` of ``--set``.

Design notes: docs/design_notes/experiments.md#experimentsoverridespy
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Iterable
from typing import Any, NamedTuple

from dpt_jax.transfer.config import TransferConfig
from experiments.cli import CLIError

_TRUE, _FALSE, _NONE = ("true", "yes", "1", "on"), ("false", "no", "0", "off"), ("none", "null")

ALIASES: dict[str, tuple[str, ...]] = {
    "--runs": ("eval.num_runs",),
    "--hipmdp-episodes": ("eval.hipmdp_ddqn.num_episodes",),
    "--expert-episodes": ("batch.ddqn.num_episodes", "batch.ddqn.num_steps=0",
                          "batch.ddqn.eps_anneal_steps=0"),
    # epsilon anneals over the first half of the new budget
    "--expert-steps": ("batch.ddqn.num_steps", "batch.ddqn.eps_anneal_steps=0"),
}
"""Each convenience flag is the ``--set`` of its leaves: the first takes the flag's value, the
others the value written after ``=``."""


class Override(NamedTuple):
    """One leaf to set: its dotted path, the value's text, and what the user typed (errors
    quote it)."""

    path: str
    text: str
    typed: str


def pair(text: str, typed: str | None = None) -> Override:
    """``"eval.infer_steps=0"`` as an :class:`Override`, or a CLIError."""
    path, sep, value = (part.strip() for part in text.partition("="))
    typed = typed or f"--set {text}"
    if not sep or not path:
        raise CLIError(f"{typed}: expected PATH=VALUE, e.g. eval.infer_steps=0")
    return Override(path, value, typed)


class _Set(argparse.Action):
    """Appends ``--set``'s pair, or an alias's leaves, to one ordered list (the last one typed
    wins)."""

    def __init__(self, *args: Any, leaves: tuple[str, ...] | None = None, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.leaves = leaves

    def __call__(self, parser, namespace, values, option_string=None):  # noqa: D102
        items = list(getattr(namespace, self.dest, None) or [])
        if self.leaves is None:
            items.append(pair(values))
        else:
            for leaf in self.leaves:
                path, sep, fixed = leaf.partition("=")
                items.append(Override(path, fixed if sep else values, f"{option_string} {values}"))
        setattr(namespace, self.dest, items)


def add_set(
    p: argparse.ArgumentParser, config: TransferConfig | None = None,
    aliases: Iterable[str] = tuple(ALIASES), defaults: Iterable[Override] = (),
) -> None:
    """``--set PATH=VALUE`` (repeatable) and the ``aliases`` into ``args.overrides``, which
    starts as ``defaults`` (``config``: the command's, for the aliases' defaults in --help)."""
    p.add_argument(
        "--set", action=_Set, default=list(defaults), metavar="PATH=VALUE", dest="overrides",
        help="set any TransferConfig leaf, at any depth, e.g. eval.infer_steps=0, "
        "batch.ddqn.num_episodes=50, eval.infer_multistart=false, batch.ddqn.hidden=64,64, "
        "eval.infer_learning_rate=none; repeatable, the last one typed wins; the stages it "
        "changes retrain",
    )
    for flag in aliases:
        leaves = ALIASES[flag]
        text = " ".join(f"--set {leaf if '=' in leaf else leaf + '=N'}" for leaf in leaves)
        if config is not None:
            full, quick = config.leaf(leaves[0]), config.quick().leaf(leaves[0])
            text += f" (default {full}" + ("" if full == quick else f"; {quick} with --quick") + ")"
        p.add_argument(flag, action=_Set, leaves=leaves, dest="overrides", metavar="N",
                       default=argparse.SUPPRESS, help=text)


def parse_value(text: str, kind: Any) -> Any:
    """``text`` as a value of the annotated type ``kind`` (a ValueError saying what was
    expected)."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if type(None) in args and text.lower() in _NONE:
            return None
        if len(inner) == 1:
            return parse_value(text, inner[0])
    if kind is bool:
        if text.lower() in _TRUE + _FALSE:
            return text.lower() in _TRUE
        raise ValueError("expected true or false")
    if kind in (int, float, str):
        try:
            return kind(text)
        except ValueError:
            raise ValueError(f"expected {kind.__name__}") from None
    if origin is tuple:
        body = text.strip("()[] ")
        parts = [p.strip() for p in body.split(",")] if body else []
        out = []
        for i, part in enumerate(parts, 1):
            try:
                out.append(parse_value(part, args[0]))
            except ValueError as err:
                raise ValueError(f"element {i} of {len(parts)}, {part!r}: {err}") from None
        return tuple(out)
    raise ValueError(f"a {kind} cannot be set from the command line")


def apply(config: TransferConfig, items: Iterable[Override]) -> TransferConfig:
    """``config`` with each override set in order, its text parsed by the leaf's type and checked
    by the configuration; a one-line CLIError quotes what was typed."""
    for item in items:
        try:
            if dataclasses.is_dataclass(config.leaf(item.path)):
                raise ValueError(f"{item.path} is a group: set its fields ({item.path}.FIELD=V)")
            value = parse_value(item.text, config.leaf_type(item.path))
            config = config.replace(**{item.path: value})
        except (TypeError, ValueError) as err:
            raise CLIError(f"{item.typed}: {err}") from None
    return config
