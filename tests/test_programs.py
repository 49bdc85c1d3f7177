"""Every command the README names runs as a program (``python -m ...`` in a subprocess, on cheap
settings), so a module that breaks only under ``python -m`` fails the suite. One quick
navigation run over two seeds is shared by the commands that read a finished run (figures,
aggregate, headlines, check, variants, ``--artifacts``, a re-run)."""

from __future__ import annotations

import ast
import fcntl
import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from dpt_jax.transfer.methods import names
from dpt_jax.transfer.score_types import scores_of
from experiments import aggregate

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
QUICK = ("--quick", "--no-progress")
# The cheapest real run of each runner: the sets and batches cut to the least the module takes.
SMALL = ("--runs", "1", "--num-test", "1")
RUN_FOR_REAL = {
    "experiments.hiv", "experiments.acrobot", "experiments.navigation", "experiments.gymnax",
    "experiments.check", "experiments.scaling", "experiments.aggregate", "experiments.figures",
    "experiments.variants", "experiments.headlines",
}
"""The modules this file runs for real; the README's other commands answer --help (test_docs)."""


def _is_main_guard(node: ast.stmt) -> bool:
    return (
        isinstance(node, ast.If)
        and isinstance(node.test, ast.Compare)
        and isinstance(node.test.left, ast.Name)
        and node.test.left.id == "__name__"
        and any(isinstance(c, ast.Constant) and c.value == "__main__"
                for c in node.test.comparators)
    )


def test_no_module_has_code_after_its_main_block():
    """``python -m`` runs the ``__main__`` block before any definition below it is made."""
    late = []
    for package in ("dpt_jax", "experiments", "benchmarks", "examples"):
        for path in sorted((ROOT / package).rglob("*.py")):
            body = ast.parse(path.read_text()).body
            guards = [i for i, node in enumerate(body) if _is_main_guard(node)]
            if guards and guards[0] != len(body) - 1:
                late.append(f"{path.relative_to(ROOT)}:{body[guards[0] + 1].lineno}")
    assert not late, f"code after the __main__ block: {late}"


def _section(title: str) -> str:
    start = README.index(f"## {title}\n")
    return README[start : README.find("\n## ", start + 1)]


def test_every_quick_start_command_runs_here_for_real():
    named = {m for title in ("Set up and run", "Quick start")
             for m in re.findall(r"python -m ([\w.]+)", _section(title))}  # fmt: skip
    named |= set(re.findall(r"python -m (experiments\.aggregate)", README))
    assert named - {"pytest"} <= RUN_FOR_REAL, named - RUN_FOR_REAL


def run(*args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    """``python -m ARGS`` from the clone's root: its exit status and output."""
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, env=ENV, capture_output=True,
                          text=True, timeout=timeout)  # fmt: skip


def ok(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 0, (proc.args, proc.stdout[-3000:], proc.stderr[-5000:])
    return proc.stdout


def one_line_error(proc: subprocess.CompletedProcess, status: int = 2) -> str:
    err = proc.stderr.strip()
    assert proc.returncode == status and "\n" not in err and err.startswith("error: "), (
        proc.returncode, proc.stderr[-3000:])
    return err


def shared(factory: pytest.TempPathFactory, name: str, make: Callable[[Path], None]) -> Path:
    """A directory ``make`` fills once per session, whichever pytest-xdist worker asks first
    (the others wait on a lock and read it)."""
    base = factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the session's, above each worker's own
    out = base / name
    with open(base / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (base / f"{name}.done").exists():
            shutil.rmtree(out, ignore_errors=True)
            make(out)
            (base / f"{name}.done").touch()
    return out


@pytest.fixture(scope="session")
def nav(tmp_path_factory) -> Path:
    """``python -m experiments.navigation --quick --seeds 0,1``: DIR/seed_0, DIR/seed_1 and the
    aggregate over them."""
    return shared(tmp_path_factory, "navigation", lambda out: ok(
        run("experiments.navigation", *QUICK, "--seeds", "0,1", "--out", str(out))))


@pytest.fixture(scope="session")
def hiv(tmp_path_factory) -> Path:
    """The cheapest HIV run with a panel: two training patients, one test patient, a panel of 2."""
    return shared(tmp_path_factory, "hiv", lambda out: ok(
        run("experiments.hiv", *QUICK, *SMALL, "--num-train", "2", "--panel", "2",
            "--out", str(out))))


def _copy(run_dir: Path, to: Path) -> Path:
    shutil.copytree(run_dir, to)
    return to


def _results(run_dir: Path) -> dict:
    return json.loads((run_dir / "results.json").read_text())


def _check_results(doc: dict, domain: str, num_test: int, runs: int) -> None:
    """What every results.json holds, against the returns it was scored from."""
    assert doc["domain"] == domain and doc["results_format"] == 3
    assert set(doc["methods"]) == set(names())
    assert len(doc["test_instances"]) == num_test
    for m in names():
        e = doc["methods"][m]
        assert np.asarray(e["returns"]).shape == (num_test, runs), m
        assert np.asarray(e["compute_s"]).shape == (num_test, runs), m
        assert np.all(np.isfinite(e["returns"])), m
        assert np.all(np.asarray(e["compute_s"]) >= 0) and e["compile_s"] >= 0, m
        # the last point of the mean cumulative curve is the mean return
        np.testing.assert_allclose(np.asarray(e["curves"])[:, -1], np.mean(e["returns"], axis=1),
                                   rtol=1e-5, atol=1e-3)  # fmt: skip
    assert len(doc["experts"]) == len(doc["train_instances"])
    for row in doc["preflight"]["instances"]:
        assert np.isfinite(row["best_constant_return"]) and row["constant_faulted_actions"] == []
    gap = doc["transfer_gap"]
    n_train = len(doc["train_instances"])
    assert gap["held_latents"] == [*doc["train_instances"], "mean"]
    assert np.asarray(gap["held_returns"]).shape == (num_test, n_train + 1)
    assert np.asarray(gap["expert_returns"]).shape == (num_test, n_train)
    sc = scores_of(doc)
    assert gap["summary"]["DPT"] == sc.methods["DPT"].mean
    # R_best is the best candidate's mean: the instance's best-scoring policy scores exactly 1
    instances = [t["name"] for t in doc["test_instances"]]
    for i, best in enumerate(sc.best_policy):
        if best in sc.methods and instances[i] not in sc.undefined:  # else nothing beat random
            assert sc.methods[best].per_instance[i] == pytest.approx(1.0), i
    for m, e in sc.methods.items():
        assert e.mean is None or e.lo <= e.mean <= e.hi, m
    assert set(sc.paired) == {"DPT - HiP-MDP", "DPT - PCA", "DPT - robust"}


# ---------------------------------------------------------------------------------------------
# The runners


@pytest.mark.pipeline
def test_navigation_over_two_seeds_writes_each_report_and_their_aggregate(nav):
    docs = [_results(nav / f"seed_{s}") for s in (0, 1)]
    for doc in docs:
        _check_results(doc, "navigation", 2, 2)
    assert [d["seed"] for d in docs] == [0, 1] and docs[0]["experts"] != docs[1]["experts"]
    for name in ("table.md", "figure2_cumulative_reward.png", "figure1_paths.png"):
        assert (nav / "seed_0" / name).stat().st_size > 0
    part = aggregate.read(nav / "aggregate.json").parts["default"].scores
    per_seed = [scores_of(d).methods["DPT"].mean for d in docs]
    assert part.methods["DPT"].per_seed == tuple(per_seed)
    assert part.methods["DPT"].mean == pytest.approx(np.mean(per_seed))
    assert part.ci.over == "seeds, runs (instances fixed)"  # navigation's two fixed classes
    assert (nav / "aggregate.md").read_text().startswith("# navigation: scores over seeds 0, 1")


@pytest.mark.pipeline
def test_a_rerun_replays_nothing_and_a_corrupted_checkpoint_is_retrained(nav, tmp_path):
    out = _copy(nav / "seed_0", tmp_path / "seed_0")
    first = _results(out)
    log = ok(run("experiments.navigation", *QUICK, "--out", str(out)))
    for stage in ("experts", "bnn", "preflight", "oracle", "test", "checks"):
        assert f"{stage}: reused checkpoint" in log, stage
    timing = {"batch_phase_s", "total_s", "command"}  # the command: this one, not --seeds
    again = _results(out)
    assert {k: v for k, v in again.items() if k not in timing} == {
        k: v for k, v in first.items() if k not in timing}
    bnn = next((out / "artifacts").glob("bnn-*.msgpack"))
    raw = bytearray(bnn.read_bytes())
    raw[-1] ^= 0xFF
    bnn.write_bytes(bytes(raw))
    log = ok(run("experiments.navigation", *QUICK, "--out", str(out)))
    assert "bnn: checkpoint" in log and "not used" in log
    for m in ("DPT", "oracle"):
        assert _results(out)["methods"][m]["returns"] == first["methods"][m]["returns"], m


@pytest.mark.pipeline
def test_artifacts_test_own_instances_on_another_runs_batch_phase(nav, tmp_path):
    source = nav / "seed_0"
    before = {p: p.read_bytes() for p in (source / "artifacts").rglob("*") if p.is_file()}
    mine = tmp_path / "mine.json"
    mine.write_text(json.dumps([{"name": "mine_0", "theta": 0}, {"name": "mine_1", "theta": 1}]))
    other = tmp_path / "mine"
    reuse = (*QUICK, "--artifacts", str(source))
    log = ok(run("experiments.navigation", *reuse, "--out", str(other),
                 "--test-instances", str(mine)))  # fmt: skip
    for stage in ("experts", "robust", "preflight", "checks"):
        assert f"{stage}: reused checkpoint" in log, stage
    doc = _results(other)
    assert [t["name"] for t in doc["test_instances"]] == ["mine_0", "mine_1"]
    # the two classes again, under other names: the same numbers
    assert doc["methods"]["DPT"]["returns"] == _results(source)["methods"]["DPT"]["returns"]
    assert {p.name.split("-")[0] for p in (other / "artifacts").glob("*.json")} == {"oracle",
                                                                                    "test"}
    # a stage the source lacks (another PCA) is one line naming it, status 2
    err = one_line_error(run("experiments.navigation", *reuse, "--out", str(tmp_path / "x"),
                             "--set", "batch.pca_components=1"))  # fmt: skip
    assert err.startswith("error: --artifacts:") and "stage 'pca'" in err, err
    after = {p: p.read_bytes() for p in (source / "artifacts").rglob("*") if p.is_file()}
    assert after == before


@pytest.mark.pipeline
def test_hiv_quick_with_a_panel(hiv):
    doc = _results(hiv)
    _check_results(doc, "hiv", 1, 1)
    panel = doc["panel"]
    assert len(panel["test_instances"]) == 2 and panel["role"] == "reported"
    for m in names():
        assert np.asarray(panel["methods"][m]["returns"]).shape == (2, 1), m
    assert panel["transfer_gap"]["summary"]["DPT"] == scores_of(panel).methods["DPT"].mean
    # the panel's instances are the domain's fixed panel draw, not the --num-test ones
    assert panel["test_instances"][0]["params"] != doc["test_instances"][0]["params"]
    assert "## Panel: 2 instances from the prior" in (hiv / "table.md").read_text()
    assert (hiv / "panel_scores.png").stat().st_size > 10_000


@pytest.mark.pipeline
def test_acrobot_quick(tmp_path):
    out = tmp_path / "acrobot"
    ok(run("experiments.acrobot", *QUICK, *SMALL, "--num-train", "2", "--panel", "0",
           "--out", str(out)))  # fmt: skip
    _check_results(_results(out), "acrobot", 1, 1)


@pytest.mark.pipeline
def test_gymnax_quick(tmp_path):
    pytest.importorskip("gymnax", reason='gymnax is an optional extra (pip install -e ".[gymnax]")')
    out = tmp_path / "cartpole"
    ok(run("experiments.gymnax", "--env", "CartPole-v1", "--vary", "length=0.3,masspole=0.3",
           *QUICK, *SMALL, "--num-train", "3", "--out", str(out)))  # fmt: skip
    _check_results(_results(out), "gymnax-CartPole-v1", 1, 1)


@pytest.mark.pipeline
def test_scaling_reuses_a_runs_batch_phase(hiv, tmp_path):
    artifacts = _copy(hiv / "artifacts", tmp_path / "artifacts")
    out = tmp_path / "scaling"
    log = ok(run("experiments.scaling", "--domain", "hiv", "--quick", "--num-train", "2",
                 "--num-test", "1", "--out", str(out), "--artifacts", str(artifacts),
                 "--no-progress"))  # fmt: skip
    assert "experts: reused checkpoint" in log
    doc = json.loads((out / "scaling.json").read_text())
    assert doc["num_train"] == [2] and [row["num_train"] for row in doc["rows"]] == [2]
    dpt = doc["rows"][0]["scores"]["DPT"]
    assert dpt["lo"] <= dpt["mean"] <= dpt["hi"]
    assert "| 2 |" in (out / "scaling.md").read_text()
    assert (out / "scaling_num_train.png").stat().st_size > 10_000


# ---------------------------------------------------------------------------------------------
# The commands that read finished runs


@pytest.mark.pipeline
def test_figures_redraws_each_run(nav, tmp_path):
    out = tmp_path / "figs"
    log = ok(run("experiments.figures", str(nav / "seed_0"), str(nav / "seed_1"),
                 "--out", str(out)))  # fmt: skip
    assert log.count("wrote ") == 4
    for seed in ("seed_0", "seed_1"):
        assert sorted(p.name for p in (out / seed).iterdir()) == [
            "figure1_paths.png", "figure2_cumulative_reward.png"]
    bad = _copy(nav / "seed_0", tmp_path / "bad")
    doc = _results(bad)
    doc["methods"]["DPT"]["returns"] = "[[1.0]]"
    (bad / "results.json").write_text(json.dumps(doc))
    assert "DPT's 'returns' is not a list of numbers" in one_line_error(
        run("experiments.figures", str(bad)))


@pytest.mark.pipeline
def test_aggregate_pools_seeds_and_names_what_differs(nav, tmp_path):
    seeds = [str(nav / "seed_0"), str(nav / "seed_1")]
    log = ok(run("experiments.aggregate", *seeds, "--out", str(tmp_path)))
    assert json.loads((tmp_path / "aggregate.json").read_text()) == json.loads(
        (nav / "aggregate.json").read_text()) | {"runs": seeds}
    full = _copy(nav / "seed_1", tmp_path / "full")  # as if seed 1 had run on the defaults
    doc = _results(full)
    doc["quick"] = False
    doc["config"]["eval"]["num_runs"] = 5
    (full / "results.json").write_text(json.dumps(doc))
    err = one_line_error(run("experiments.aggregate", seeds[0], str(full), "--out",
                             str(tmp_path)))  # fmt: skip
    assert "are not seeds of one experiment: they differ in quick (true / false), " \
        "config.eval.num_runs (2 / 5)" in err, err
    assert "# navigation" in log


@pytest.mark.pipeline
def test_headlines_and_the_check_against_them(nav, tmp_path):
    """Headlines of the two seeds, then the check against them: it reruns both (from their
    checkpoints), finds the same numbers and exits 0."""
    head = tmp_path / "headlines.json"
    ok(run("experiments.headlines", str(nav), "--out", str(head)))
    entry = json.loads(head.read_text())["domains"]["navigation"]
    assert entry["seeds"] == [0, 1] and "default" in entry["parts"]
    out = tmp_path / "check"
    _copy(nav, out / "navigation")
    log = ok(run("experiments.check", "--only", "navigation", "--headlines", str(head),
                 "--out", str(out), "--no-progress"))  # fmt: skip
    assert "Every figure lands where this many seeds should land." in log
    rows = json.loads((out / "check.json").read_text())["domains"]["navigation"]
    assert rows and all(r["inside"] and r["same_numbers"] for r in rows)
    assert "experts: reused checkpoint" in log


@pytest.mark.pipeline
def test_variants_replay_a_finished_run(nav, tmp_path):
    """The run's experiment, settings and test set come from its results.json."""
    out = tmp_path / "variants.json"
    ok(run("experiments.variants", str(nav), "--variant", "DPT", "--variant", "again=DPT",
           "--only-seeds", "0", "--json", str(out)))  # fmt: skip
    table = json.loads(out.read_text())["table"]
    ran = _results(nav / "seed_0")["methods"]["DPT"]["returns"]
    np.testing.assert_allclose(table["DPT"]["returns"][0], ran, rtol=1e-5, atol=1e-4)
    assert table["again"]["returns"] == table["DPT"]["returns"]
    d = table["again"]["minus_first"]
    assert (d["mean"], d["wins"], d["losses"]) == (0.0, 0, 0)


@pytest.mark.pipeline
def test_an_experiment_module_of_ones_own(tmp_path):
    """examples/own_experiment.py (docs/new_family.md's main way) as a program, with --set, then
    the figures and variants on its run (two instances: on one alone nothing may beat random,
    and variants does not take an undefined score)."""
    out = tmp_path / "pointmass"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "own_experiment.py"), *QUICK, "--runs", "1",
         "--num-test", "2", "--panel", "0", "--set", "eval.infer_steps=0", "--out", str(out)],
        cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    ok(proc)
    doc = _results(out)
    _check_results(doc, "pointmass", 2, 1)
    assert doc["config"]["eval"]["infer_steps"] == 0
    ok(run("experiments.figures", str(out), "--out", str(tmp_path / "figs")))
    assert (tmp_path / "figs" / "figure2_cumulative_reward.png").stat().st_size > 10_000
    table = tmp_path / "variants.json"
    ok(run("experiments.variants", str(out), "--variant", "DPT", "--variant", "refit=DPT",
           "--set", "eval.infer_steps=20", "--json", str(table)))  # fmt: skip
    rows = json.loads(table.read_text())["table"]
    np.testing.assert_allclose(rows["DPT"]["returns"][0], doc["methods"]["DPT"]["returns"],
                               rtol=1e-5, atol=1e-4)  # fmt: skip
    assert "minus_first" in rows["refit"]
