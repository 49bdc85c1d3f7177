"""The score against the best known policy, its bootstrap intervals and paired differences, on
synthetic numbers whose answers are known."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dpt_jax.transfer import scores
from dpt_jax.transfer.score_types import Interval, PairedDifference, PanelScores
from experiments.cli import CLIError
from experiments.document import RESULTS_FORMAT, check_results_format


def _returns(*per_instance, runs=2):
    return np.array([[v] * runs for v in per_instance], dtype=float)


def _panel(**kw):
    base = {
        "random": _returns(0.0, 10.0, 5.0),
        "oracle": _returns(100.0, 4.0, 5.0),
        "DPT": _returns(150.0, 50.0, 5.0),  # beats the oracle on instances 0 and 1
        "PCA": _returns(20.0, 12.0, 5.0),
        "HiP-MDP": _returns(100.0, 10.0, 5.0),
    }
    base.update(kw)
    return base


def test_a_method_that_beats_the_oracle_scores_at_most_one():
    sc = scores.score_panel(_panel(), {"expert a": _returns(60.0, 30.0, 1.0)}, names="xyz")
    dpt = sc.methods["DPT"].per_instance
    assert dpt[:2] == (1.0, 1.0)  # DPT is R_best there
    assert sc.best_policy[:2] == ("DPT", "DPT")
    assert sc.methods["oracle"].per_instance[0] == pytest.approx(100 / 150)
    assert sc.methods["PCA"].per_instance[1] == pytest.approx(2 / 40)
    for m, e in sc.methods.items():
        assert all(v is None or v <= 1.0 for v in e.per_instance), m
    # The oracle-ratio score still exceeds 1 where the oracle is weak, and is kept for continuity.
    assert sc.oracle_ratio["DPT"].per_instance[0] == pytest.approx(1.5)
    assert sc.oracle_ratio["DPT"].undefined == ("y", "z")
    json.dumps(sc.to_json(), allow_nan=False)


def test_an_instance_where_nothing_beats_random_has_no_score_and_is_named():
    sc = scores.score_panel(_panel(), {"expert a": _returns(60.0, 30.0, 1.0)}, names="xyz")
    assert sc.undefined == ("z",)  # every policy returns 5 = random there
    for e in sc.methods.values():
        assert e.per_instance[2] is None
    assert sc.methods["DPT"].mean == pytest.approx(1.0)  # z left out of the mean
    assert sc.oracle_check.defined == 2
    assert sc.oracle_check.within_5pct == 0  # the oracle is far from R_best on both


def test_faulted_candidates_do_not_set_the_reference():
    faults = {"expert a": np.array([[True, False], [False, False], [False, False]])}
    sc = scores.score_panel(
        _panel(DPT=_returns(50.0, 50.0, 5.0), **{"HiP-MDP": _returns(90.0, 10.0, 5.0)}),
        {"expert a": _returns(500.0, 30.0, 1.0)},
        faults,
    )
    assert sc.r_best[0] == 100.0 and sc.best_policy[0] == "oracle"


def test_normalize_and_best_reference():
    best, names = scores.best_reference({"a": _returns(1.0, 9.0), "b": _returns(3.0, 2.0)})
    assert best.tolist() == [3.0, 9.0] and names == ["b", "a"]
    s = scores.normalize(_returns(2.0, 5.0), np.array([0.0, 5.0]), np.array([4.0, 5.0]))
    assert s[0].tolist() == [0.5, 0.5] and np.isnan(s[1]).all()
    with pytest.raises(ValueError, match="instances, runs"):
        scores.best_reference({"a": np.zeros(3)})


def test_bootstrap_interval_covers_the_mean_of_a_known_distribution():
    """Percentile intervals over 30 instances from N(0.6, 0.2^2): about 95% of 200 panels'
    intervals contain 0.6 (binomial sd ~1.5%, so [0.88, 0.99] fails only for a broken CI)."""
    rng = np.random.default_rng(123)
    covered = 0
    for trial in range(200):
        panel = rng.normal(0.6, 0.2, (1, 30, 1))
        ci = scores.bootstrap_mean(panel, seed=trial, resamples=500)
        assert ci.lo <= ci.mean <= ci.hi
        covered += ci.lo <= 0.6 <= ci.hi
    assert 0.88 <= covered / 200 <= 0.99
    # The interval's width is the standard error's: 2 * 1.96 * 0.2 / sqrt(30) ~ 0.14.
    ci = scores.bootstrap_mean(rng.normal(0.6, 0.2, (1, 30, 1)))
    assert 0.09 < ci.hi - ci.lo < 0.2


def test_bootstrap_is_deterministic_and_handles_fixed_instances_and_nans():
    v = np.random.default_rng(0).normal(size=(2, 5, 3))
    assert scores.bootstrap_mean(v, seed=4) == scores.bootstrap_mean(v, seed=4)
    # Fixed instances, no run-to-run spread: the interval collapses onto the mean.
    flat = np.broadcast_to(np.array([0.2, 0.8])[None, :, None], (1, 2, 5))
    ci = scores.bootstrap_mean(flat, resample_instances=False)
    assert ci.lo == pytest.approx(0.5) and ci.hi == pytest.approx(0.5)
    # Resampling those two instances instead spreads it.
    wide = scores.bootstrap_mean(flat, resample_instances=True)
    assert wide.lo < 0.3 and wide.hi > 0.7
    nan = np.full((1, 3, 2), np.nan)
    assert scores.bootstrap_mean(nan) == Interval(None, None, None)
    part = nan.copy()
    part[0, 0] = 1.0
    assert scores.bootstrap_mean(part).mean == 1.0
    with pytest.raises(ValueError, match="seeds, instances, runs"):
        scores.bootstrap_mean(np.zeros((3, 2)))


def test_paired_difference_per_instance_and_interval():
    a = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.95, 0.85, 0.75])[None, :, None]
    b = a - np.array([0.1, 0.2, 0.1, 0.2, -0.05, 0.1, 0.2, 0.1])[None, :, None]
    d = scores.paired_difference(a, b)
    assert isinstance(d, PairedDifference)
    assert d.per_instance == pytest.approx([0.1, 0.2, 0.1, 0.2, -0.05, 0.1, 0.2, 0.1])
    assert d.mean == pytest.approx(np.mean(d.per_instance))
    assert 0 < d.lo < d.mean < d.hi < 0.2
    assert (d.wins, d.losses) == (7, 1)
    # Pairing matters: the same scores shuffled across instances give a far wider interval.
    unpaired = scores.paired_difference(a, b[:, ::-1])
    assert unpaired.hi - unpaired.lo > 1.5 * (d.hi - d.lo)
    with pytest.raises(ValueError, match="same shape"):
        scores.paired_difference(a, b[:, :3])


LAYOUT = ("definition", "r_best", "best_policy", "r_random", "undefined", "ci", "methods",
          "paired", "oracle_ratio", "oracle_check")
"""results.json's "scores", key by key in order (as written before the scores were typed)."""


@pytest.mark.parametrize("resample_instances", [True, False])
def test_scores_round_trip_through_json(resample_instances):
    """score_panel -> to_json -> JSON text -> from_json gives the same scores, NaN-free: undefined
    instances are None (null) on the way and back."""
    sc = scores.score_panel(
        _panel(), {"expert a": _returns(60.0, 30.0, 1.0)}, names="xyz",
        resample_instances=resample_instances,
    )
    doc = sc.to_json()
    assert tuple(doc) == LAYOUT
    assert list(doc["methods"]["DPT"]) == ["per_instance", "per_run", "mean", "lo", "hi"]
    assert list(doc["paired"]["DPT - PCA"]) == ["mean", "lo", "hi", "per_instance", "wins",
                                                "losses"]  # fmt: skip
    assert list(doc["oracle_check"]) == ["note", "within_5pct", "defined", "fraction"]
    text = json.dumps(doc, allow_nan=False)
    back = PanelScores.from_json(json.loads(text))
    assert back == sc
    assert json.dumps(back.to_json(), allow_nan=False) == text
    assert back.methods["DPT"].per_run[2] == (None, None)  # z: nothing beats random
    assert back.ci.instances_fixed is not resample_instances
    nothing = scores.paired_difference(np.full((1, 2, 1), np.nan), np.zeros((1, 2, 1)))
    assert PairedDifference.from_json(json.loads(json.dumps(nothing.to_json()))) == nothing
    assert nothing.to_json() == {"mean": None, "lo": None, "hi": None,
                                 "per_instance": [None, None], "wins": 0, "losses": 0}


def test_a_results_document_of_another_format_is_one_line_error():
    path = "runs/x/results.json"
    check_results_format({"results_format": RESULTS_FORMAT}, path)
    check_results_format({"domain": "hiv"}, path)  # no key: format 0, the same layout
    for found, shown in ((RESULTS_FORMAT + 1, str(RESULTS_FORMAT + 1)), ("1", "'1'"),
                         (None, "none"), (True, "True")):  # fmt: skip
        with pytest.raises(CLIError) as err:
            check_results_format({"results_format": found}, path)
        msg = str(err.value)
        assert "\n" not in msg and msg.startswith(f"{path}: results format {shown}, expected "
                                                  f"{RESULTS_FORMAT}"), msg  # fmt: skip
    with pytest.raises(CLIError, match="not a results document"):
        check_results_format([1, 2], path)
