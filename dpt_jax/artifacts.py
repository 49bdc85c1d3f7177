"""Saving and loading trained state, and the one stage runner: a stage is run once per identity
and kept as an atomic, checksummed msgpack checkpoint that records its own structure.

Design notes: docs/design_notes/infrastructure.md#dpt_jaxartifactspy
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import importlib
import json
import os
import secrets
import sys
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


class Uncacheable(ValueError):
    """A stage argument has no identity by value (a function without a name, say)."""


def _jsonable(obj: Any) -> Any:
    ident = getattr(obj, "cache_identity", None)
    if callable(ident):
        return _jsonable(ident())
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.ndarray, jax.Array)):  # a random key by its raw bits
        key = jax.dtypes.issubdtype(obj.dtype, jax.dtypes.prng_key)
        return np.asarray(jax.random.key_data(obj) if key else obj).tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if callable(obj):
        raise Uncacheable(f"{getattr(obj, '__qualname__', obj)!r} is a function: no identity")
    return obj


def config_document(config: Any) -> Any:
    """``config`` (dataclasses, dicts, lists, numbers, arrays, keys, objects with a
    ``cache_identity()``) as plain JSON values: the form :func:`config_key` hashes."""
    return _jsonable(config)


def config_key(config: Any) -> str:
    """SHA-256 of ``config`` in canonical JSON (:func:`config_document`)."""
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


_TYPE_PACKAGES = ("dpt_jax", "optax", "flax")
"""Packages whose classes a checkpoint may name (any module already imported is allowed too)."""


def _describe(tree: Any, leaves: list[np.ndarray] | None) -> dict[str, Any]:
    """``tree``'s structure as JSON (types by name), its arrays appended to ``leaves`` in order
    (``leaves`` None: a static field, numbers by value)."""
    if tree is None or isinstance(tree, str):
        return {"k": "value", "v": tree}
    if isinstance(tree, dict):
        if not all(isinstance(k, str) for k in tree):
            raise ArtifactError(f"a stored dict needs string keys, got {list(tree)}")
        return {"k": "dict", "items": {k: _describe(v, leaves) for k, v in tree.items()}}
    if isinstance(tree, (list, tuple)):  # a namedtuple by its type's name
        kind = _type_name(type(tree)) if hasattr(type(tree), "_fields") else type(tree).__name__
        return {"k": "seq", "type": kind, "items": [_describe(v, leaves) for v in tree]}
    if dataclasses.is_dataclass(tree) and not isinstance(tree, type):
        fields, static = {}, {}
        for f in dataclasses.fields(tree):
            value = getattr(tree, f.name)
            if f.metadata.get("pytree_node", True):
                fields[f.name] = _describe(value, leaves)
            else:
                static[f.name] = _describe(value, None)
        return {"k": "dataclass", "type": _type_name(type(tree)), "fields": fields,
                "static": static}
    if leaves is None:  # a static field: by value in the description
        if not isinstance(tree, (bool, int, float)):
            raise ArtifactError(f"a static field {tree!r} cannot be stored")
        return {"k": "value", "v": tree}
    py = type(tree).__name__ if isinstance(tree, (bool, int, float)) else None
    x = np.asarray(tree)
    if x.dtype == object or jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        raise ArtifactError(f"cannot store a {type(tree).__name__} of {x.dtype}")
    leaves.append(x)
    return {"k": "leaf", "shape": list(x.shape), "dtype": str(x.dtype), "py": py}


def _type_name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _named(name: str) -> type:
    module, _, qualname = name.partition(":")
    obj: Any = sys.modules.get(module)
    if obj is None and module.split(".")[0] in _TYPE_PACKAGES:
        obj = importlib.import_module(module)
    for part in qualname.split(".") if obj is not None else ():
        obj = getattr(obj, part)
    if not isinstance(obj, type) or not (dataclasses.is_dataclass(obj) or hasattr(obj, "_fields")):
        raise ArtifactError(f"the checkpoint names {name}, not a dataclass or namedtuple")
    return obj


def _rebuild(desc: dict[str, Any], leaves: list[np.ndarray]) -> Any:
    """The tree :func:`_describe` described, its arrays taken from ``leaves`` (front first)."""
    kind = desc["k"]
    if kind == "value":
        return desc["v"]
    if kind == "dict":
        return {k: _rebuild(v, leaves) for k, v in desc["items"].items()}
    if kind == "seq":
        items, cls = [_rebuild(v, leaves) for v in desc["items"]], desc["type"]
        return items if cls == "list" else tuple(items) if cls == "tuple" else _named(cls)(*items)
    if kind == "dataclass":
        fields = {k: _rebuild(v, leaves) for k, v in desc["fields"].items()}
        static = {k: _rebuild(v, leaves) for k, v in desc["static"].items()}
        return _named(desc["type"])(**fields, **static)
    x = leaves.pop(0)
    if list(x.shape) != desc["shape"] or str(x.dtype) != desc["dtype"]:
        raise ArtifactError(
            f"an array of shape {list(x.shape)} {x.dtype} where {desc['shape']} "
            f"{desc['dtype']} was recorded"
        )
    return {"bool": bool, "int": int, "float": float}[desc["py"]](x) if desc["py"] else x


def to_bytes(tree: PyTree) -> bytes:
    """``tree`` (dataclasses, namedtuples, dicts, lists, arrays, numbers) as msgpack that
    records its own structure, shapes and dtypes (:func:`from_bytes` needs no template)."""
    leaves: list[np.ndarray] = []
    desc = _describe(jax.device_get(tree), leaves)
    return serialization.msgpack_serialize(
        {"tree": json.dumps(desc), "leaves": {str(i): x for i, x in enumerate(leaves)}}
    )


def from_bytes(data: bytes) -> PyTree:
    """The tree :func:`to_bytes` wrote; ArtifactError where the bytes do not hold one."""
    try:
        doc = serialization.msgpack_restore(data)
        leaves = [doc["leaves"][str(i)] for i in range(len(doc["leaves"]))]
        tree = _rebuild(json.loads(doc["tree"]), leaves)
    except ArtifactError:
        raise
    except Exception as err:  # msgpack, json and the rebuild raise assorted types
        raise ArtifactError(f"the stored tree cannot be rebuilt: {err!r}") from err
    if leaves:
        raise ArtifactError(f"{len(leaves)} stored array(s) beyond the recorded structure")
    return tree


def save(path: Path, tree: PyTree, identity: Any) -> None:
    """Checkpoint ``tree`` at ``path`` (``.msgpack`` + ``.json``) keyed by ``identity``."""
    from dpt_jax import __version__

    path = Path(path)
    data = to_bytes(tree)
    meta = {
        "key": config_key(identity),
        "sha256": hashlib.sha256(data).hexdigest(),
        "identity": _jsonable(identity),
        "dpt_jax_version": __version__,
        "written": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    }
    # Data first, metadata last: metadata present means the data it describes is complete.
    atomic_write_bytes(path.with_suffix(".msgpack"), data)
    atomic_write_json(path.with_suffix(".json"), meta)


def read_verified(path: Path, identity: Any) -> bytes:
    """The data bytes of the checkpoint at ``path``, after its checks: both files present, the
    checksum and the identity's key as recorded; else ArtifactError."""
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
    if meta.get("key") != config_key(identity):
        raise ArtifactError(f"checkpoint {path} was written for another identity")
    return data


def load(path: Path, identity: Any) -> PyTree:
    """The tree checkpointed at ``path`` for ``identity``, verified (:func:`read_verified`)."""
    return from_bytes(read_verified(path, identity))


MODES = ("compute", "load")
"""A stage without a valid checkpoint is computed and saved, or (``load``) :class:`MissingStage`."""


class MissingStage(ArtifactError):
    """A stage has no valid checkpoint and the cache may not compute it."""

    def __init__(self, name: str, path: Path | None, corrupt: bool = False):
        self.name, self.corrupt = name, corrupt
        why = "; the one there did not verify" if corrupt else ""
        super().__init__(f"stage {name!r} has no valid checkpoint ({path}{why})")


@dataclasses.dataclass(frozen=True)
class Stage:
    """A stage's output and its key: as a later stage's argument it enters that stage's identity
    by its key, and the compute receives its value."""

    name: str
    key: str | None
    """SHA-256 of the identity; None where an argument had none (nothing was cached)."""
    value: Any

    def cache_identity(self) -> dict[str, str]:
        """What a later stage's key hashes of this one."""
        if self.key is None:
            raise Uncacheable(f"stage {self.name!r} was not cached (an argument has no identity)")
        return {"stage": self.name, "key": self.key}


def bundle(name: str, build: Callable[..., Any], **stages: Stage) -> Stage:
    """One handle for several stages: value ``build(**values)``, key the hash of their keys."""
    keys = {k: s.key for k, s in stages.items()}
    key = None if None in keys.values() else config_key({"bundle": name, **keys})
    return Stage(name, key, build(**{k: s.value for k, s in stages.items()}))


@dataclasses.dataclass(frozen=True)
class StageRecord:
    """What :class:`StageCache` did for one stage (passed to its ``on_stage`` hook)."""

    name: str
    key: str | None
    status: str
    """``loaded`` or ``computed``."""
    seconds: float


class StageCache:
    """Run pipeline stages once per identity, checkpointed under ``directory``.

    :meth:`run` is the one stage runner. Checkpoints are read from ``directory`` and then from
    ``read_also`` (read-only folders, e.g. another run's batch phase), and written to
    ``directory`` (None: nothing kept). With several JAX processes, process 0 alone reads and
    writes and broadcasts what it read, so every process makes the same decision.
    ``on_event(msg)`` reports reuse and corrupt checkpoints (never loaded); ``on_stage(record)``
    gets a :class:`StageRecord` per stage.
    """

    def __init__(
        self,
        directory: Path | None,
        mode: str = "compute",
        on_event: Callable[[str], None] | None = None,
        on_stage: Callable[[StageRecord], None] | None = None,
        read_also: tuple[Path, ...] = (),
    ):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if directory is None and mode != "compute" and not read_also:
            raise ValueError(f"mode {mode!r} needs a directory")
        self.directory = None if directory is None else Path(directory)
        self.mode = mode
        self.read_also = tuple(Path(p) for p in read_also)
        self.on_event = on_event or (lambda msg: None)
        self.on_stage = on_stage or (lambda record: None)

    def reading(self, other: StageCache | None) -> StageCache:
        """This cache, reading ``other``'s folders too (after its own)."""
        more = () if other is None else (other.directory, *other.read_also)
        return self if other is None else StageCache(
            self.directory, self.mode, self.on_event, self.on_stage,
            self.read_also + tuple(d for d in more if d is not None))

    def run(self, name: str, fn: Callable[..., PyTree], *args: Any, version: int = 1,
            **aside: Any) -> Stage:
        """Stage ``name``: ``fn(*args, **aside)`` once per identity, or its checkpoint.

        The identity is ``name``, ``version`` (the stored format) and ``args`` by value
        (:func:`config_document`; a :class:`Stage` by its key, ``fn`` receiving its value);
        ``aside`` (progress bars, a mesh, a log) does not enter it and must not change the result.
        An argument without an identity (a function) leaves the stage uncached, said once.
        """
        start = time.perf_counter()
        try:
            identity = {"stage": name, "format": version, "args": _jsonable(list(args))}
            key = config_key(identity)
        except Uncacheable as err:
            identity, key = None, None
            self.on_event(f"{name}: not cached: {err}")
        data, corrupt = (None, False) if key is None else self._read(name, key, identity)
        if data is not None:
            out, status = from_bytes(data), "loaded"
        elif self.mode != "compute":
            raise MissingStage(name, self._paths(name, key)[0] if key else None, corrupt)
        else:
            values = [a.value if isinstance(a, Stage) else a for a in args]
            out, status = fn(*values, **aside), "computed"
            if key is not None and self.directory is not None and jax.process_index() == 0:
                save(self.directory / _file(name, key), out, identity)
        self.on_stage(StageRecord(name, key, status, time.perf_counter() - start))
        return Stage(name, key, out)

    def _paths(self, name: str, key: str) -> list[Path]:
        dirs = ([] if self.directory is None else [self.directory]) + list(self.read_also)
        return [d / _file(name, key) for d in dirs]

    def _read(self, name: str, key: str, identity: Any) -> tuple[bytes | None, bool]:
        """The first valid checkpoint's bytes (process 0's, on every process), and whether a
        corrupt one was passed over (reported, never loaded)."""
        data, corrupt = None, False
        for p in self._paths(name, key) if jax.process_index() == 0 else ():
            if data is None and p.with_suffix(".json").exists():
                try:
                    data = read_verified(p, identity)
                    from_bytes(data)
                    self.on_event(f"{name}: reused checkpoint {p.name} ({_written(p)})")
                except ArtifactError as err:
                    data, corrupt = None, True
                    self.on_event(f"{name}: checkpoint {p}: {err}; not used")
        return (_broadcast_bytes(data) if jax.process_count() > 1 else data), corrupt


def _file(name: str, key: str) -> str:
    return f"{name}-{key[:16]}"


def _written(path: Path) -> str:
    meta = json.loads(path.with_suffix(".json").read_text())  # verified just before
    return f"dpt_jax {meta.get('dpt_jax_version', '?')}, written {meta.get('written', '?')}"


def _broadcast_bytes(data: bytes | None) -> bytes | None:
    """Process 0's ``data`` on every process (None: it had none)."""
    from jax.experimental import multihost_utils

    size = int(multihost_utils.broadcast_one_to_all(np.int32(-1 if data is None else len(data))))
    if size < 0:
        return None
    buf = np.frombuffer(data, np.uint8) if data is not None else np.zeros(size, np.uint8)
    return np.asarray(multihost_utils.broadcast_one_to_all(buf), np.uint8).tobytes()
