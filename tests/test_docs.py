"""The README stays true: its library snippet runs and prints, and every command it names answers
``--help``."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _section(title: str) -> str:
    start = README.index(f"## {title}\n")
    end = README.find("\n## ", start + 1)
    return README[start : end if end > 0 else None]


def test_readme_library_snippet_runs_and_prints():
    blocks = re.findall(r"```python\n(.*?)```", _section("The library"), re.S)
    assert blocks, "the README's library section has no python block"
    proc = subprocess.run(
        [sys.executable, "-c", blocks[0]], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "raw returns" in proc.stdout and "raw state" in proc.stdout, proc.stdout


def _commands() -> list[str]:
    """Every ``python -m MODULE`` and ``python path.py`` the README names, once each; the
    examples take no options but ``--quick`` and run end to end in tests/test_new_family.py."""
    found = re.findall(r"python (-m [\w.]+|[\w/]+\.py)", README)
    out: list[str] = []
    for cmd in found:
        if cmd not in out and cmd != "-m pytest" and not cmd.startswith("examples/"):
            out.append(cmd)
    return out


def test_every_command_the_readme_names_answers_help():
    commands = _commands()
    assert "-m experiments.hiv" in commands and "-m experiments.aggregate" in commands
    # One interpreter runs them all (JAX imports once): each must exit 0 on --help.
    script = "\n".join(
        [
            "import runpy, sys",
            "for target in sys.argv[1:]:",
            "    module = target.startswith('-m ')",
            "    name = target[3:] if module else target",
            "    sys.argv = [name, '--help']",
            "    try:",
            "        if module:",
            "            runpy.run_module(name, run_name='__main__', alter_sys=True)",
            "        else:",
            "            runpy.run_path(name, run_name='__main__')",
            "    except SystemExit as e:",
            "        if e.code not in (0, None):",
            "            raise SystemExit(f'{target} --help exited {e.code}')",
            "    print('ok', target, flush=True)",
        ]
    )
    proc = subprocess.run(
        [sys.executable, "-c", script, *commands],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-3000:])
    assert proc.stdout.count("ok ") == len(commands), proc.stdout


@pytest.mark.slow  # a whole quick navigation pipeline: about two minutes of compiling
def test_readme_pipeline_snippet_runs_and_returns_typed_results():
    blocks = re.findall(r"```python\n(.*?)```", _section("The library"), re.S)
    assert len(blocks) >= 2, "the README's library section has no pipeline block"
    leaves = "print('policy leaves', len(__import__('jax').tree_util.tree_leaves(policy)))"
    code = blocks[1] + "\n" + leaves
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=900
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "'mean'" in proc.stdout and "policy leaves" in proc.stdout, proc.stdout


def _code_commands(text: str) -> list[str]:
    """The indented ``python -m`` commands of ``text``, continuation lines joined."""
    joined = text.replace("\\\n", " ")
    return [" ".join(c.split()) for c in re.findall(r"^    (python -m .+)$", joined, re.M)]


def test_the_scaling_options_are_shown_with_the_scaling_command():
    """--with-bpr and --inference-aware belong to python -m experiments.scaling only: every README
    command that names them is that one, and its parser takes it as written (issue 42, point 5)."""
    import shlex

    from experiments.scaling import study

    commands = _code_commands(_section("Does the latent earn its place?"))
    assert len(commands) == 3, commands
    assert sum("--with-bpr" in c for c in commands) == 3
    assert sum("--inference-aware" in c for c in commands) == 1
    for c in commands:
        s = study.parse_args(shlex.split(c)[3:])
        assert s.with_bpr and s.domain == "hiv" and s.seeds == (0, 1, 2)
    for c in _code_commands(README):  # nowhere beside another command
        if "--with-bpr" in c or "--inference-aware" in c:
            assert c.startswith("python -m experiments.scaling "), c
