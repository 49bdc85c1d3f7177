"""Every bound and default --help states is what the parser holds to (issue 42, points 8 and
10): --panel-runs at most --runs, refused at parse time in one line with status 2; --seed's and
the budgets' defaults shown."""

from __future__ import annotations

import re

import pytest

from experiments import check, cli, hiv, navigation, runner


@pytest.mark.parametrize("argv, message", [
    (["--panel-runs", "9", "--runs", "5"], "--panel-runs 9 is more than --runs 5"),
    (["--panel-runs", "6"], "--panel-runs 6 is more than --runs (default 5)"),
    (["--panel-runs", "3", "--quick"], "--panel-runs 3 is more than --runs (default 2)"),
    (["--panel-runs", "4", "--set", "eval.num_runs=3"],
     "--panel-runs 4 is more than --set eval.num_runs=3"),
])  # fmt: skip
def test_panel_runs_above_runs_is_refused_at_parse_time(argv, message, capsys):
    with pytest.raises(cli.CLIError, match=re.escape(message)):
        runner.parse_args(hiv.SPEC, argv)
    # the CLI: one line naming both flags, status 2, before any training
    assert runner.main(hiv.SPEC, argv + ["--out", "/nonexistent/never-written"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--panel-runs" in err[0] and "--runs" in err[0], err


def test_panel_runs_up_to_runs_is_accepted():
    args, _ = runner.parse_args(hiv.SPEC, ["--panel-runs", "5"])
    assert args.panel_runs == 5
    args, _ = runner.parse_args(hiv.SPEC, ["--panel-runs", "7", "--runs", "7"])
    assert (args.panel_runs, args.runs) == (7, 7)


def _help(parser) -> str:
    return " ".join(parser.format_help().split())  # argparse's line wrapping undone


def test_help_shows_the_defaults():
    text = _help(runner.build_parser(hiv.SPEC))
    assert "seed of all learning randomness (default 0)" in text
    assert "one pipeline per seed (default: --seed's one)" in text
    assert "per HiP-MDP plan (default 10; 1 with --quick)" in text
    assert "per test instance (default 5; 2 with --quick)" in text
    assert "(default 1, at most --runs)" in text
    nav = _help(runner.build_parser(navigation.SPEC))
    assert f"(default {navigation.CONFIG.eval.hipmdp_ddqn.num_episodes};" in nav
    assert runner.parse_args(hiv.SPEC, [])[0].seed == 0  # what --help says


def test_check_help_shows_its_out_default(capsys):
    with pytest.raises(SystemExit) as exit_:
        check.main(["--help"])
    assert exit_.value.code == 0
    assert "(default runs/check)" in " ".join(capsys.readouterr().out.split())
