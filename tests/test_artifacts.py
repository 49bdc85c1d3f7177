"""Checkpoints: round trip, config keys, corruption and half-written files are never loaded."""

from __future__ import annotations

import json
import os
import stat

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from dpt_jax.artifacts import (
    ArtifactError,
    StageCache,
    atomic_write_bytes,
    atomic_write_json,
    config_key,
    load,
    save,
)


@struct.dataclass
class _State:
    a: jax.Array
    b: dict


def _state(scale: float = 1.0) -> _State:
    return _State(a=jnp.arange(4.0) * scale, b={"w": jnp.ones((2, 3)) * scale})


def _template() -> _State:
    return jax.eval_shape(_state)


def test_round_trip_and_key(tmp_path):
    save(tmp_path / "s", _state(2.0), {"lr": 1})
    out = load(tmp_path / "s", _template(), {"lr": 1})
    np.testing.assert_array_equal(out.a, np.arange(4.0) * 2)
    np.testing.assert_array_equal(out.b["w"], np.full((2, 3), 2.0))
    with pytest.raises(ArtifactError, match="another configuration"):
        load(tmp_path / "s", _template(), {"lr": 2})


def test_config_key_is_canonical():
    assert config_key({"a": 1, "b": [1, 2]}) == config_key({"b": [1, 2], "a": 1})
    assert config_key({"a": 1}) != config_key({"a": 2})
    assert config_key({"x": np.arange(3)}) == config_key({"x": [0, 1, 2]})


def test_corrupted_bytes_are_refused(tmp_path):
    save(tmp_path / "s", _state(), {})
    data = bytearray((tmp_path / "s.msgpack").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (tmp_path / "s.msgpack").write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match="checksum"):
        load(tmp_path / "s", _template(), {})


def test_missing_metadata_means_incomplete(tmp_path):
    save(tmp_path / "s", _state(), {})
    (tmp_path / "s.json").unlink()  # as if killed between the data and the metadata write
    with pytest.raises(ArtifactError, match="incomplete"):
        load(tmp_path / "s", _template(), {})


def test_wrong_shapes_are_refused(tmp_path):
    save(tmp_path / "s", _state(), {})
    wrong = _State(a=jax.ShapeDtypeStruct((5,), jnp.float32), b=_template().b)
    with pytest.raises(ArtifactError, match="shapes"):
        load(tmp_path / "s", wrong, {})


def test_stage_cache_runs_once_and_retrains_corrupt(tmp_path):
    events, calls = [], []
    cache = StageCache(tmp_path, on_event=events.append)

    def compute():
        calls.append(1)
        return _state(3.0)

    first = cache.run("stage", {"k": 1}, compute, _template)
    second = cache.run("stage", {"k": 1}, compute, _template)
    assert len(calls) == 1 and "reused checkpoint" in events[-1]
    np.testing.assert_array_equal(first.a, second.a)
    cache.run("stage", {"k": 2}, compute, _template)  # another config: computed again
    assert len(calls) == 2
    meta = cache.path("stage", {"k": 1}).with_suffix(".json")
    doc = json.loads(meta.read_text())
    doc["sha256"] = "0" * 64
    meta.write_text(json.dumps(doc))
    cache.run("stage", {"k": 1}, compute, _template)
    assert len(calls) == 3 and "not used" in events[-1]


@pytest.mark.parametrize("umask, want", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_written_files_get_umask_permissions(tmp_path, umask, want):
    """results.json, tables, figures and checkpoints: 0o666 less the umask, not mkstemp's 0o600."""
    old = os.umask(umask)
    try:
        atomic_write_json(tmp_path / "results.json", {"a": 1})
        atomic_write_bytes(tmp_path / "figure.png", b"png")
        atomic_write_bytes(tmp_path / "figure.png", b"png again")  # replacing keeps the mode
        save(tmp_path / "ckpt", _state(), {})
    finally:
        os.umask(old)
    for name in ("results.json", "figure.png", "ckpt.msgpack", "ckpt.json"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == want, name
    assert (tmp_path / "figure.png").read_bytes() == b"png again"
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "ckpt.json",
        "ckpt.msgpack",
        "figure.png",
        "results.json",
    ]  # no temporary file left behind
