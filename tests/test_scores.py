"""The score against the best known policy, its bootstrap intervals and paired differences, on
synthetic numbers whose answers are known or computed independently with numpy."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dpt_jax.transfer import scores
from dpt_jax.transfer.score_types import PanelScores, ScoreSet, from_json, to_json
from experiments.cli import CLIError
from experiments.document import RESULTS_FORMAT, check_results_format

METHODS = ("DPT", "HiP-MDP", "PCA")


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


def _score_panel(**kw):
    return scores.score_panel(_panel(), {"expert a": _returns(60.0, 30.0, 1.0)}, names="xyz",
                              methods=METHODS, **kw)


def test_panel_scores_against_r_best_with_undefined_instances_left_out():
    sc = _score_panel()
    assert sc.methods["DPT"].per_instance[:2] == (1.0, 1.0)  # DPT is R_best there
    assert sc.best_policy[:2] == ("DPT", "DPT")
    assert sc.methods["oracle"].per_instance[0] == pytest.approx(100 / 150)
    assert sc.methods["PCA"].per_instance[1] == pytest.approx(2 / 40)
    assert sc.oracle_ratio["DPT"].per_instance[0] == pytest.approx(1.5)  # R_oracle, not R_best
    assert sc.oracle_ratio["DPT"].undefined == ("y", "z")
    # z: every policy returns 5 = random there: no score, and out of every mean
    assert sc.undefined == ("z",) and all(e.per_instance[2] is None for e in sc.methods.values())
    assert sc.methods["DPT"].mean == pytest.approx(1.0)
    assert (sc.oracle_check.defined, sc.oracle_check.within_5pct) == (2, 0)


def test_faulted_candidates_do_not_set_the_reference():
    faults = {"expert a": np.array([[True, False], [False, False], [False, False]])}
    sc = scores.score_panel(
        _panel(DPT=_returns(50.0, 50.0, 5.0), **{"HiP-MDP": _returns(90.0, 10.0, 5.0)}),
        {"expert a": _returns(500.0, 30.0, 1.0)},
        faults, methods=METHODS,
    )
    assert sc.r_best[0] == 100.0 and sc.best_policy[0] == "oracle"


def test_normalize_and_best_reference():
    best, names = scores.best_reference({"a": _returns(1.0, 9.0), "b": _returns(3.0, 2.0)})
    assert best.tolist() == [3.0, 9.0] and names == ["b", "a"]
    s = scores.normalize(_returns(2.0, 5.0), np.array([0.0, 5.0]), np.array([4.0, 5.0]))
    assert s[0].tolist() == [0.5, 0.5] and np.isnan(s[1]).all()


def _numpy_bootstrap(v: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """The percentile bootstrap over seeds, instances and runs written as a loop, one resample
    at a time, drawing as :func:`scores.score` draws (all seeds' picks, then instances', then
    runs')."""
    s, n, r = v.shape
    rng = np.random.default_rng(seed)
    si = rng.integers(0, s, (scores.RESAMPLES, s))
    ii = rng.integers(0, n, (scores.RESAMPLES, n))
    ri = rng.integers(0, r, (scores.RESAMPLES, s, n, r))
    means = []
    for b in range(scores.RESAMPLES):
        cells = [v[si[b, a], ii[b, c], ri[b, a, c, k]] for a in range(s) for c in range(n)
                 for k in range(r)]  # fmt: skip
        cells = [x for x in cells if np.isfinite(x)]
        if cells:
            means.append(np.mean(cells))
    return tuple(np.quantile(means, [0.025, 0.975]))


def test_score_over_seeds_instances_runs_matches_numpy():
    rng = np.random.default_rng(7)
    s, n, r = 3, 4, 2
    returns = {m: rng.normal(loc, 10.0, (s, n, r)) for m, loc in (("a", 60.0), ("b", 50.0))}
    returns["a"][1, 2, 0] = np.nan  # a run without a return
    r_random = rng.normal(20.0, 5.0, (s, n))
    r_best = r_random + 50.0
    r_best[0, 3] = r_random[0, 3]  # nothing beat random: an undefined cell
    sc = scores.score(returns, r_random, r_best, pairs=[("a", "b")])
    span = (r_best - r_random)[..., None]
    span[0, 3] = np.nan
    expect = (returns["a"] - r_random[..., None]) / span
    a = sc.methods["a"]
    np.testing.assert_allclose(np.array(a.per_run, dtype=float), expect)
    assert a.mean == pytest.approx(np.nanmean(expect))
    assert a.per_seed == pytest.approx([np.nanmean(x) for x in expect])
    assert a.undefined_cells == 1
    assert (a.lo, a.hi) == pytest.approx(_numpy_bootstrap(expect))
    assert sc.ci.over == "seeds, instances and runs"
    d = sc.paired["a - b"]
    diff = expect - (returns["b"] - r_random[..., None]) / span
    runs = np.isfinite(diff).sum(axis=2)
    per = np.nanmean(np.nansum(diff, axis=2) / np.where(runs, runs, np.nan), axis=0)
    assert d.per_instance == pytest.approx(per)
    assert (d.wins, d.losses) == (int((per > 0).sum()), int((per < 0).sum()))
    assert (d.lo, d.hi) == pytest.approx(_numpy_bootstrap(diff))


def test_bootstrap_interval_covers_the_mean_of_a_known_distribution():
    """Percentile intervals over 30 instances from N(0.6, 0.2^2): about 95% of 200 panels'
    intervals contain 0.6 (binomial sd ~1.5%, so [0.88, 0.99] fails only for a broken CI)."""
    rng = np.random.default_rng(123)
    covered = 0
    for trial in range(200):
        panel = {"m": rng.normal(0.6, 0.2, (1, 30, 1))}
        ci = scores.score(panel, 0.0, 1.0, seed=trial).methods["m"]
        assert ci.lo <= ci.mean <= ci.hi
        covered += ci.lo <= 0.6 <= ci.hi
    assert 0.88 <= covered / 200 <= 0.99
    # The interval's width is the standard error's: 2 * 1.96 * 0.2 / sqrt(30) ~ 0.14.
    assert 0.09 < ci.hi - ci.lo < 0.2


def test_fixed_instances_and_pairing_narrow_the_interval():
    flat = {"m": np.broadcast_to(np.array([0.2, 0.8])[None, :, None], (1, 2, 5))}
    fixed = scores.score(flat, 0.0, 1.0, resample_instances=False).methods["m"]
    assert fixed.lo == pytest.approx(0.5) and fixed.hi == pytest.approx(0.5)
    wide = scores.score(flat, 0.0, 1.0).methods["m"]
    assert wide.lo < 0.3 and wide.hi > 0.7
    a = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.95, 0.85, 0.75])[None, :, None]
    b = a - np.array([0.1, 0.2, 0.1, 0.2, -0.05, 0.1, 0.2, 0.1])[None, :, None]
    sc = scores.score({"a": a, "b": b, "shuffled": b[:, ::-1]}, 0.0, 1.0,
                      pairs=[("a", "b"), ("a", "shuffled")])  # fmt: skip
    paired, unpaired = sc.paired["a - b"], sc.paired["a - shuffled"]
    assert 0 < paired.lo < paired.mean < paired.hi < 0.2
    assert unpaired.hi - unpaired.lo > 1.5 * (paired.hi - paired.lo)


def test_nothing_defined_is_none_and_one_value_per_instance_pairs_on_run_means():
    sc = scores.score({"a": np.full((1, 2, 3), np.nan), "b": np.ones((1, 2, 1))}, 0.0, 2.0,
                      pairs=[("b", "a")])  # fmt: skip
    assert (sc.methods["a"].mean, sc.methods["a"].lo) == (None, None)
    assert sc.paired["b - a"].per_instance == (None, None)
    assert sc.methods["b"].per_seed == (0.5,)


@pytest.mark.parametrize("resample_instances", [True, False])
def test_scores_round_trip_through_json_in_results_layout(resample_instances):
    """to_json -> JSON text -> from_json gives the same scores, NaN-free (None where undefined),
    in results.json's layout."""
    sc = _score_panel(resample_instances=resample_instances)
    doc = to_json(sc)
    assert tuple(doc) == ("definition", "r_best", "best_policy", "r_random", "undefined", "ci",
                          "methods", "paired", "oracle_ratio", "oracle_check")  # fmt: skip
    text = json.dumps(doc, allow_nan=False)
    back = from_json(PanelScores, json.loads(text))
    assert back == sc and json.dumps(to_json(back), allow_nan=False) == text
    assert back.methods["DPT"].per_run[2] == (None, None)  # z: nothing beats random
    assert back.ci.instances_fixed is not resample_instances
    many = scores.score({"a": np.ones((2, 3, 2))}, 0.0, 2.0)
    assert from_json(ScoreSet, json.loads(json.dumps(to_json(many)))) == many


def test_a_results_document_of_another_format_is_one_line_error():
    path = "runs/x/results.json"
    check_results_format({"results_format": RESULTS_FORMAT}, path)
    check_results_format({"domain": "hiv"}, path)  # no key: format 0, the same layout
    for found in (RESULTS_FORMAT + 1, "1", None, True):
        with pytest.raises(CLIError) as err:
            check_results_format({"results_format": found}, path)
        assert "\n" not in str(err.value) and str(err.value).startswith(path)
