"""Behavioural regressions: what the method does at a fixed seed, with stated margins.

The default navigation run (both classes, seed 0, the experiment's own budgets) measured DPT at
0.99 against the best known policy, HiP-MDP at about 0.5 (docs/results.md#navigation). The
margins below leave room for another processor's rounding (issue 30) but not for a broken
inference, distillation or planner: DPT must transfer at once, and beat HiP-MDP and random.
"""

from __future__ import annotations

import numpy as np
import pytest

from dpt_jax.transfer.score_types import scores_of
from experiments import navigation
from experiments.runner import run_experiment


@pytest.mark.slow  # the default navigation run: 3 to 7 minutes on a 2-core CPU
def test_default_navigation_run_dpt_transfers_and_beats_hipmdp_and_random(tmp_path):
    doc = run_experiment(navigation.SPEC, ["--out", str(tmp_path), "--no-progress"])
    sc = scores_of(doc)
    assert sc.methods["DPT"].mean >= 0.85, sc.methods["DPT"]
    diff = sc.paired["DPT - HiP-MDP"]
    assert diff.mean >= 0.2 and diff.lo > 0.0, diff
    dpt = np.mean(doc["methods"]["DPT"]["returns"], axis=1)
    random = np.mean(doc["methods"]["random"]["returns"], axis=1)
    assert np.all(dpt - random >= 500.0), (dpt, random)  # the goal's +1000 against wandering
