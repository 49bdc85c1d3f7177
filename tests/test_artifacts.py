"""Checkpoints and the stage runner: round trip without a template, keys by value, corruption,
half-written files and payloads that do not fit their recorded structure are never loaded."""

from __future__ import annotations

import hashlib
import json
import os
import stat

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization, struct

from dpt_jax.artifacts import (
    ArtifactError,
    MissingStage,
    StageCache,
    atomic_write_bytes,
    atomic_write_json,
    config_key,
    load,
    save,
)
from dpt_jax.transfer.episode_runs import MethodResults


@struct.dataclass
class _State:
    a: jax.Array
    b: dict
    n: int = struct.field(pytree_node=False, default=3)


def _state(scale: float = 1.0) -> _State:
    return _State(a=jnp.arange(4.0) * scale, b={"w": jnp.ones((2, 3)) * scale, "none": None})


def test_round_trip_without_a_template_and_key(tmp_path):
    save(tmp_path / "s", _state(2.0), {"lr": 1})
    out = load(tmp_path / "s", {"lr": 1})
    assert isinstance(out, _State) and out.n == 3 and out.b["none"] is None
    np.testing.assert_array_equal(out.a, np.arange(4.0) * 2)
    np.testing.assert_array_equal(out.b["w"], np.full((2, 3), 2.0))
    with pytest.raises(ArtifactError, match="another identity"):
        load(tmp_path / "s", {"lr": 2})


def test_plain_dataclasses_tuples_and_python_numbers_come_back_as_they_were(tmp_path):
    res = MethodResults(
        returns=np.arange(6, dtype=np.float32).reshape(2, 3), compute_s=np.ones((2, 3)),
        rewards=np.zeros((2, 3, 4)), faults=np.zeros((2, 3), bool), compile_s=1.25,
        paths=(np.ones((2, 2), np.float32), None),
    )
    save(tmp_path / "r", {"DPT": res}, {})
    back = load(tmp_path / "r", {})["DPT"]
    assert back.compile_s == 1.25 and isinstance(back.compile_s, float)
    assert back.paths[1] is None and back.returns.dtype == np.float32
    np.testing.assert_array_equal(back.paths[0], res.paths[0])


def test_config_key_is_canonical_and_a_function_has_none():
    assert config_key({"a": 1, "b": [1, 2]}) == config_key({"b": [1, 2], "a": 1})
    assert config_key({"a": 1}) != config_key({"a": 2})
    assert config_key({"x": np.arange(3)}) == config_key({"x": [0, 1, 2]})
    assert config_key(jax.random.key(1)) != config_key(jax.random.key(2))
    with pytest.raises(ValueError, match="function"):
        config_key({"f": lambda x: x})


def _flip_a_byte(path) -> None:
    data = bytearray(path.with_suffix(".msgpack").read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.with_suffix(".msgpack").write_bytes(bytes(data))


def _wrong_shape(path) -> None:
    """Arrays that do not fit the recorded structure, under a consistent checksum."""
    doc = serialization.msgpack_restore(path.with_suffix(".msgpack").read_bytes())
    doc["leaves"]["0"] = np.zeros(5, np.float32)  # the description says (4,)
    data = serialization.msgpack_serialize(doc)
    path.with_suffix(".msgpack").write_bytes(data)
    meta = json.loads(path.with_suffix(".json").read_text())
    meta["sha256"] = hashlib.sha256(data).hexdigest()
    path.with_suffix(".json").write_text(json.dumps(meta))


@pytest.mark.parametrize("damage, match", [
    (_flip_a_byte, "checksum"),
    (lambda p: p.with_suffix(".json").unlink(), "incomplete"),  # killed between the two writes
    (_wrong_shape, "shape"),
])
def test_a_damaged_checkpoint_is_refused(tmp_path, damage, match):
    save(tmp_path / "s", _state(), {})
    damage(tmp_path / "s")
    with pytest.raises(ArtifactError, match=match):
        load(tmp_path / "s", {})


def test_stage_cache_runs_once_keys_by_arguments_and_retrains_corrupt(tmp_path):
    events, calls, records = [], [], []
    cache = StageCache(tmp_path, on_event=events.append, on_stage=records.append)

    def compute(k, scale):
        calls.append(k)
        return _state(scale)

    first = cache.run("stage", compute, 1, 3.0)
    second = cache.run("stage", compute, 1, 3.0)
    assert calls == [1] and "reused checkpoint" in events[-1] and first.key == second.key
    assert [r.status for r in records] == ["computed", "loaded"]
    np.testing.assert_array_equal(first.value.a, second.value.a)
    cache.run("stage", compute, 2, 3.0)  # another argument: computed again
    cache.run("stage", compute, 1, 3.0, version=2)  # another format: computed again
    assert calls == [1, 2, 1]
    # a later stage keys on an upstream stage's key, and its compute gets the value
    down = cache.run("down", lambda up: {"sum": jnp.sum(up.a)}, first)
    assert float(down.value["sum"]) == 18.0
    meta = tmp_path / f"stage-{first.key[:16]}.json"
    doc = json.loads(meta.read_text())
    doc["sha256"] = "0" * 64
    meta.write_text(json.dumps(doc))
    cache.run("stage", compute, 1, 3.0)
    assert calls == [1, 2, 1, 1] and any("not used" in e for e in events)
    # a read-only cache never computes; one reading another's folder finds its stages
    with pytest.raises(MissingStage, match="stage"):
        StageCache(tmp_path, mode="load").run("stage", compute, 9, 3.0)
    other = StageCache(tmp_path / "other").reading(StageCache(tmp_path, mode="load"))
    other.run("stage", compute, 2, 3.0)
    assert calls == [1, 2, 1, 1] and not (tmp_path / "other").exists()
    with pytest.raises(ValueError, match="mode"):
        StageCache(tmp_path, mode="sometimes")


def test_an_argument_without_an_identity_is_computed_and_not_kept(tmp_path):
    events = []
    cache = StageCache(tmp_path, on_event=events.append)
    out = cache.run("f", lambda g: {"x": np.asarray(g(2.0))}, lambda v: v * 2)
    assert out.key is None and float(out.value["x"]) == 4.0 and not list(tmp_path.iterdir())
    assert "not cached" in events[-1]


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


def test_a_crash_keeps_the_stages_before_it_and_the_rerun_resumes_there(tmp_path):
    calls = []

    def first(k):
        calls.append("first")
        return {"w": np.arange(3.0) * k}

    def second(up, *, crash):
        calls.append("second")
        if crash:
            raise RuntimeError("killed")
        return {"sum": np.sum(up["w"])}

    def pipeline(crash):
        cache = StageCache(tmp_path)
        up = cache.run("first", first, 2.0)
        return cache.run("second", second, up, crash=crash).value  # crash: aside, in no key

    with pytest.raises(RuntimeError, match="killed"):
        pipeline(crash=True)
    assert calls == ["first", "second"] and len(list(tmp_path.glob("first-*.json"))) == 1
    assert float(pipeline(crash=False)["sum"]) == 6.0
    assert calls == ["first", "second", "second"]  # the first stage was loaded, not recomputed
