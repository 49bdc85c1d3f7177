"""Sharding the instance axis (dpt_jax.distributed): padding, placement, gathering, settings, and
sharded == unsharded on two forced CPU devices (subprocess: the device count is fixed at import)
and across two local processes (coordinator on 127.0.0.1)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpt_jax import distributed as dist

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str, tmp_path: Path, devices: int = 2, timeout: float = 240) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    env["JAX_PLATFORMS"] = "cpu"
    script = tmp_path / "worker.py"
    script.write_text(textwrap.dedent(code))
    proc = subprocess.run(
        [sys.executable, str(script)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]


def test_padded_size_rounds_up_to_the_devices_and_pad_repeats_the_last_instance():
    mesh = dist.make_mesh(jax.devices()[:1])
    assert dist.padded_size(5, mesh) == 5
    tree = {
        "a": np.arange(5.0),
        "b": np.arange(10).reshape(5, 2),
        "k": jax.random.split(jax.random.key(3), 5),
    }
    out = dist.pad(tree, 8)
    np.testing.assert_array_equal(out["a"], [0, 1, 2, 3, 4, 4, 4, 4])
    np.testing.assert_array_equal(out["b"][5:], [[8, 9]] * 3)
    kd = np.asarray(jax.random.key_data(out["k"]))
    np.testing.assert_array_equal(kd[:5], np.asarray(jax.random.key_data(tree["k"])))
    np.testing.assert_array_equal(kd[5:], np.repeat(kd[4:5], 3, axis=0))
    with pytest.raises(ValueError, match="cannot pad"):
        dist.pad(tree, 3)

    class _Mesh:  # padded_size only reads the device count
        devices = np.empty(4, object)

    assert [dist.padded_size(n, _Mesh) for n in (0, 1, 4, 5, 9)] == [0, 4, 4, 8, 12]


def test_single_device_shard_round_trip_keeps_values_and_keys():
    mesh = dist.make_mesh()
    keys = jax.random.split(jax.random.key(0), 3)
    x = jnp.arange(6.0).reshape(3, 2)
    (k2, x2), n = dist.pad_and_shard((keys, x), mesh)
    assert n == 3 and x2.sharding.spec == jax.sharding.PartitionSpec(dist.AXIS)
    assert jnp.issubdtype(k2.dtype, jax.dtypes.prng_key)
    np.testing.assert_array_equal(dist.to_host(x2, n), np.asarray(x))
    np.testing.assert_array_equal(
        np.asarray(jax.random.key_data(k2))[:n], np.asarray(jax.random.key_data(keys))
    )


def test_settings_from_arguments_and_environment():
    assert dist.distributed_settings(environ={}) is None
    assert dist.distributed_settings(environ={"SLURM_NTASKS": "1"}) is None
    assert dist.distributed_settings(environ={"SLURM_NTASKS": "4"}) == {}
    env = {"JAX_COORDINATOR_ADDRESS": "h0:1234", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "2"}
    assert dist.distributed_settings(environ=env) == {
        "coordinator_address": "h0:1234",
        "num_processes": 4,
        "process_id": 2,
    }
    assert dist.distributed_settings("h1:99", 2, 0, environ=env) == {
        "coordinator_address": "h1:99",
        "num_processes": 2,
        "process_id": 0,
    }
    with pytest.raises(ValueError, match="process_id must be in \\[0, 1\\]"):
        dist.distributed_settings("h:1", 2, 2, environ={})
    with pytest.raises(ValueError, match="num_processes must be >= 1"):
        dist.distributed_settings("h:1", 0, 0, environ={})
    with pytest.raises(ValueError, match="num_processes must be an integer"):
        dist.distributed_settings(environ={"JAX_NUM_PROCESSES": "two"})


def test_initialize_without_settings_is_single_process_and_late_call_is_refused():
    assert dist.initialize(environ={}) is False
    assert dist.is_primary() and jax.process_count() == 1
    jnp.zeros(1).block_until_ready()  # the backend is now up: a late initialize must refuse
    with pytest.raises(RuntimeError, match="before anything touches a JAX device"):
        dist.initialize("127.0.0.1:1", 2, 0, environ={})


_TWO_DEVICES = """
import sys
import jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, "tests")
import probe_envs as pe
from dpt_jax import distributed as dist
from dpt_jax.envs import acrobot
from dpt_jax.envs.core import batch_rollout, stack_trees
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.batch import train_experts
from dpt_jax.transfer.config import BatchConfig

assert jax.device_count() == 2
mesh = dist.make_mesh()
out = {}

# batch_rollout over 5 sampled Acrobot instances, padded to 6 on 2 devices
env = acrobot.Acrobot()
params = env.sample_params(jax.random.key(1), 5)
keys = jax.random.split(jax.random.key(2), 5)
policy = lambda k, obs: jax.random.randint(k, (), 0, env.num_actions)
run = jax.jit(lambda k, p: batch_rollout(env, policy, k, p, 12))
ref = run(keys, params)
placed, n = dist.pad_and_shard((keys, params), mesh)
assert placed[0].shape == (6,) and n == 5
res = run(*placed)
assert res.obs.sharding.spec == jax.sharding.PartitionSpec(dist.AXIS), res.obs.sharding
assert len(res.obs.sharding.device_set) == 2
got = dist.to_host(res, n)
for name in ("obs", "reward", "next_obs", "valid", "fault", "action"):
    out["rollout_" + name] = (np.asarray(getattr(ref, name)), getattr(got, name))

# the experts' stage on 3 probe instances (padded to 4), reward normalization on
probes = stack_trees([pe.one_step_action_reward((1.0, 0.0, -1.0)), pe.two_step_chain(1.0),
                      pe.action_chain()])
names = ("a", "b", "c")
dom = Domain("probe", pe.TabularProbe(), probes, names, probes, names, None,
             normalize_rewards=True)
cfg = DDQNConfig(hidden=(8,), num_episodes=12, batch_size=4, learning_starts=2, train_every=1,
                 updates_per_block=2, buffer_capacity=64)
batch_cfg = BatchConfig(ddqn=cfg, bnn_max_transitions=30)
a = jax.device_get(train_experts(dom, jax.random.key(0), batch_cfg))
b = jax.device_get(train_experts(dom, jax.random.key(0), batch_cfg, mesh=mesh))
for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves(b),
                        strict=True):
    name = jax.tree_util.keystr(path)
    if "train_seconds" not in name:
        out["experts" + name] = (np.asarray(x), np.asarray(y))
assert float(np.max(np.abs(a.episode_returns))) > 0  # the probes pay something
assert int(np.asarray(a.bnn_data.valid).sum()) > 0  # the BNN's rows, gathered on the mesh too
np.savez(sys.argv[0] + ".npz", **{k + "|ref": v[0] for k, v in out.items()},
         **{k + "|got": v[1] for k, v in out.items()})
"""


@pytest.mark.slow  # 33 s; by default the two-process test below shards a rollout across devices
def test_sharded_equals_unsharded_on_two_cpu_devices(tmp_path):
    _run(_TWO_DEVICES, tmp_path)
    data = np.load(tmp_path / "worker.py.npz")
    names = sorted({k.split("|")[0] for k in data.files})
    assert any(n.startswith("rollout_") for n in names) and any("q_params" in n for n in names)
    for name in names:
        ref, got = data[name + "|ref"], data[name + "|got"]
        assert ref.shape == got.shape, name
        if name.startswith("experts") and "q_params" not in name:
            # The experts' transitions, returns and statistics: bitwise (same actions); only
            # their vmapped Q-network updates round otherwise with another per-device batch.
            np.testing.assert_array_equal(got, ref, err_msg=name)
        else:
            np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6, err_msg=name)
    # the padded rollout really moved: per-instance returns differ across instances
    assert np.unique(data["rollout_obs|ref"][:, -1, 0]).size == 5


_TEST_PHASE_TWO_DEVICES = """
import sys
import jax, jax.numpy as jnp, numpy as np
from flax import struct
from dpt_jax import distributed as dist
from dpt_jax.envs.core import batch_rollout, stack_trees
from dpt_jax.learn import bnn, ddqn, policy
from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer import methods
from dpt_jax.transfer.config import EvalConfig
from dpt_jax.transfer.families import navigation_domain
from dpt_jax.transfer.model_env import ModelEnv, ModelParams

assert jax.device_count() == 2
mesh = dist.make_mesh()
domain = navigation_domain()
env = domain.env
bnn_cfg, pol_cfg = BNNConfig(hidden=(8,), latent_dim=2, num_samples=2), PolicyConfig(hidden=(8,))
cfg = EvalConfig(
    update_every=5, max_updates=3, epsilon=0.1, infer_steps=2,
    hipmdp_ddqn=DDQNConfig(hidden=(16,), num_episodes=1, buffer_capacity=300),
    hipmdp_model_samples=2,
)
# Untrained artifacts (numerics, not quality): a BNN and pi initialized on random transitions.
policy_fn = lambda k, obs: jax.random.randint(k, (), 0, env.num_actions)
traj = batch_rollout(env, policy_fn, jax.random.split(jax.random.key(0), 2), domain.train_params)
bnn_state = bnn.init(jax.random.key(1), bnn_cfg, bnn.TransitionData.from_trajectory(traj),
                     env.num_actions, 2)
inputs = jnp.concatenate([traj.obs.reshape(-1, 2), jnp.zeros((200, 2)) + bnn_state.latents[0]], 1)
pol = stack_trees([policy.init(jax.random.key(2), pol_cfg, inputs, env.num_actions,
                                latent_dim=2)])


@struct.dataclass
class Part:
    policy_state: object = None
    reward_norm: object = None


@struct.dataclass
class Art:  # the fields of BatchArtifacts the methods read, as a pytree argument
    bnn_state: object
    distill: Part
    experts: Part


art = Art(bnn_state=bnn_state, distill=Part(policy_state=pol),
          experts=Part(reward_norm=jnp.asarray([[0.0, 1.0]] * 2)))
out = {}
leaves = lambda t: jax.tree_util.tree_leaves_with_path(jax.device_get(t))

# Test phase: 3 episodes (padded to 4), item by item and map_sharded.
n = 3
keys = jax.random.split(jax.random.key(1), n)
params = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, x[:1]]), domain.test_params)
placed, size = dist.pad_and_shard((keys, params), mesh)
assert size == n and placed[0].shape == (4,)
fns = {  # the artifacts are the episodes' first argument, shared by every item
    "DPT": methods.dpt(domain.env, cfg, bnn_cfg),
    "HiP-MDP": methods.hipmdp(domain.env, cfg, bnn_cfg, domain.model_reward),
}

# A HiP-MDP plan on the model at 3 latents, whose DDQN weights show every last bit (64 units:
# wide enough that XLA sums a batched minibatch in another order).
model = ModelEnv(domain.env, bnn_cfg, domain.model_reward, num_samples=2)
trainer = ddqn.make_train(DDQNConfig(hidden=(64,), num_episodes=1, buffer_capacity=300), model)
norm = jnp.mean(art.experts.reward_norm, axis=0)


def plan(k, w):
    mp = ModelParams(bnn_state=art.bnn_state, w=w)
    return trainer.train_units(trainer.init(k, mp), k, mp, norm, 2)[0].online_params


w = bnn.latent_mean(art.bnn_state) + jax.random.normal(jax.random.key(2), (n, bnn_cfg.latent_dim))
fns["plan"] = plan
args = {m: (keys, params) for m in ("DPT", "HiP-MDP")}
args["plan"] = (keys, w)
for name, fn in fns.items():
    shared = () if name == "plan" else (art,)
    one = jax.jit(fn)
    ref = [jax.device_get(one(*shared, *[jax.tree_util.tree_map(lambda x: x[i], a)
                                         for a in args[name]]))
           for i in range(n)]
    ref = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *ref)
    xs, _ = dist.pad_and_shard(args[name], mesh)
    got = dist.to_host(dist.map_sharded(fn, mesh, num_shared=len(shared))(*shared, *xs), n)
    for (path, x), (_, y) in zip(leaves(ref), leaves(got), strict=True):
        out[name + jax.tree_util.keystr(path)] = (np.asarray(x), np.asarray(y))
    if name == "plan":
        vm = dist.to_host(jax.jit(jax.vmap(fn))(*xs), n)
        for (path, x), (_, y) in zip(leaves(ref), leaves(vm), strict=True):
            out["vmapped_plan" + jax.tree_util.keystr(path)] = (np.asarray(x), np.asarray(y))
np.savez(sys.argv[0] + ".npz", **{k + "|ref": v[0] for k, v in out.items()},
         **{k + "|got": v[1] for k, v in out.items()})
"""


@pytest.mark.slow  # 90 s of compiling in a two-device subprocess
def test_map_sharded_is_bitwise_the_unsharded_run_and_vmap_only_close(tmp_path):
    """What holds on two CPU devices, for the README's sharding sentence.

    :func:`map_sharded`: DPT and HiP-MDP episodes (3, padded to 4) and the DDQN weights after
    a HiP-MDP plan are bitwise those of ``jax.jit(fn)`` item by item. ``jax.jit(jax.vmap(plan))``
    on the same sharded inputs gives those weights only up to float reassociation (the ulps that
    HiP-MDP's DDQN planning amplifies into other actions).
    """
    _run(_TEST_PHASE_TWO_DEVICES, tmp_path, timeout=240)
    data = np.load(tmp_path / "worker.py.npz")
    names = sorted({k.split("|")[0] for k in data.files})
    groups = {g: [n for n in names if n.startswith(g)] for g in ("DPT", "HiP-MDP", "plan")}
    assert all(groups.values()), groups
    for name in [n for g in groups.values() for n in g]:
        np.testing.assert_array_equal(data[name + "|got"], data[name + "|ref"], err_msg=name)
    assert np.unique(data["HiP-MDP.action|ref"], axis=0).shape[0] > 1  # episodes differ
    vm = [n for n in names if n.startswith("vmapped_plan")]
    assert vm
    for name in vm:
        np.testing.assert_allclose(
            data[name + "|got"], data[name + "|ref"], rtol=1e-4, atol=1e-6, err_msg=name
        )
    # Not vacuous: vmap's batched code really rounds otherwise (design_notes/infrastructure.md).
    assert any(not np.array_equal(data[n + "|got"], data[n + "|ref"]) for n in vm)


@pytest.mark.slow
def test_two_local_processes_agree_with_unsharded(tmp_path):
    out = tmp_path / "demo.json"
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env["PYTHONPATH"] = str(ROOT)  # the checkout's dpt_jax in the launcher and its workers
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "two_process_demo.py")]
        + f"--instances 3 --steps 5 --out {out} --timeout 200".split(),
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    doc = json.loads(out.read_text())
    assert doc["process_count"] == 2 and len(doc["devices"]) == 2
    assert len(doc["local_devices"]) == 1
    assert doc["instances"] == 3 and doc["padded_to"] == 4
    assert doc["max_abs_diff_vs_unsharded"] <= 1e-5
    assert doc["cache_broadcast_ok"] is True
