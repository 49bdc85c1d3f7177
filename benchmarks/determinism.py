"""Which XLA CPU settings change the numbers, and what they cost.

    python -m benchmarks.determinism --domain navigation
    python -m benchmarks.determinism --against other_machine.json

Design notes: docs/design_notes/benchmarks.md#benchmarksdeterminismpy
"""

from __future__ import annotations

import argparse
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
from experiments import cli

DEFAULT_OUT = Path("runs/benchmarks/determinism.json")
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
DOMAINS = ("navigation", "hiv", "acrobot")
ROUNDING_RTOL = 1e-6  # a few float32 ulps: the same sums in another order


def _arrays(tree: Any) -> list[np.ndarray]:
    import jax

    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def fingerprint(tree: Any) -> dict[str, Any]:
    """A pytree's sha256 over its leaves' bytes, and the leaves themselves (float64 lists are
    too large to keep: only their hash and a sample of values for the rounding test)."""
    leaves = _arrays(tree)
    digest = hashlib.sha256()
    for a in leaves:
        digest.update(a.dtype.str.encode() + str(a.shape).encode() + a.tobytes())
    flat = np.concatenate([a.ravel().astype(np.float64) for a in leaves]) if leaves else []
    sample = np.asarray(flat)[:: max(1, len(flat) // 4096)]
    return {"sha256": digest.hexdigest(), "sample": sample.tolist()}


def child(domain_name: str, seed: int) -> dict[str, Any]:
    """Run the capped pipeline here and fingerprint every stage and method."""
    import importlib

    from dpt_jax.transfer.pipeline import run

    spec = importlib.import_module(f"experiments.{domain_name}").SPEC
    start = time.perf_counter()
    # force: capped budgets, whose experts need not learn (fingerprints, not scores)
    out = run(spec.build_domain(None, None), spec.config.quick(), seed=seed, force=True)
    seconds = time.perf_counter() - start
    art, ex = out.artifacts, out.artifacts.experts
    stages = {  # every array a stage keeps but its seconds
        "experts": fingerprint((ex.q_params, ex.episode_returns, ex.bnn_data, ex.psi)),
        "bnn": fingerprint(art.bnn_state),
        "policy": fingerprint(art.distill.policy_state.params),
        "pca": fingerprint((art.pca.latents, art.pca.policy_state.params)),
    }
    methods = {m: fingerprint(r.returns) for m, r in out.default.methods.items()}
    returns = {m: np.asarray(r.returns).tolist() for m, r in out.default.methods.items()}
    return {"seconds": seconds, "stages": stages, "methods": methods, "returns": returns}


def compare(a: dict[str, Any], b: dict[str, Any]) -> str:
    """``identical``, ``rounding`` or ``differs``: fingerprint ``b`` against ``a``."""
    if a["sha256"] == b["sha256"]:
        return "identical"
    x, y = np.asarray(a["sample"]), np.asarray(b["sample"])
    if x.shape == y.shape and np.allclose(x, y, rtol=ROUNDING_RTOL, atol=1e-30):
        return "rounding"
    return "differs"


def run_setting(domain: str, seed: int, flags: str) -> dict[str, Any]:
    """One setting in a fresh process (XLA reads its flags once, at start-up)."""
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    cmd = [sys.executable, "-m", "benchmarks.determinism", "--child", "--domain", domain,
           "--seed", str(seed)]  # fmt: skip
    start = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1:] or ["no output"]
        raise cli.CLIError(f"setting {flags or 'host'!r} failed: {tail[0]}")
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    doc["wall_s"] = wall
    return doc


def measure(args: argparse.Namespace) -> dict[str, Any]:
    names = args.settings
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        raise cli.CLIError(f"--settings: unknown {unknown}; choose from {list(SETTINGS)}")
    runs = {}
    for name in names:
        print(f"[determinism] {args.domain}, {name} ({SETTINGS[name] or 'no flags'})", flush=True)
        flags = SETTINGS[name]
        runs[name] = {"xla_flags": flags, **run_setting(args.domain, args.seed, flags)}
    reference = runs[names[0]]
    if args.against is not None:
        reference = json.loads(args.against.read_text())["runs"][names[0]]
    for r in runs.values():
        r["against_reference"] = {
            part: {k: compare(reference[part][k], v) for k, v in r[part].items()}
            for part in ("stages", "methods")
        }
    return {
        "benchmark": "determinism",
        "domain": args.domain,
        "seed": args.seed,
        "reference": str(args.against) if args.against else names[0],
        "machine": timing.machine_info(),
        "runs": runs,
    }


def table(doc: dict[str, Any]) -> str:
    stages = list(next(iter(doc["runs"].values()))["stages"])
    methods = list(next(iter(doc["runs"].values()))["methods"])
    head = ["setting", "s", *stages, *methods]
    lines = [
        f"{doc['domain']} quick, seed {doc['seed']}, against {doc['reference']}"
        f" on {doc['machine']['processor']['model']}",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for name, r in doc["runs"].items():
        cells = [r["against_reference"]["stages"][s] for s in stages]
        cells += [r["against_reference"]["methods"][m] for m in methods]
        lines.append(f"| {name} | {r['seconds']:.0f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = cli.parser("python -m benchmarks.determinism", __doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output file")
    p.add_argument("--domain", choices=DOMAINS, default="navigation")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--settings", type=lambda s: s.split(","), default=list(SETTINGS),
        help=f"comma-separated, the first is the reference: {','.join(SETTINGS)}",
    )
    p.add_argument(
        "--against", type=Path, default=None,
        help="another machine's JSON: compare with its run of the first setting",
    )
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    if argv is None:
        argv = sys.argv[1:]
    if "--child" in argv:
        args = p.parse_args(argv)
        print(json.dumps(child(args.domain, args.seed)), flush=True)
        return 0
    return timing.command(p, argv, measure, table)


if __name__ == "__main__":
    raise SystemExit(main())
