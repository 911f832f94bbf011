"""A run's provenance: the git commit only of karnet's own checkout, and never a failure without git."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from karnet_models.training import provenance
from karnet_models.training.provenance import git_commit, run_provenance


def test_a_folder_that_is_no_checkout_has_no_commit(tmp_path: Path) -> None:
    assert git_commit(tmp_path) is None


def test_a_checkout_names_its_head(tmp_path: Path) -> None:
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    git = ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "commit", "-q", "--allow-empty", "-m", "one"], check=True)
    head = subprocess.run([*git, "rev-parse", "HEAD"], check=True, capture_output=True, text=True)
    assert git_commit(tmp_path) == head.stdout.strip()


def test_a_missing_git_records_no_commit_and_fails_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / ".git").mkdir()

    def missing(*args: object, **kwargs: object) -> None:
        raise FileNotFoundError("git")

    monkeypatch.setattr(provenance.subprocess, "run", missing)
    assert git_commit(tmp_path) is None
    assert run_provenance(torch.device("cpu"), "v" * 64)["git_commit"] is None
