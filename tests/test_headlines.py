"""The README's headlines as data (experiments/headlines.json), the single-seed note, the
reproduction check's comparisons, and the processor a run records."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks import determinism
from dpt_jax.transfer.score_types import (
    IntervalSpec,
    MethodScore,
    OracleCheck,
    PairedDifference,
    PanelScores,
    scores_of,
    to_json,
)
from experiments import check, headlines

README = Path(__file__).resolve().parents[1] / "README.md"
SCORED = ("DPT", "HiP-MDP", "PCA", "robust")
PAIRED = tuple(f"DPT - {m}" for m in SCORED if m != "DPT")
FIGURES = (*SCORED, *PAIRED)


@pytest.fixture(scope="module")
def shipped():
    doc = headlines.load()
    assert doc is not None, "experiments/headlines.json is missing"
    return doc


@pytest.mark.pipeline
@pytest.mark.parametrize("domain", ["hiv", "acrobot", "navigation"])
def test_headlines_are_of_the_defaults(shipped, domain):
    """A changed default budget or instance set must come with refreshed headlines."""
    entry = shipped["domains"][domain]
    assert entry["setting"] == check.default_setting(domain)
    assert len(entry["seeds"]) >= 3


def test_readme_shows_the_headlines(shipped):
    """Every DPT figure of headlines.json is in the README, with its interval."""
    text = README.read_text()
    for domain, entry in shipped["domains"].items():
        for part, e in entry["parts"].items():
            for name in ("DPT", "DPT - PCA", "DPT - HiP-MDP"):
                f = e["figures"][name]
                want = f"{f['mean']:.3f} [{f['lo']:.3f}, {f['hi']:.3f}]".replace("-", "−")
                assert want in text.replace("-", "−"), (domain, part, name, want)


def _entry(dpt=(0.5, 0.6, 0.7), lo=0.4, hi=0.8):
    figs = {n: {"mean": 0.6, "lo": lo, "hi": hi, "per_seed": list(dpt)} for n in FIGURES}
    for n in PAIRED:
        figs[n].update(wins=1, losses=1)
    return {"seeds": [0, 1, 2], "setting": "x", "parts": {"default": {"figures": figs}}}


def _run(seed, value):
    """A one-instance, one-run results document whose every figure is ``value``."""
    e = MethodScore((value,), ((value,),), value, value, value)
    d = PairedDifference(value, value, value, (value,), 0, 0)
    sc = PanelScores(
        definition="", r_best=(1.0,), best_policy=("oracle",), r_random=(0.0,), undefined=(),
        ci=IntervalSpec(0.95, 2000, "instances and runs"),
        methods=dict.fromkeys(SCORED, e), paired=dict.fromkeys(PAIRED, d), oracle_ratio={},
        oracle_check=OracleCheck(note="", within_5pct=1, defined=1, fraction=1.0),
    )
    return {"seed": seed, "scores": to_json(sc)}


def _agg(value):
    """One seed's scores as the scores over seeds of :func:`headlines.compare`."""
    return {"default": scores_of(_run(0, value))}


def test_check_inside_outside_and_identity():
    entry = _entry()  # seed means 0.5, 0.6, 0.7: one new seed should land in 0.6 +- 0.497
    rows = headlines.compare(entry, [_run(1, 0.6)], _agg(0.6))
    assert all(r["inside"] and r["inside_ci"] and r["same_numbers"] for r in rows)
    assert len(rows) == len(FIGURES)
    rows = headlines.compare(entry, [_run(1, 0.61)], _agg(0.61))
    assert all(r["inside"] and not r["same_numbers"] for r in rows)  # other bits, same law
    rows = headlines.compare(entry, [_run(1, 0.9)], _agg(0.9))  # outside the CI, not the seeds' law
    assert all(r["inside"] and not r["inside_ci"] for r in rows)
    rows = headlines.compare(entry, [_run(1, 1.2)], _agg(1.2))
    assert not any(r["inside"] or r["inside_ci"] for r in rows)
    np.testing.assert_allclose([rows[0]["predicted"]["lo"], rows[0]["predicted"]["hi"]],
                               0.6 + np.array([-1, 1]) * 4.303 * 0.1 * (4 / 3) ** 0.5)  # fmt: skip


def test_t_quantiles_match_scipy():
    from scipy import stats

    np.testing.assert_allclose(headlines.T975, stats.t.ppf(0.975, np.arange(1, 31)), atol=6e-4)


@pytest.mark.parametrize("n, k", [(3, 1), (6, 3), (9, 3)])
def test_prediction_interval_covers_new_means_95_percent(n, k):
    """Normal seeds: the mean of k fresh draws lands inside 95% of the time (Monte Carlo)."""
    rng = np.random.default_rng(0)
    reps = 4000
    hits = 0
    for old, new in zip(rng.normal(size=(reps, n)), rng.normal(size=(reps, k)), strict=True):
        p = headlines.prediction_interval(list(old), k)
        hits += p["lo"] <= new.mean() <= p["hi"]
    assert abs(hits / reps - 0.95) < 0.012
    assert headlines.prediction_interval([0.5, None], 3) is None  # under two defined seeds


def test_one_seed_is_placed_against_one_new_seeds_interval(monkeypatch):
    monkeypatch.setattr(headlines, "setting_key", lambda d: "x")
    head = {"domains": {"hiv": _entry()}}  # seed means 0.5, 0.6, 0.7
    # one new seed: 0.6 +- t(2) 0.1 sqrt(1 + 1/3) = [0.103, 1.097], headlines.compare's interval
    for seed, value, verdict in ((0, 0.9, "inside"), (7, 1.2, "outside")):
        doc = {"domain": "hiv", **_run(seed, value)}
        rows = headlines.seed_rows(doc, head)
        assert rows == headlines.compare(head["domains"]["hiv"], [doc], _agg(value))
        assert [r["predicted"]["k"] for r in rows] == [1] * len(FIGURES)
        assert {r["inside"] for r in rows} == {verdict == "inside"}
        np.testing.assert_allclose([rows[0]["predicted"]["lo"], rows[0]["predicted"]["hi"]],
                                   [0.103, 1.097], atol=5e-4)  # fmt: skip
    assert not any(r["same_numbers"] for r in rows)  # seed 7 is not one of the README's


def test_determinism_fingerprints():
    import numpy as np

    a = determinism.fingerprint({"w": np.arange(10, dtype=np.float32)})
    b = determinism.fingerprint({"w": np.arange(10, dtype=np.float32)})
    c = determinism.fingerprint({"w": np.arange(10, dtype=np.float32) * (1 + 2e-7)})
    d = determinism.fingerprint({"w": np.arange(10, dtype=np.float32) + 1e-3})
    assert determinism.compare(a, b) == "identical"
    assert determinism.compare(a, c) == "rounding"
    assert determinism.compare(a, d) == "differs"


def test_update_keeps_the_other_domains(tmp_path, shipped):
    doc = headlines.build([], keep=shipped)
    assert doc["domains"] == shipped["domains"]  # no dirs: every domain kept as it was
    with pytest.raises(SystemExit) as exit_:
        headlines.main([str(tmp_path), "--update", "--out", str(tmp_path / "missing.json")])
    assert exit_.value.code == 2
