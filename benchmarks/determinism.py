"""Which XLA CPU settings change the numbers, and what they cost.

    python -m benchmarks.determinism [--quick] [--domain navigation] [--settings host,avx2,...]
                                     [--against other_machine.json] [--out FILE]

Design notes: docs/design_notes/benchmarks.md#benchmarksdeterminismpy
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import timing
from experiments import cli, shutdown

# name -> XLA_FLAGS: the host's own code, instruction-set caps of XLA's generated code, and the
# dots kept out of YNNPACK (whose kernels are chosen at run time by the processor; docs/results.md).
NO_YNN = "--xla_cpu_experimental_ynn_fusion_type="
SETTINGS: dict[str, str] = {
    "host": "",
    "avx2": "--xla_cpu_max_isa=AVX2",
    "avx": "--xla_cpu_max_isa=AVX",
    "sse4_2": "--xla_cpu_max_isa=SSE4_2",
    "no_ynn": NO_YNN,
    "no_ynn_avx2": f"{NO_YNN} --xla_cpu_max_isa=AVX2",
}
ROUNDING_RTOL = 1e-6  # a few float32 ulps: the same sums in another order
_CHILD = "import json, sys; from benchmarks.determinism import child; " \
         "print(json.dumps(child(sys.argv[1], int(sys.argv[2]))))"


def fingerprint(tree: Any) -> dict[str, Any]:
    """A pytree's sha256 over its leaves' bytes, and a sample of its values (for the rounding
    test: the leaves themselves are too large to keep)."""
    import jax

    leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]
    digest = hashlib.sha256()
    for a in leaves:
        digest.update(a.dtype.str.encode() + str(a.shape).encode() + a.tobytes())
    flat = np.concatenate([a.ravel().astype(np.float64) for a in leaves]) if leaves else []
    sample = np.asarray(flat)[:: max(1, len(flat) // 4096)]
    return {"sha256": digest.hexdigest(), "sample": sample.tolist()}


def compare(a: dict[str, Any], b: dict[str, Any]) -> str:
    """``identical``, ``rounding`` or ``differs``: fingerprint ``b`` against ``a``."""
    if a["sha256"] == b["sha256"]:
        return "identical"
    x, y = np.asarray(a["sample"]), np.asarray(b["sample"])
    if x.shape == y.shape and np.allclose(x, y, rtol=ROUNDING_RTOL, atol=1e-30):
        return "rounding"
    return "differs"


def child(domain: str, seed: int) -> dict[str, Any]:
    """The capped pipeline (``pipeline.run``) here: every stage's and method's fingerprint."""
    import importlib

    from dpt_jax.transfer.pipeline import run

    spec = importlib.import_module(f"experiments.{domain}").SPEC
    start = time.perf_counter()
    # force: capped budgets, whose experts need not learn (fingerprints, not scores)
    out = run(spec.build_domain(None, None), spec.config.quick(), seed=seed, force=True)
    art, ex = out.artifacts, out.artifacts.experts
    parts = {  # every array a stage keeps but its seconds, and each method's returns
        "experts": (ex.q_params, ex.episode_returns, ex.bnn_data, ex.psi), "bnn": art.bnn_state,
        "policy": art.distill.policy_state.params,
        "pca": (art.pca.latents, art.pca.policy_state.params),
        **{m: r.returns for m, r in out.default.methods.items()},
    }
    return {"seconds": time.perf_counter() - start,
            "fingerprints": {k: fingerprint(v) for k, v in parts.items()}}


def run(args: Any) -> dict[str, Any]:
    """Each setting in a fresh process (XLA reads its flags once, at start-up), against the
    first setting's (or ``--against``'s) fingerprints."""
    names = ["host", "no_ynn"] if args.quick else args.settings
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        raise cli.CLIError(f"--settings: unknown {unknown}; choose from {list(SETTINGS)}")
    runs = {}
    for name in names:
        print(f"[determinism] {args.domain}, {name} ({SETTINGS[name] or 'no flags'})", flush=True)
        env = {**os.environ, "XLA_FLAGS": SETTINGS[name], "JAX_PLATFORMS": "cpu"}
        proc = subprocess.run([sys.executable, "-c", _CHILD, args.domain, str(args.seed)],
                              env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            tail = proc.stderr.strip().splitlines()[-1:] or ["no output"]
            raise cli.CLIError(f"setting {name!r} failed: {tail[0]}")
        runs[name] = {"xla_flags": SETTINGS[name], **json.loads(proc.stdout.splitlines()[-1])}
    ref = runs[names[0]] if args.against is None else (
        json.loads(args.against.read_text())["runs"][names[0]])
    rows = [{"setting": n, "seconds": r["seconds"],
             **{k: compare(ref["fingerprints"][k], v) for k, v in r["fingerprints"].items()}}
            for n, r in runs.items()]
    return {"domain": args.domain, "seed": args.seed, "reference": str(args.against or names[0]),
            "runs": runs, "rows": rows}


def main(argv: Sequence[str] | None = None) -> int:
    """The command line."""

    def flags(p) -> None:
        p.add_argument("--domain", choices=("navigation", "hiv", "acrobot"), default="navigation")
        p.add_argument("--seed", type=cli.int_at_least(0), default=0)
        p.add_argument("--settings", type=lambda s: s.split(","), default=list(SETTINGS),
                       help=f"comma-separated, the first is the reference: {','.join(SETTINGS)}")
        p.add_argument("--against", type=Path, default=None,
                       help="another machine's JSON: compare with its run of the first setting")

    return timing.main("determinism", __doc__, argv, run, flags, "two settings: host, no_ynn")


if __name__ == "__main__":
    shutdown.run_cli(main)
