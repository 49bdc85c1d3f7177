"""The README stays true: its library snippet runs and prints, and every command it names answers
``--help``."""

from __future__ import annotations

import os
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


@pytest.mark.pipeline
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


@pytest.mark.pipeline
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
    for expected in ("DPT score", "95% CI", "policy leaves"):
        assert expected in proc.stdout, proc.stdout


# --- links into the measured record -------------------------------------------------------------

# Pages a link may name before they exist (none now: every linked page is in the repository).
ALLOWED_MISSING: set[str] = set()
_SKIP_DIRS = {".git", ".venv", "runs", "build", "dist", "__pycache__", "node_modules"}
_MD_LINK = re.compile(r"\]\(([^)\s]+)\)")
_RECORD_REF = re.compile(r"(?:docs/)?((?:results|studies/[\w-]+)\.md)(?:#([\w-]+))?")


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading).replace("`", "").strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(markdown: str) -> set[str]:
    """Every heading anchor of a page, repeats numbered as GitHub numbers them (-1, -2, ...)."""
    seen: dict[str, int] = {}
    out: set[str] = set()
    fenced = False
    for line in markdown.splitlines():
        if line.startswith("```"):
            fenced = not fenced
        m = None if fenced else re.match(r"#{1,6} (.+?)#*\s*$", line)
        if m:
            base = slug(m.group(1))
            n = seen.get(base, 0)
            seen[base] = n + 1
            out.add(base if n == 0 else f"{base}-{n}")
    return out


def _files(*suffixes: str) -> list[Path]:
    """The repository's own files with these suffixes: git's tracked and unignored ones (a
    virtual environment inside the clone, as CI's, is not the project's), else a walk."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
            capture_output=True, text=True, check=True, timeout=60,
        ).stdout.splitlines()
        paths = [ROOT / line for line in out]
    except (OSError, subprocess.SubprocessError):
        paths = list(ROOT.rglob("*"))
    return sorted(
        p for p in paths
        if p.suffix in suffixes and p.is_file()
        and not _SKIP_DIRS.intersection(p.relative_to(ROOT).parts)
    )


def broken_links(root: Path, files: list[Path]) -> list[str]:
    """``file: target`` for each link that names a missing page or a heading it lacks: markdown
    links between pages (``[x](page.md#anchor)``, ``[x](#anchor)``) and, in any file, references
    to the measured record (``docs/results.md#anchor``, ``docs/studies/page.md#anchor``)."""
    cache: dict[Path, set[str] | None] = {}

    def resolves(page: Path, anchor: str) -> bool:
        rel = page.resolve().relative_to(root.resolve()).as_posix()
        if rel in ALLOWED_MISSING:
            return True
        if page not in cache:
            cache[page] = anchors(page.read_text()) if page.is_file() else None
        found = cache[page]
        return found is not None and (not anchor or anchor in found)

    out = []
    for f in files:
        text = f.read_text()
        targets: list[tuple[Path, str]] = []
        if f.suffix == ".md":
            for link in _MD_LINK.findall(text):
                path, _, anchor = link.partition("#")
                if re.match(r"[a-z]+:", path) or (path and not path.endswith(".md")):
                    continue  # a web address, an image or a source file
                targets.append((Path(os.path.normpath(f.parent / path)) if path else f, anchor))
        for page, anchor in _RECORD_REF.findall(text):
            targets.append((root / "docs" / page, anchor))
        for page, anchor in targets:
            if not resolves(page, anchor):
                name = page.relative_to(root) if page.is_relative_to(root) else page
                out.append(f"{f.relative_to(root)}: {name}" + (f"#{anchor}" if anchor else ""))
    return sorted(set(out))


def test_every_link_into_the_docs_resolves_to_a_heading():
    files = [f for f in _files(".md", ".py", ".txt", ".toml") if f != Path(__file__).resolve()]
    assert any(f.name == "results.md" for f in files)
    assert broken_links(ROOT, files) == []


def test_a_broken_link_is_caught(tmp_path):
    (tmp_path / "docs" / "studies").mkdir(parents=True)
    (tmp_path / "docs" / "results.md").write_text("# Record\n\n## Kept section\n")
    (tmp_path / "docs" / "studies" / "a.md").write_text(
        "# A study\n\n[up](../results.md#kept-section) [gone](../results.md#moved-away)\n")
    (tmp_path / "code.py").write_text(
        "# docs/results.md#kept-section, docs/studies/a.md#a-study, docs/studies/b.md#x,\n"
        "# docs/studies/a.md and docs/studies/c.md\n")
    files = [tmp_path / "docs" / "studies" / "a.md", tmp_path / "code.py"]
    assert broken_links(tmp_path, files) == [
        "code.py: docs/studies/b.md#x", "code.py: docs/studies/c.md",
        "docs/studies/a.md: docs/results.md#moved-away"]


def _code_commands(text: str) -> list[str]:
    """The indented ``python -m`` commands of ``text``, continuation lines joined."""
    joined = text.replace("\\\n", " ")
    return [" ".join(c.split()) for c in re.findall(r"^    (python -m .+)$", joined, re.M)]


def test_the_robust_comparisons_commands_parse_as_written():
    """The commands of "Does the latent earn its place?" are scaling studies its parser takes as
    written (issue 42, point 5)."""
    import shlex

    from experiments.scaling import study

    commands = _code_commands(_section("Does the latent earn its place?"))
    assert len(commands) == 2, commands
    for c in commands:
        s = study.parse_args(shlex.split(c)[3:])
        assert s.domain == "hiv" and s.seeds == (0, 1, 2)


def test_new_family_shows_the_experiment_module_as_it_is():
    doc = (ROOT / "docs" / "new_family.md").read_text()
    code = (ROOT / "examples" / "own_experiment.py").read_text().rstrip("\n")
    assert code in doc, "docs/new_family.md lacks examples/own_experiment.py as it is"
