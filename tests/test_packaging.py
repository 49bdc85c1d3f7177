"""What an install of the project puts in an environment (issue 32, point 4): the ``dpt_jax``
package alone, so that a user's own ``experiments`` or ``benchmarks`` is not shadowed; the
experiments and benchmarks run from the clone (``python -m experiments.hiv`` from its root)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import setuptools

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

ROOT = Path(__file__).resolve().parents[1]


def _config() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def _packages() -> list[str]:
    """The packages setuptools' discovery finds from pyproject.toml's ``packages.find``."""
    find = _config()["packages"]["find"]
    # pyproject's packages.find discovers namespace packages unless told otherwise
    finder = (
        setuptools.find_namespace_packages if find.get("namespaces", True)
        else setuptools.find_packages
    )
    where = ROOT / find.get("where", ["."])[0]
    return finder(
        where=str(where), include=find.get("include", ["*"]), exclude=find.get("exclude", [])
    )


def test_the_install_holds_dpt_jax_alone():
    cfg = _config()
    assert "py-modules" not in cfg and isinstance(cfg["packages"], dict)
    packages = _packages()
    assert {p.split(".")[0] for p in packages} == {"dpt_jax"}, packages
    # every subpackage with modules is found (none left out by the include patterns)
    on_disk = {
        ".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "dpt_jax").rglob("*.py")
    }
    assert on_disk <= set(packages), on_disk - set(packages)
    assert (ROOT / "dpt_jax" / "data").is_dir() and cfg["package-data"]["dpt_jax"]


@pytest.mark.pipeline
def test_experiments_and_benchmarks_still_run_from_the_clone():
    for module in ("experiments.hiv", "benchmarks.dpt_vs_hipmdp"):
        proc = subprocess.run(
            [sys.executable, "-m", module, "--help"], cwd=ROOT, capture_output=True, text=True,
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout.startswith("usage:")
    # a bad flag as a program: one line and status 2 (the in-process cases: test_pipeline.py)
    proc = subprocess.run([sys.executable, "-m", "experiments.navigation", "--runs", "0"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "eval.num_runs" in lines[0], proc.stderr


def _name(requirement: str) -> str:
    import re

    return re.split(r"[<>=!~\[; ]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def test_constraints_pin_every_requirement():
    """constraints.txt (issue 30) pins every direct requirement and extra to one version, within
    the range pyproject allows."""

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = list(project["dependencies"])
    for extra in project["optional-dependencies"].values():
        wanted += extra
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, version = line.partition("==")
            assert version, f"constraints.txt: {line!r} is not pinned with =="
            pins[_name(name)] = version
    from packaging.requirements import Requirement

    for req in wanted:
        r = Requirement(req)
        name = _name(r.name)
        assert name in pins, f"constraints.txt does not pin {name}"
        assert r.specifier.contains(pins[name]), f"{name}=={pins[name]} is outside {r.specifier}"
