"""A finished command re-run replays nothing: the test phase's stage keeps every method's results
bit for bit, and ``--artifacts`` reads another run's batch phase without writing to it."""

from __future__ import annotations

import numpy as np
import pytest

from dpt_jax.artifacts import StageCache
from dpt_jax.transfer import diagnostics
from dpt_jax.transfer.episode_runs import MethodResults
from dpt_jax.transfer.families import hiv_domain, navigation_domain
from experiments import machine, outputs, runner
from experiments import navigation as nav_exp
from experiments.cli import CLIError


def _results(rng, n, runs, T, *, paths: bool) -> MethodResults:
    rewards = rng.normal(size=(n, runs, T)).astype(np.float32)
    return MethodResults(
        returns=rewards.sum(axis=-1),
        compute_s=rng.uniform(size=(n, runs)),
        rewards=rewards.astype(np.float64),
        faults=rng.uniform(size=(n, runs)) < 0.3,
        compile_s=float(rng.uniform()) * 7.0,
        paths=tuple(
            rng.normal(size=(length, 2)).astype(np.float32) if paths else None
            for length in rng.integers(1, T + 1, size=n)
        ),
    )


def _gap(rng, n, n_train, runs) -> diagnostics.TransferGap:
    held, expert = (n, n_train + 1, runs), (n, n_train, runs)
    return diagnostics.TransferGap(
        rng.normal(size=held).astype(np.float32), rng.uniform(size=held) < 0.5,
        rng.normal(size=expert).astype(np.float32), rng.uniform(size=expert) < 0.5,
    )


@pytest.mark.parametrize("family", [navigation_domain, hiv_domain])
def test_the_test_stage_round_trips_bit_for_bit(tmp_path, family):
    """The test stage keeps each method's :class:`MethodResults` as they are (no conversion)."""
    domain = family()
    n, runs, T = domain.num_test, 3, domain.env.max_steps
    rng = np.random.default_rng(0)
    paths = domain.env.obs_dim <= 2  # navigation keeps its paths, HIV none
    include = ("DPT", "oracle", "random")
    results = {m: _results(rng, n, runs, T, paths=paths) for m in include}
    gap = _gap(rng, n, domain.num_train, runs)
    compute = lambda: {"methods": results, "gap": gap}  # noqa: E731
    stored = StageCache(tmp_path).run("test", compute).value
    loaded = StageCache(tmp_path, mode="load").run("test", lambda: None).value
    for stage in (stored, loaded):
        back = stage["methods"]
        assert list(back) == list(include)
        for m, want in results.items():
            got = back[m]
            for field in ("returns", "compute_s", "rewards", "faults"):
                a, b = getattr(got, field), getattr(want, field)
                assert a.dtype == b.dtype and a.shape == b.shape, (m, field)
                assert a.tobytes() == b.tobytes(), (m, field)
            assert got.compile_s == want.compile_s and isinstance(got.compile_s, float)
            assert len(got.paths) == n
            for p, q in zip(got.paths, want.paths, strict=True):
                assert (p is None) == (q is None) == (not paths)
                if p is not None:
                    assert p.dtype == q.dtype and p.tobytes() == q.tobytes()
        assert isinstance(stage["gap"], diagnostics.TransferGap)
        for a, b in zip(stage["gap"], gap, strict=True):
            assert np.asarray(a).tobytes() == b.tobytes()


def test_artifacts_flag_resolves_a_run_directory(tmp_path):
    run_dir = tmp_path / "run"
    (run_dir / "artifacts").mkdir(parents=True)
    (run_dir / "seed_2" / "artifacts").mkdir(parents=True)
    assert outputs.artifacts_dir(run_dir, 0) == run_dir / "artifacts"
    assert outputs.artifacts_dir(run_dir, 2) == run_dir / "seed_2" / "artifacts"
    assert outputs.artifacts_dir(run_dir / "artifacts", 0) == run_dir / "artifacts"
    with pytest.raises(CLIError, match="--artifacts: .* is not a directory"):
        runner.parse_args(nav_exp.SPEC, ["--artifacts", str(tmp_path / "absent")])


def test_compile_cache_lives_in_the_user_cache_and_turns_off():
    assert machine.compile_cache_dir({"XDG_CACHE_HOME": "/c"}) == runner.Path("/c/dpt_jax/jax")
    home = machine.compile_cache_dir({})
    assert home is not None and home.parts[-3:] == (".cache", "dpt_jax", "jax")
    assert machine.compile_cache_dir({"XDG_CACHE_HOME": "/c"}, off=True) is None
    for value, off in (("1", True), ("yes", True), ("0", False), ("", False)):
        got = machine.compile_cache_dir({"XDG_CACHE_HOME": "/c", machine.NO_COMPILE_CACHE: value})
        assert (got is None) == off, value
    # the test session keeps it off (tests/conftest.py), so nothing lands in the user's home
    assert machine.compile_cache_dir(runner.os.environ) is None
    args, _ = runner.parse_args(nav_exp.SPEC, ["--no-compile-cache"])
    assert args.no_compile_cache
