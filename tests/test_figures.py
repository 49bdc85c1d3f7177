"""The figures on small fabricated results documents (no training): one colour per method
whichever methods a run has, no band from one run, and the command refusing what it cannot draw.
The command drawing a real run: tests/test_programs.py."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from matplotlib.collections import PolyCollection
from matplotlib.colors import to_hex

from dpt_jax.transfer import scores
from dpt_jax.transfer.methods import REGISTRY
from dpt_jax.transfer.score_types import scores_of, to_json
from experiments import figures
from experiments.document import RESULTS_FORMAT

MACHINE = {"model": "Test CPU @ 1.00GHz", "machine": "x86_64", "isa": ["sse4_2", "avx2"],
           "cores": 2, "xla_flags": ""}


def _part(methods: tuple[str, ...], n: int, runs: int, T: int = 6) -> dict:
    """One test set's results: method k returns k + instance on every run, its curves a ramp."""
    returns = {m: [[float(k + i)] * runs for i in range(n)] for k, m in enumerate(methods)}
    scored = {"oracle": [[9.0] * runs] * n, "random": [[-1.0] * runs] * n, **returns}
    sc = scores.score_panel(
        {m: np.asarray(v) for m, v in scored.items()}, {},
        methods=[m for m in methods if m in ("DPT", "PCA", "HiP-MDP", "robust")],
        names=[f"new_{i}" for i in range(n)],
    )
    ramp = lambda k, i: list(np.linspace(0, k + i, T))  # noqa: E731
    entries = {
        m: {"returns": returns[m], "compute_s": [[0.1] * runs] * n, "compile_s": 1.0,
            "curves": [ramp(k, i) for i in range(n)],
            "curves_std": [[0.5] * T for _ in range(n)]}
        for k, m in enumerate(methods)
    }
    return {"test_instances": [{"name": f"new_{i}", "params": {}} for i in range(n)],
            "methods": entries, "scores": to_json(sc)}


def _doc(methods=("random", "PCA", "DPT", "oracle"), runs=3, panel=0, n=2, **extra) -> dict:
    doc = {"domain": "pointmass", "seed": 4, "quick": False, "machine": MACHINE,
           "git": {"revision": "abc1234" + "0" * 33, "dirty": False},
           **_part(methods, n, runs), **extra}
    if panel:
        doc["panel"] = {"test_seed": 77, "role": "reported", **_part(methods, panel, 1)}
    return doc


def _line_colors(fig) -> dict[str, str]:
    return {line.get_label(): to_hex(line.get_color()) for ax in fig.axes
            for line in ax.get_lines() if not line.get_label().startswith("_")}


def _texts(fig) -> str:
    return "\n".join(t.get_text() for t in fig.texts)


def test_a_methods_colour_does_not_depend_on_the_runs_methods():
    few = _line_colors(figures.curves_figure(_doc(("DPT", "random"))))
    many = _line_colors(figures.curves_figure(
        _doc(("robust", "HiP-MDP", "PCA", "new-method", "random", "DPT", "oracle"))
    ))
    assert few["DPT"] == many["DPT"] == REGISTRY["DPT"].color == "#2ca02c"
    assert few["random"] == many["random"] == "#7f7f7f"
    assert len(set(many.values())) == len(many)  # seven methods, seven colours
    panel = figures.panel_figure(_doc(("PCA", "DPT", "HiP-MDP", "random"), panel=5))
    by_method = {k.split(" (")[0]: v for k, v in _line_colors(panel).items()}
    assert by_method == {"DPT": "#2ca02c", "PCA": "#1f77b4", "HiP-MDP": "#ff7f0e",
                         "oracle": "#000000"}


def _bands(fig) -> int:
    return sum(isinstance(c, PolyCollection) for ax in fig.axes for c in ax.collections)


def test_one_run_draws_no_band_and_says_so():
    one = figures.curves_figure(_doc(runs=1))
    assert _bands(one) == 0
    assert "one run: no band" in _texts(one)
    three = figures.curves_figure(_doc(runs=3))
    assert _bands(three) == 2 * 4  # two instances x four methods
    assert "mean over 3 runs" in _texts(three) and "no band" not in _texts(three)


def test_panel_figure_sorts_each_methods_instances():
    doc = _doc(("random", "PCA", "DPT", "oracle"), panel=6)
    sc = scores_of(doc["panel"])
    per = np.asarray(sc.methods["DPT"].per_instance, dtype=float)
    per = per[::-1].copy()  # the instances out of order: the figure sorts them
    dpt = dataclasses.replace(sc.methods["DPT"], per_instance=tuple(per.tolist()))
    doc["panel"]["scores"] = to_json(dataclasses.replace(sc, methods={**sc.methods, "DPT": dpt}))
    fig = figures.panel_figure(doc)
    dpt = next(line for line in fig.axes[0].get_lines() if line.get_label().startswith("DPT"))
    assert list(dpt.get_xdata()) == [1, 2, 3, 4, 5, 6]
    assert np.allclose(dpt.get_ydata(), np.sort(per))
    assert "panel of 6 instances (test seed 77)" in fig.axes[0].get_title()


@pytest.mark.parametrize("content, message", [
    (None, "results.json: no such file: not a finished run"),
    ("{", "results.json: unreadable"),
    ({"domain": "hiv", "seed": 0}, "an older format (no 'test_instances'"),
    ({"results_format": 99, "domain": "hiv"},
     f"results.json: results format 99, expected {RESULTS_FORMAT}"),
    ({**_doc(), "results_format": "1"},
     f"results.json: results format '1', expected {RESULTS_FORMAT}"),
    ({**_doc(), "scores": {"methods": {}}}, "an older format (scores: no 'definition')"),
    ({**_doc(), "methods": {**_doc()["methods"], "PCA": {**_doc()["methods"]["PCA"],
                                                         "returns": "[[1.0]]"}}},
     "PCA's 'returns' is not a list of numbers for each of the 2 test instances"),
    ({**_doc(), "methods": {**_doc()["methods"], "PCA": {
        k: v for k, v in _doc()["methods"]["PCA"].items() if k != "curves_std"}}},
     "an older format (PCA has no curves_std)"),
    ("seeds", "give its seed_N directories"),
])
def test_command_refuses_missing_or_older_results_in_one_line(tmp_path, capsys, content,
                                                              message):
    if content == "seeds":  # a --seeds run's directory, not one seed's
        (tmp_path / "seed_0").mkdir()
        (tmp_path / "seed_0" / "results.json").write_text(json.dumps(_doc()))
    elif content is not None:
        text = content if isinstance(content, str) else json.dumps(content)
        (tmp_path / "results.json").write_text(text)
    assert figures.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith("error: ")
    assert not (tmp_path / figures.FIGURE2).exists()


def test_many_instances_wrap_and_the_hiv_axis_spans_the_lines():
    """Ten instances: two rows of five. A band below zero leaves HIV's symlog axis where the
    lines are (it went to the negative decades)."""
    doc = _doc(runs=3, n=10, domain="hiv")
    for e in doc["methods"].values():
        e["curves"] = [list(np.geomspace(1e5, 1e9, 6)) for _ in range(10)]
        e["curves_std"] = [[2e5] * 6 for _ in range(10)]  # the first point's band dips below 0
    fig = figures.curves_figure(doc)
    shown = [ax for ax in fig.axes if ax.get_visible()]
    assert len(shown) == 10 and {ax.get_subplotspec().rowspan.start for ax in shown} == {0, 1}
    assert max(ax.get_subplotspec().colspan.stop for ax in shown) == figures.COLUMNS
    lo, hi = shown[0].get_ylim()
    assert 1e4 < lo < 1e5 and 1e9 < hi < 1e10, (lo, hi)
    assert fig.get_size_inches()[0] <= 5 * figures.COLUMNS


