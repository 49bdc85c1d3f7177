"""A gymnax environment as a HiP-MDP family, end to end: CartPole-v1, pole length and mass varied.

    python examples/gymnax_family.py [--quick]        (needs gymnax: pip install -e ".[gymnax]")
"""

import sys
from pathlib import Path

import numpy as np

from dpt_jax.envs import gymnax_family
from dpt_jax.transfer.families import make_domain
from dpt_jax.transfer.pipeline import run

# experiments/ is not installed: import it from this clone
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.gymnax import config  # noqa: E402  (the budgets of python -m experiments.gymnax)
from experiments.report import score_text  # noqa: E402  (a score, and the instances it leaves out)


def main(quick: bool) -> dict:
    """Algorithm 1 on the CartPole family; prints and returns the results document."""
    env = gymnax_family("CartPole-v1", {"length": 0.3, "masspole": 0.3})  # field: prior std
    domain = make_domain(env, 8, 2 if quick else 3)  # the first 8 presets; prior draws to test on
    doc = run(domain, config(quick).replace(num_runs=1 if quick else 5), seed=0)
    for method, entry in doc["methods"].items():
        print(f"{method:8} mean first-episode return {np.mean(entry['returns']):8.2f}")
    for name, e in {**doc["scores"]["methods"], **doc["scores"]["paired"]}.items():
        print(f"{name:14} score {score_text(e, doc['scores'])}")
    return doc


if __name__ == "__main__":
    main("--quick" in sys.argv)
