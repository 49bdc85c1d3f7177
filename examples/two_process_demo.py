"""Two local CPU processes working as one JAX program (coordinator on 127.0.0.1).

    python examples/two_process_demo.py [--instances 5] [--steps 20] [--out FILE]

Two workers roll out the same Acrobot instances sharded across both processes and check the
result against an unsharded rollout; exit status 0 means both agreed.
On a cluster, launch one worker per host with the coordinator's address instead::

    python examples/two_process_demo.py --worker --coordinator HOST0:PORT --num-processes N \
        --process-id I

Design notes: docs/design_notes/experiments.md#examplestwo_process_demopy
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def launch(args: argparse.Namespace) -> int:
    """Start ``args.num_processes`` local workers and wait for them; returns the worst status."""
    coordinator = f"127.0.0.1:{free_port()}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env.pop("XLA_FLAGS", None)
    env["JAX_PLATFORMS"] = "cpu"
    procs = []
    for i in range(args.num_processes):
        cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--coordinator", coordinator]
        cmd += ["--num-processes", str(args.num_processes), "--process-id", str(i)]
        cmd += ["--instances", str(args.instances), "--steps", str(args.steps)]
        if args.out:
            cmd += ["--out", args.out]
        procs.append(subprocess.Popen(cmd, env=env))
    deadline = time.monotonic() + args.timeout
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=max(1.0, deadline - time.monotonic())))
        except subprocess.TimeoutExpired:
            p.kill()
            codes.append(124)
    return max(codes)


def worker(args: argparse.Namespace) -> int:
    """One process of the distributed program."""
    from dpt_jax import distributed

    distributed.initialize(args.coordinator, args.num_processes, args.process_id)

    import jax
    import numpy as np

    from dpt_jax.artifacts import StageCache
    from dpt_jax.envs import acrobot
    from dpt_jax.envs.core import batch_rollout

    env = acrobot.Acrobot()
    params = env.sample_params(jax.random.key(1), args.instances)
    keys = jax.random.split(jax.random.key(2), args.instances)

    def policy(k, obs):
        return jax.random.randint(k, (), 0, env.num_actions)

    run = jax.jit(lambda k, p: batch_rollout(env, policy, k, p, args.steps))
    mesh = distributed.make_mesh()
    placed, n = distributed.pad_and_shard((keys, params), mesh)
    sharded = distributed.to_host(run(*placed), n)
    local = distributed.to_host(run(keys, params))
    pairs = zip(jax.tree_util.tree_leaves(sharded), jax.tree_util.tree_leaves(local), strict=True)
    diff = max(
        float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))
        for a, b in pairs
    )
    # stage checkpoints: process 0 alone reads and writes, and broadcasts what it loads
    cache = StageCache(Path(tempfile.mkdtemp(prefix="demo")))
    returns = np.asarray(sharded.reward * sharded.valid).sum(axis=1).astype(np.float32)
    stage = {"instances": n, "seed": 1}
    cache.run("demo", lambda s: {"returns": jax.numpy.asarray(returns)}, stage)
    again = cache.run("demo", lambda s: {"returns": jax.numpy.full(n, np.nan)}, stage).value
    cache_ok = bool(np.array_equal(np.asarray(again["returns"]), returns))
    ok = diff <= 1e-5 and cache_ok
    if distributed.is_primary():
        doc = {
            "process_count": jax.process_count(),
            "devices": [str(d) for d in jax.devices()],
            "local_devices": [str(d) for d in jax.local_devices()],
            "instances": n,
            "padded_to": int(placed[0].shape[0]),
            "returns": returns.tolist(),
            "max_abs_diff_vs_unsharded": diff,
            "cache_broadcast_ok": cache_ok,
        }
        print(json.dumps(doc), flush=True)
        if args.out:
            with open(args.out, "w") as f:
                json.dump(doc, f)
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worker", action="store_true", help="run as one worker (internal)")
    p.add_argument("--coordinator", default=None, help="HOST:PORT of process 0 (workers)")
    p.add_argument("--num-processes", type=int, default=2, help="number of processes")
    p.add_argument("--process-id", type=int, default=None, help="this worker's index (workers)")
    p.add_argument("--instances", type=int, default=5, help="sampled Acrobot instances")
    p.add_argument("--steps", type=int, default=20, help="steps per rollout")
    p.add_argument("--out", default=None, help="JSON summary written by process 0")
    p.add_argument("--timeout", type=float, default=120.0, help="launcher: seconds to wait")
    args = p.parse_args(argv)
    return worker(args) if args.worker else launch(args)


if __name__ == "__main__":
    sys.exit(main())
