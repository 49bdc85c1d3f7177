"""Saving and loading trained state: atomic msgpack checkpoints keyed by their configuration.

Design notes: docs/design_notes/infrastructure.md#dpt_jaxartifactspy
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
import secrets
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import serialization

PyTree = Any


class ArtifactError(RuntimeError):
    """A checkpoint is missing, corrupted, or does not match what the caller expected."""


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.ndarray, jax.Array)):
        return np.asarray(obj).tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    return obj


def config_document(config: Any) -> Any:
    """``config`` (dataclasses, dicts, lists, numbers, arrays) as plain JSON values: the form
    :func:`config_key` hashes and results.json records."""
    return _jsonable(config)


def config_key(config: Any) -> str:
    """SHA-256 of ``config`` (dataclasses, dicts, lists, numbers, arrays) in canonical JSON."""
    text = json.dumps(_jsonable(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see either the old file or the whole new one.

    The file gets the permissions ``open(path, "w")`` would give it (``0o666`` less the umask).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
        try:
            fd = os.open(tmp, flags, 0o666)
            break
        except FileExistsError:
            continue
    else:  # pragma: no cover - 100 collisions of 64 random bits
        raise FileExistsError(f"no free temporary name beside {path}")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    """Atomically write ``obj`` as indented JSON."""
    atomic_write_bytes(Path(path), (json.dumps(_jsonable(obj), indent=1) + "\n").encode())


def save(path: Path, tree: PyTree, config: Any) -> None:
    """Checkpoint ``tree`` at ``path`` (``.msgpack`` + ``.json``) keyed by ``config``."""
    from dpt_jax import __version__

    path = Path(path)
    data = serialization.to_bytes(jax.device_get(tree))
    meta = {
        "key": config_key(config),
        "sha256": hashlib.sha256(data).hexdigest(),
        "config": _jsonable(config),
        "dpt_jax_version": __version__,
        "written": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    }
    # Data first, metadata last: metadata present means the data it describes is complete.
    atomic_write_bytes(path.with_suffix(".msgpack"), data)
    atomic_write_json(path.with_suffix(".json"), meta)


def _shape(x: Any) -> tuple[int, ...]:
    return tuple(x.shape) if hasattr(x, "shape") else np.shape(x)


def load(path: Path, template: PyTree, config: Any) -> PyTree:
    """Load the checkpoint at ``path`` into the structure of ``template``.

    Raises ``ArtifactError`` if either file is missing, the checksum or configuration key differs,
    or the stored tree does not fit ``template``.
    """
    path = Path(path)
    meta_path, data_path = path.with_suffix(".json"), path.with_suffix(".msgpack")
    if not meta_path.exists() or not data_path.exists():
        raise ArtifactError(f"checkpoint {path} is incomplete or missing")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ArtifactError(f"checkpoint metadata {meta_path} is corrupted: {err}") from err
    data = data_path.read_bytes()
    if hashlib.sha256(data).hexdigest() != meta.get("sha256"):
        raise ArtifactError(f"checkpoint {data_path} is corrupted (checksum mismatch)")
    if meta.get("key") != config_key(config):
        raise ArtifactError(f"checkpoint {path} was written for another configuration")
    try:
        restored = serialization.from_bytes(template, data)
    except Exception as err:  # msgpack and flax raise assorted types on malformed input
        raise ArtifactError(
            f"checkpoint {data_path} does not match the expected state: {err}"
        ) from err
    want = jax.tree_util.tree_map(_shape, template)
    got = jax.tree_util.tree_map(_shape, restored)
    if want != got:
        raise ArtifactError(f"checkpoint {data_path} has shapes {got}, expected {want}")
    return restored


MODES = ("compute", "load", "probe")
"""What :class:`StageCache` does with a stage that has no valid checkpoint: compute it (and
save it), or raise :class:`MissingStage` (``load``: the caller needs trained stages; ``probe``:
the caller asks whether they exist and never computes)."""


class MissingStage(ArtifactError):
    """A stage has no valid checkpoint and the cache may not compute it."""

    def __init__(self, name: str, path: Path | None):
        self.name = name
        super().__init__(f"stage {name!r} has no valid checkpoint ({path})")


@dataclasses.dataclass(frozen=True)
class StageRecord:
    """What :class:`StageCache` did for one stage (passed to its ``on_stage`` hook)."""

    name: str
    """The stage's name."""
    key: str
    """The stage's key (the SHA-256 of its identity)."""
    status: str
    """``loaded`` or ``computed``."""
    seconds: float
    """Wall seconds of the load, or of the computation and its save."""
    meta: dict[str, Any]
    """The checkpoint's metadata (format, dpt_jax version, date written); {} without a file."""


class StageCache:
    """Run pipeline stages once per identity, checkpointed under ``directory``.

    :meth:`run` returns a stage's pytree: loaded from a valid checkpoint of its identity (structure
    from ``template()``), else computed by ``compute()`` and saved (``mode="compute"``) or refused
    with :class:`MissingStage`. ``on_event(msg)`` reports a corrupt checkpoint (never loaded);
    ``on_stage(record)`` gets a :class:`StageRecord` per stage; ``directory=None`` keeps nothing.
    """

    def __init__(
        self,
        directory: Path | None,
        mode: str = "compute",
        on_event: Callable[[str], None] | None = None,
        on_stage: Callable[[StageRecord], None] | None = None,
    ):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if directory is None and mode != "compute":
            raise ValueError(f"mode {mode!r} needs a directory")
        self.directory = None if directory is None else Path(directory)
        self.mode = mode
        self.on_event = on_event or (lambda msg: None)
        self.on_stage = on_stage or (lambda record: None)

    def path(self, name: str, identity: Any) -> Path | None:
        """Checkpoint path (without suffix) of stage ``name`` with ``identity``."""
        if self.directory is None:
            return None
        return self.directory / f"{name}-{config_key(identity)[:16]}"

    def has(self, name: str, identity: Any) -> bool:
        """True when a complete checkpoint for ``(name, identity)`` exists (not yet verified)."""
        p = self.path(name, identity)
        return p is not None and p.with_suffix(".json").exists() and (
            p.with_suffix(".msgpack").exists()
        )

    def try_load(self, name: str, identity: Any, template: Callable[[], PyTree]) -> PyTree | None:
        """The valid checkpoint of ``(name, identity)``, else None (absent, or corrupt:
        reported)."""
        if not self.has(name, identity):
            return None
        p = self.path(name, identity)
        try:
            out = load(p, template(), identity)
        except ArtifactError as err:
            self.on_event(f"{name}: {err}; not used")
            return None
        self.on_event(f"{name}: reused checkpoint {p.name} ({describe(read_meta(p))})")
        return out

    def store(self, name: str, identity: Any, tree: PyTree) -> None:
        """Checkpoint ``tree`` as stage ``name`` with ``identity`` (nothing without a
        directory)."""
        p = self.path(name, identity)
        if p is not None:
            save(p, tree, identity)

    def run(
        self,
        name: str,
        identity: Any,
        compute: Callable[[], PyTree],
        template: Callable[[], PyTree],
    ) -> PyTree:
        """Load stage ``name`` for ``identity`` if checkpointed and valid, else (mode
        ``compute``) compute and save it, else raise :class:`MissingStage`."""
        start = time.perf_counter()
        out = self.try_load(name, identity, template)
        if out is not None:
            status = "loaded"
        elif self.mode != "compute":
            raise MissingStage(name, self.path(name, identity))
        else:
            out = compute()
            self.store(name, identity, out)
            status = "computed"
        p = self.path(name, identity)
        meta = read_meta(p) if p is not None and p.with_suffix(".json").exists() else {}
        self.on_stage(StageRecord(
            name, config_key(identity), status, time.perf_counter() - start, meta
        ))
        return out


def read_meta(path: Path) -> dict[str, Any]:
    """The metadata of the checkpoint at ``path`` (without suffix); {} if unreadable."""
    try:
        return json.loads(Path(path).with_suffix(".json").read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return {}


def describe(meta: dict[str, Any]) -> str:
    """``format F, dpt_jax V, written DATE`` of a checkpoint's metadata."""
    fmt = meta.get("config", {}).get("format") if isinstance(meta.get("config"), dict) else None
    return (
        f"format {fmt if fmt is not None else '?'}, dpt_jax {meta.get('dpt_jax_version', '?')}, "
        f"written {meta.get('written', '?')}"
    )
