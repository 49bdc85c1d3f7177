"""The point-mass family of own_family.py as an experiment: every flag, report, figure and
checkpoint of ``python -m experiments.hiv``.

    python examples/own_experiment.py [--quick] [--seeds 0,1,2] [--set PATH=VALUE] [...]
"""

import sys
from pathlib import Path

from dpt_jax.envs.core import stack_trees
from dpt_jax.transfer.families import FAMILY_PANEL_SEED, FAMILY_TEST_SEED, make_domain

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]  # own_family.py beside it; experiments/ in the clone
from own_family import CONFIG, PointMass  # noqa: E402

from experiments.instances import parse_instances  # noqa: E402
from experiments.runner import ExperimentSpec, main  # noqa: E402

ENV = PointMass()


def perturb(deltas: dict) -> object:
    """The nominal instance with each named field times 1 + delta (--test-instances' entries)."""
    base = ENV.default_params
    unknown = set(deltas) - {"mass", "friction"}
    if unknown:
        raise ValueError(f"unknown parameter(s) {sorted(unknown)}; expected mass, friction")
    return base.replace(**{k: getattr(base, k) * (1 + v) for k, v in deltas.items()})


def pointmass_domain(num_test=None, instances=None, test_seed=None):
    """The 8 presets to train on; ``--test-instances``' instances, or ``num_test`` (default 10)
    prior draws with ``test_seed`` (``--num-test``, ``--test-seed``, the panel's draw)."""
    if instances is not None:
        test = stack_trees([perturb(e["perturbation"]) for e in instances])
        return make_domain(ENV, 8, test, test_names=[e["name"] for e in instances])
    n = 10 if num_test is None else num_test
    seed = FAMILY_TEST_SEED if test_seed is None else test_seed
    return make_domain(ENV, 8, n, test_seed=seed)


SPEC = ExperimentSpec(
    "pointmass", pointmass_domain, CONFIG, paper={}, prog="python examples/own_experiment.py",
    parse_instances=lambda doc: parse_instances(doc, "pointmass", perturb=perturb),
    panel_seed=FAMILY_PANEL_SEED,  # a reported panel of 20 prior draws beside the default set
)

if __name__ == "__main__":
    sys.exit(main(SPEC))
