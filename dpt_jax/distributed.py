"""Scale-out with JAX's own runtime: a 1-D device mesh over the instance axis, and multi-host start.

Design notes: docs/design_notes/infrastructure.md#dpt_jaxdistributedpy
"""

from __future__ import annotations

import inspect
import math
import os
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

PyTree = Any
AXIS = "instances"
"""Name of the mesh axis the instance axis is sharded over."""

ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"


def distributed_settings(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    environ: Mapping[str, str] | None = None,
) -> dict[str, Any] | None:
    """The ``jax.distributed.initialize`` keyword arguments these settings ask for, or None.

    Explicit arguments win over ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` /
    ``JAX_PROCESS_ID``. With none of them but a multi-task Slurm or Open MPI launch, returns ``{}``
    (JAX detects the cluster itself). Raises ValueError naming a bad setting.
    """
    env = os.environ if environ is None else environ
    coordinator = coordinator or env.get(ENV_COORDINATOR) or None
    num_processes = _int_setting("num_processes", num_processes, env.get(ENV_NUM_PROCESSES))
    process_id = _int_setting("process_id", process_id, env.get(ENV_PROCESS_ID))
    given = {
        k: v
        for k, v in (
            ("coordinator_address", coordinator),
            ("num_processes", num_processes),
            ("process_id", process_id),
        )
        if v is not None
    }
    if given:
        if num_processes is not None and num_processes < 1:
            raise ValueError(f"num_processes must be >= 1, got {num_processes}")
        if process_id is not None and process_id < 0:
            raise ValueError(f"process_id must be >= 0, got {process_id}")
        if None not in (num_processes, process_id) and process_id >= num_processes:
            raise ValueError(f"process_id must be in [0, {num_processes - 1}], got {process_id}")
        return given
    for var in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
        if _int_setting(var, None, env.get(var)) not in (None, 0, 1):
            return {}
    return None


def _int_setting(name: str, value: int | None, env_value: str | None) -> int | None:
    if value is not None:
        return int(value)
    if env_value in (None, ""):
        return None
    try:
        return int(env_value)
    except ValueError as err:
        raise ValueError(f"{name} must be an integer, got {env_value!r}") from err


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    environ: Mapping[str, str] | None = None,
) -> bool:
    """Start JAX's distributed runtime if these settings (or the environment) ask for it.

    Returns True when the runtime is (now or already) initialized, False for a single-process run.
    Call it before anything touches a JAX device; afterwards it raises RuntimeError.
    """
    kwargs = distributed_settings(coordinator, num_processes, process_id, environ)
    if kwargs is None:
        return jax.distributed.is_initialized()
    if jax.distributed.is_initialized():
        return True
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise RuntimeError(
            "jax.distributed.initialize must run before anything touches a JAX device; "
            "call dpt_jax.distributed.initialize() first (before importing the environments)"
        )
    jax.distributed.initialize(**kwargs)
    return True


def is_primary() -> bool:
    """True on process 0, the one that writes results and artifacts."""
    return jax.process_index() == 0


def make_mesh(devices: list[Any] | None = None) -> Mesh:
    """A 1-D mesh named :data:`AXIS` over ``devices`` (default: all devices of all processes)."""
    devs = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devs, dtype=object), (AXIS,))


def instance_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (instance) axis split over the mesh, other axes replicated."""
    return NamedSharding(mesh, PartitionSpec(AXIS))


def padded_size(n: int, mesh: Mesh) -> int:
    """``n`` rounded up to a multiple of the mesh's device count."""
    d = mesh.devices.size
    return int(math.ceil(n / d) * d)


def leading_size(tree: PyTree) -> int:
    """Length of the shared leading axis of ``tree``'s leaves."""
    return int(jax.tree_util.tree_leaves(tree)[0].shape[0])


def pad(tree: PyTree, size: int) -> PyTree:
    """Grow the leading axis of every leaf to ``size`` by repeating its last entry."""

    def grow(x):
        extra = size - x.shape[0]
        if extra < 0:
            raise ValueError(f"cannot pad a leading axis of {x.shape[0]} down to {size}")
        if extra == 0:
            return x
        xp = jnp if _is_key(x) else np
        tail = xp.repeat(x[-1:], extra, axis=0)
        return xp.concatenate([x if xp is jnp else np.asarray(x), tail], axis=0)

    return jax.tree_util.tree_map(grow, tree)


def shard(tree: PyTree, mesh: Mesh) -> PyTree:
    """Place every leaf's leading axis (a multiple of the device count) on ``mesh``.

    Works with several processes: every process passes the same values and gets one global array.
    """
    sharding = instance_sharding(mesh)

    def place(x):
        if _is_key(x):
            impl = jax.random.key_impl(x)
            return jax.random.wrap_key_data(place(jax.random.key_data(x)), impl=impl)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

    return jax.tree_util.tree_map(place, tree)


def pad_and_shard(tree: PyTree, mesh: Mesh) -> tuple[PyTree, int]:
    """:func:`pad` to :func:`padded_size` and :func:`shard`; returns (tree, original size)."""
    n = leading_size(tree)
    return shard(pad(tree, padded_size(n, mesh)), mesh), n


def to_host(tree: PyTree, n: int | None = None) -> PyTree:
    """Fetch ``tree`` as numpy on every process (gathering across hosts), keeping ``[:n]``."""

    def fetch(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            x = multihost_utils.process_allgather(x, tiled=True)
        x = np.asarray(jax.device_get(x))
        return x if n is None else x[:n]

    return jax.tree_util.tree_map(fetch, tree)


def _shard_map() -> tuple[Callable, dict[str, bool]]:
    """``shard_map`` and the keyword that turns off its replication check (new and old JAX)."""
    try:
        from jax import shard_map as smap
    except ImportError:  # older jax
        from jax.experimental.shard_map import shard_map as smap
    names = inspect.signature(smap).parameters
    return smap, ({"check_vma": False} if "check_vma" in names else {"check_rep": False})


def map_sharded(
    fn: Callable[..., PyTree], mesh: Mesh, num_shared: int = 0
) -> Callable[..., PyTree]:
    """Jitted ``fn`` over the leading axis of its arguments, each device looping over its shard.

    The first ``num_shared`` arguments are not mapped: every item gets them whole. The mapped axis
    is split over ``mesh`` (a multiple of its device count: :func:`pad_and_shard`); the results are
    those of ``jax.jit(fn)(*item)`` item by item, bit for bit.
    """

    def local(*args: PyTree) -> PyTree:
        shared, mapped = args[:num_shared], args[num_shared:]
        return jax.lax.map(lambda item: fn(*shared, *item), mapped)

    smap, no_check = _shard_map()
    spec = PartitionSpec(AXIS)

    def run(*args: PyTree) -> PyTree:
        specs = (PartitionSpec(),) * num_shared + (spec,) * (len(args) - num_shared)
        return smap(local, mesh=mesh, in_specs=specs, out_specs=spec, **no_check)(*args)

    return jax.jit(run)


def _is_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)
