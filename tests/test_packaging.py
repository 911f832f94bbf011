"""pyproject.toml: a plain install holds only what ingest, train and reproduce need; one version source."""

from __future__ import annotations

import importlib.metadata
import tomllib
from pathlib import Path
from typing import Any

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

import karnet_data

ROOT = Path(__file__).resolve().parents[1]
# What only the tests, CI or an extra use: none may reach `pip install -e .`.
DEV_ONLY = {"ray", "moto", "boto3", "pytest", "hypothesis", "datasets", "duckdb", "tensorboard", "ruff",
            "mypy"}  # fmt: skip


def _project() -> dict[str, Any]:
    project: dict[str, Any] = tomllib.loads((ROOT / "pyproject.toml").read_text("utf-8"))["project"]
    return project


def _name(requirement: str) -> str:
    """The distribution a requirement names, normalised (`ray[client]>=2.9` -> `ray`)."""
    return canonicalize_name(Requirement(requirement).name)


def test_the_core_dependencies_hold_no_dev_only_package() -> None:
    core = {_name(r) for r in _project()["dependencies"]}
    assert core, "no core dependencies read"
    assert core.isdisjoint(DEV_ONLY), sorted(core & DEV_ONLY)


def test_each_kind_of_user_has_its_extra_and_dev_holds_what_the_others_add() -> None:
    extras = _project()["optional-dependencies"]
    assert {"ray", "s3", "tensorboard", "rl", "dev"} <= set(extras)
    dev = {_name(r) for r in extras["dev"]}
    for extra in ("ray", "s3", "tensorboard", "rl"):
        assert {_name(r) for r in extras[extra]} <= dev, extra
    assert {"pytest", "hypothesis", "moto", "datasets", "duckdb"} <= dev


def test_torch_is_a_range_that_the_tested_2_13_0_satisfies() -> None:
    (torch,) = [Requirement(r) for r in _project()["dependencies"] if _name(r) == "torch"]
    assert torch.specifier.contains("2.13.0")  # the release the README installs and the pins were tested with


def test_the_version_has_one_source_which_the_installed_metadata_reports() -> None:
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text("utf-8"))
    assert "version" not in pyproject["project"] and "version" in pyproject["project"]["dynamic"]
    assert pyproject["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "karnet_data.__version__"}
    assert importlib.metadata.version("karnet") == karnet_data.__version__


def test_the_licence_file_is_the_mit_licence_that_the_metadata_names() -> None:
    assert _project()["license"] == {"text": "MIT"}
    assert (ROOT / "LICENSE").read_text("utf-8").startswith("MIT License")


def _pip_installs(commands: list[str]) -> list[str]:
    """The arguments of each `pip install` in a list of shell commands (`--quiet` and `python -m` aside)."""
    installs = []
    for command in commands:
        words = command.replace("python -m pip", "pip").split()
        if words[:2] == ["pip", "install"]:
            installs.append(" ".join(w for w in words[2:] if w != "--quiet"))
    return installs


def test_ci_installs_and_tests_exactly_as_the_readme_sets_up() -> None:
    readme = (ROOT / "README.md").read_text("utf-8")
    block = readme.split("## Set up for development", 1)[1].split("```bash\n", 1)[1].split("```", 1)[0]
    readme_commands = [c.strip() for line in block.splitlines() for c in line.split("&&")]
    ci_commands = [line.strip() for line in (ROOT / ".ci" / "run").read_text("utf-8").splitlines()]
    ci_installs = [a for a in _pip_installs(ci_commands) if a != "--upgrade pip"]
    assert _pip_installs(readme_commands) == ci_installs == ["torch==2.13.0", '-e ".[dev]"']
    assert "python -m pytest" in readme_commands and "python -m pytest" in ci_commands
