"""The report's outputs for families in and out of the paper, long instance names, undefined
scores (issue 32, points 5 and 6), intervals over a single value, the code's git revision and a
single seed against the README's seeds (issue 42), from small fabricated results documents: no
training."""

from __future__ import annotations

import numpy as np
import pytest

from dpt_jax.transfer import scores
from dpt_jax.transfer.score_types import scores_of, to_json
from experiments import aggregate, headlines, machine, report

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


HIV_PAPER = {
    "returns": {"PCA": "100.8 / 207.8", "HiP-MDP": "726.7 / 580.0", "DPT": "1425.0 / 562.2"}
}
GYMNAX_PAPER = {"unit_note": "Family: gymnax CartPole-v1 ... Not in the paper."}


def _table(tmp_path, doc, paper, head=None) -> list[str]:
    path = tmp_path / "table.md"
    report.write_table(path, doc, paper, head)
    return path.read_text().splitlines()


def _header(lines: list[str]) -> str:
    return next(line for line in lines if line.startswith("| method |"))


def test_paper_columns_only_for_the_papers_families_and_every_row_fills_the_header(tmp_path):
    lines = _table(tmp_path, _cartpole(), GYMNAX_PAPER)
    assert "paper" not in _header(lines)
    cells = _header(lines).count("|") - 1
    rows = [line for line in lines if line.startswith(("| DPT |", "| random |"))]
    assert rows and all(r.count("|") - 1 == cells for r in rows)
    doc = _cartpole()
    doc["domain"] = "hiv"
    dpt = next(line for line in _table(tmp_path, doc, HIV_PAPER) if line.startswith("| DPT |"))
    assert "1.1e3-1.2e3" in dpt and "1425.0 / 562.2" in dpt


def test_summary_prints_instance_names_in_full():
    text = report.summary(_cartpole())
    header = text.splitlines()[0]
    for n in ("new_CartPole-v1_0", "new_CartPole-v1_1", "new_CartPole-v1_2"):
        assert n in header
    # the returns stay under their names
    row = next(line for line in text.splitlines() if line.startswith("DPT "))
    assert len(row.split()) >= 5


def test_summary_columns_hold_a_long_method_name():
    doc = _cartpole()
    doc["methods"]["DPT-first5"] = doc["methods"]["DPT"]  # every method run has a row
    lines = report.summary(doc).splitlines()
    header, rows = lines[0], [line for line in lines[1:] if ": " not in line]  # the table
    assert any(row.startswith("DPT-first5 ") for row in rows)
    for name in ("new_CartPole-v1_0", "new_CartPole-v1_1", "new_CartPole-v1_2"):
        end = header.index(name) + len(name)  # every return right-aligned under its name
        assert all(row[end - 1] != " " and row[end : end + 1] in (" ", "") for row in rows), rows


def test_runs_that_repeat_one_return_are_counted_as_copies(tmp_path):
    doc = _cartpole()  # two runs per instance, every method's the same return twice
    doc["methods"]["DPT"]["returns"][1] = [60.0, 61.0]
    assert report.copies(doc) == {"PCA": 3, "HiP-MDP": 3, "DPT": 2, "oracle": 3}
    line = ("all 2 runs the same return (copies: one episode replayed) for HiP-MDP on 3 of 3, "
            "PCA on 3 of 3, DPT on 2 of 3, oracle on 3 of 3 instances")  # the table's order
    assert line in report.summary(doc) and line in "\n".join(_table(tmp_path, doc, {}))
    doc["methods"] = {m: {**e, "returns": [[1.0, 2.0]] * 3} for m, e in doc["methods"].items()}
    assert report.copies_text(doc) == ""


def test_an_undefined_score_says_how_many_instances_it_leaves_out(tmp_path):
    doc = _one_undefined()
    sc = scores_of(doc)
    assert sc.undefined == ("new_1",)
    note = "(1 of 2 instances undefined: nothing beat random)"
    assert report.score_text(sc.methods["oracle"], sc) == "1.000 (one run; no interval) " + note
    table = "\n".join(_table(tmp_path, doc, {}))
    assert table.count(note) >= 4 + 2  # the four scored rows and both paired differences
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
    assert "(2 of 4 seed x instance cells undefined" in aggregate.markdown(agg)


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
    assert report.score_text(e, sc) == "0.368 (one run; no interval)"
    assert "[0.368, 0.368]" not in "\n".join(_table(tmp_path, doc, {}))


def test_one_run_on_fixed_instances_prints_no_interval_and_more_runs_do():
    fixed = _doc("navigation", ["a", "b"], _returns([[0.3], [0.5]]), resample_instances=False)
    dpt = lambda doc: (scores_of(doc).methods["DPT"], scores_of(doc))  # noqa: E731
    assert report.score_text(*dpt(fixed)) == "0.400 (one run; no interval)"
    resampled = _doc("hiv", ["a", "b"], _returns([[0.3], [0.5]]))  # instances are resampled
    assert report.score_text(*dpt(resampled)) == "0.400 [0.300, 0.500]"
    runs = _doc("x", ["a"], _returns([[0.3, 0.5]]))  # one instance, two runs: runs resampled
    assert report.score_text(*dpt(runs)) == "0.400 [0.300, 0.500]"


def test_git_state_and_its_line_in_the_table(tmp_path, monkeypatch):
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
    doc = _cartpole()
    doc["git"] = {"revision": "ab" * 20, "dirty": True}
    assert "ab" * 20 in "\n".join(_table(tmp_path, doc, {}))


def test_table_places_a_seed_against_the_readme_seeds(tmp_path, monkeypatch):
    doc = _cartpole()
    dpt = scores_of(doc).methods["DPT"].mean
    figures = {n: {"mean": 0.6, "lo": 0.5, "hi": 0.7, "per_seed": [0.5, 0.6, 0.7]}
               for n in (*METHODS, "DPT - HiP-MDP", "DPT - PCA")}  # fmt: skip
    head = {"domains": {"CartPole-v1": {"seeds": [0, 1, 2], "setting": "k",
                                        "parts": {"default": {"figures": figures}}}}}
    monkeypatch.setattr(headlines, "setting_key", lambda d: "k")
    lines = _table(tmp_path, doc, {}, head)
    start = lines.index("## This seed against the README's seeds")
    row = next(line for line in lines[start:] if line.startswith("| default: DPT |"))
    # one new seed lands in 0.6 +- t(2) 0.1 sqrt(1 + 1/3) = [0.103, 1.097]
    assert row == f"| default: DPT | {dpt:.3f} | 0.600 | [0.103, 1.097] | " + (
        "inside |" if 0.103 <= dpt <= 1.097 else "outside |")
    monkeypatch.setattr(headlines, "setting_key", lambda d: "another")
    assert "another setting" in "\n".join(_table(tmp_path, doc, {}, head))
    assert not any("README's seeds" in line for line in _table(tmp_path, doc, {}))


def test_the_experts_greedy_return_is_read_from_either_format(tmp_path):
    """Format 3 keeps an expert's greedy return in ``preflight``; up to format 2 it is in
    ``experts``: table.md shows it either way."""
    old, new = _cartpole(), _cartpole()
    old["experts"] = [{"name": "p0", "greedy_return": 123.0}]
    new["experts"] = [{"name": "p0"}]
    new["preflight"] = {"episodes": 1, "learned": 1, "instances": [
        {"name": "p0", "greedy_return": 123.0, "best_constant_return": 1.0,
         "best_constant_action": 0}]}
    for doc in (old, new):
        row = next(line for line in _table(tmp_path, doc, {}) if line.startswith("| p0 |"))
        assert row.split(" | ")[1] == "123.0"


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
