"""A gymnax environment as a HiP-MDP family, end to end: CartPole-v1, pole length and mass varied.

    python examples/gymnax_family.py [--quick]        (needs gymnax: pip install -e ".[gymnax]")
"""

import sys

import numpy as np

from dpt_jax.envs import gymnax_family
from dpt_jax.transfer.families import make_domain
from dpt_jax.transfer.pipeline import run
from experiments.gymnax import config  # the budgets of python -m experiments.gymnax


def main(quick: bool) -> dict:
    """Algorithm 1 on the CartPole family; prints and returns the results document."""
    env = gymnax_family("CartPole-v1", {"length": 0.3, "masspole": 0.3})  # field: prior std
    domain = make_domain(env, 8, 2 if quick else 3)  # the first 8 presets; prior draws to test on
    doc = run(domain, config(quick).replace(num_runs=1 if quick else 5), seed=0)
    for method, entry in doc["methods"].items():
        print(f"{method:8} mean first-episode return {np.mean(entry['returns']):8.2f}")
    for name, e in {**doc["scores"]["methods"], **doc["scores"]["paired"]}.items():
        score = "-" if e["mean"] is None else f"{e['mean']:.3f} [{e['lo']:.3f}, {e['hi']:.3f}]"
        print(f"{name:14} score {score}")
    return doc


if __name__ == "__main__":
    main("--quick" in sys.argv)
