"""What the report counts: copies, undefined scores (issue 32), intervals over a single value,
the code's git state, and aggregate refusing another format; from small fabricated results
documents, no training."""

from __future__ import annotations

import numpy as np
import pytest

from dpt_jax.transfer import scores
from dpt_jax.transfer.score_types import scores_of, to_json
from experiments import aggregate, machine, report

METHODS = ("DPT", "HiP-MDP", "PCA")


def _doc(domain: str, names: list[str], returns: dict[str, list[list[float]]],
         resample_instances: bool = True) -> dict:
    """A results document with what write_table and summary read; ``returns`` per method
    ``(instances, runs)``, scored as the pipeline scores them."""
    arr = {m: np.asarray(v, dtype=float) for m, v in returns.items()}
    sc = scores.score_panel(arr, {}, methods=METHODS, names=names,
                            resample_instances=resample_instances)  # fmt: skip
    methods = {
        m: {"returns": v, "compute_s": [0.5] * len(v[0]), "compile_s": 1.0}
        for m, v in returns.items()
    }
    return {
        "domain": domain, "seed": 0, "quick": True,
        "test_instances": [{"name": n} for n in names],
        "methods": methods, "scores": to_json(sc), "experts": [],
    }


def _cartpole() -> dict:
    names = ["new_CartPole-v1_0", "new_CartPole-v1_1", "new_CartPole-v1_2"]
    r = lambda a, b, c: [[a, a], [b, b], [c, c]]  # noqa: E731
    return _doc("CartPole-v1", names, {
        "DPT": r(80, 60, 40), "HiP-MDP": r(50, 30, 20), "PCA": r(40, 20, 30),
        "oracle": r(100, 90, 70), "random": r(10, 12, 9),
    })


def _one_undefined() -> dict:
    """Two instances; on the second nothing beats random (every policy returns what random does)."""
    return _doc("pointmass", ["new_0", "new_1"], {
        "DPT": [[5.0], [-3.0]], "HiP-MDP": [[4.0], [-3.0]], "PCA": [[3.0], [-3.0]],
        "oracle": [[5.0], [-3.0]], "random": [[0.0], [-3.0]],
    })


def _table(tmp_path, doc, paper) -> list[str]:
    path = tmp_path / "table.md"
    report.write_table(path, doc, paper)
    return path.read_text().splitlines()


def test_runs_that_repeat_one_return_are_counted_as_copies(tmp_path):
    doc = _cartpole()  # two runs per instance, every method's the same return twice
    doc["methods"]["DPT"]["returns"][1] = [60.0, 61.0]
    assert report.copies(doc) == {"PCA": 3, "HiP-MDP": 3, "DPT": 2, "oracle": 3}
    assert "copies" in report.summary(doc) and "copies" in "\n".join(_table(tmp_path, doc, {}))
    doc["methods"] = {m: {**e, "returns": [[1.0, 2.0]] * 3} for m, e in doc["methods"].items()}
    assert report.copies_text(doc) == ""


def test_an_undefined_score_says_how_many_instances_it_leaves_out(tmp_path):
    doc = _one_undefined()
    sc = scores_of(doc)
    assert sc.undefined == ("new_1",)
    assert "1 of 2 instances undefined" in report.score_text(sc.methods["oracle"], sc)
    nothing = _doc("pointmass", ["a", "b"], {m: [[1.0], [2.0]] for m in (*METHODS, "oracle",
                                                                         "random")})
    sc = scores_of(nothing)
    assert report.score_text(sc.methods["DPT"], sc).startswith("- (2 of 2 instances undefined")


def test_aggregate_counts_the_undefined_cells(tmp_path):
    docs = []
    for seed in (0, 1):
        d = _one_undefined()
        d["seed"] = seed
        d["transfer_gap"] = {"summary": dict.fromkeys(
            ("held_at_mean", "held_at_best_latent", "best_expert"), 0.5)}
        docs.append(d)
    agg = aggregate.aggregate(docs)
    assert agg.parts["default"].scores.methods["DPT"].undefined_cells == 2


def _returns(dpt: list[list[float]]) -> dict[str, list[list[float]]]:
    """DPT's returns, and references that score them as they are (random 0, oracle 1)."""
    shape = lambda v: [[v] * len(dpt[0]) for _ in dpt]  # noqa: E731
    return {"DPT": dpt, "HiP-MDP": shape(0.2), "PCA": shape(0.1), "oracle": shape(1.0),
            "random": shape(0.0)}  # fmt: skip


def test_one_run_on_one_instance_prints_no_interval(tmp_path):
    doc = _doc("pointmass", ["only"], _returns([[0.368]]))
    sc = scores_of(doc)
    e = sc.methods["DPT"]
    assert (e.mean, e.lo, e.hi) == pytest.approx((0.368,) * 3)  # the collapsed interval
    assert "[0.368, 0.368]" not in "\n".join(_table(tmp_path, doc, {}))


def test_one_run_on_fixed_instances_prints_no_interval_and_more_runs_do():
    fixed = _doc("navigation", ["a", "b"], _returns([[0.3], [0.5]]), resample_instances=False)
    dpt = lambda doc: (scores_of(doc).methods["DPT"], scores_of(doc))  # noqa: E731
    assert report.score_text(*dpt(fixed)) == "0.400 (one run; no interval)"
    resampled = _doc("hiv", ["a", "b"], _returns([[0.3], [0.5]]))  # instances are resampled
    assert report.score_text(*dpt(resampled)) == "0.400 [0.300, 0.500]"
    runs = _doc("x", ["a"], _returns([[0.3, 0.5]]))  # one instance, two runs: runs resampled
    assert report.score_text(*dpt(runs)) == "0.400 [0.300, 0.500]"


def test_git_state_in_a_clone_outside_one_and_without_git(tmp_path, monkeypatch):
    here = machine.git_state()
    if here["revision"] is not None:  # a clone: 40 hex digits, and a dirty flag
        assert len(here["revision"]) == 40 and int(here["revision"], 16) >= 0
        assert isinstance(here["dirty"], bool)
    outside = tmp_path / "not_a_checkout"
    outside.mkdir()
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))
    assert machine.git_state(outside) == {"revision": None, "dirty": None}
    monkeypatch.setenv("PATH", str(outside))  # no git at all: None, no crash
    assert machine.git_state() == {"revision": None, "dirty": None}


def test_aggregate_refuses_results_of_another_format_in_one_line(tmp_path, capsys):
    import json

    for seed, fmt in ((0, None), (1, 99)):
        d = _one_undefined()
        d["seed"] = seed
        d["transfer_gap"] = {"summary": dict.fromkeys(
            ("held_at_mean", "held_at_best_latent", "best_expert"), 0.5)}
        if fmt is not None:
            d["results_format"] = fmt
        (tmp_path / f"s{seed}").mkdir()
        (tmp_path / f"s{seed}" / "results.json").write_text(json.dumps(d))
    assert aggregate.main([str(tmp_path / "s0")]) == 0  # no results_format: format 0, read
    capsys.readouterr()
    assert aggregate.main([str(tmp_path / "s0"), str(tmp_path / "s1")]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and str(tmp_path / "s1" / "results.json") in err
