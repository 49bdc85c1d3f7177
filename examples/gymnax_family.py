"""A gymnax environment as a HiP-MDP family, end to end: CartPole-v1, pole length and mass varied.

    python examples/gymnax_family.py [--quick]        (needs gymnax: pip install -e ".[gymnax]")
"""

import sys
from pathlib import Path

import numpy as np

from dpt_jax.envs import gymnax_family
from dpt_jax.transfer.evaluate import score
from dpt_jax.transfer.families import make_domain
from dpt_jax.transfer.pipeline import RunResult, run

# experiments/ is not installed: import it from this clone
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.gymnax import CONFIG  # noqa: E402  (the budgets of python -m experiments.gymnax)
from experiments.report import score_text  # noqa: E402  (a score, and the instances it leaves out)


def main(quick: bool) -> RunResult:
    """Algorithm 1 on the CartPole family; prints the scores and returns the run."""
    env = gymnax_family("CartPole-v1", {"length": 0.3, "masspole": 0.3})  # field: prior std
    domain = make_domain(env, 8, 2 if quick else 3)  # the first 8 presets; prior draws to test on
    config = CONFIG.quick().replace(**{"eval.num_runs": 1}) if quick else CONFIG
    out = run(domain, config, seed=0, force=quick)  # --quick: experts that need not learn
    for method, res in out.default.methods.items():
        print(f"{method:8} mean first-episode return {np.mean(res.returns):8.2f}")
    scores = score(domain, out.default)
    for name, e in {**scores.methods, **scores.paired}.items():
        print(f"{name:14} score {score_text(e, scores)}")
    return out


if __name__ == "__main__":
    main("--quick" in sys.argv)
