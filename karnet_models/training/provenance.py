"""What made a run: the software, the machine and the command, recorded in its config.json.

`config.json` holds it under "provenance", beside "config": it never takes part in a run's identity
(`run_folder.identity`), so a resume from another machine, torch or command line is accepted, and it
is never read back as configuration. A resume appends its own entry under "resumes".
"""

from __future__ import annotations

import platform
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from karnet_data import __version__

# The folder holding karnet_models/: a git work tree where karnet runs from a checkout.
SOURCE_ROOT = Path(__file__).resolve().parents[2]
GIT_TIMEOUT_S = 5.0


def git_commit(root: Path = SOURCE_ROOT) -> str | None:
    """HEAD of the checkout karnet runs from; None when installed from a package, or git is missing.
    `root/.git` must exist, so a site-packages inside some other repository does not name its commit."""
    if not (root / ".git").exists():
        return None
    try:
        done = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=GIT_TIMEOUT_S, check=False,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    commit = done.stdout.strip()
    return commit if done.returncode == 0 and commit else None


def device_name(device: torch.device) -> str:
    """`cpu`, or `cuda:0 (NVIDIA H100 80GB HBM3)`: the card, since timings and numerics depend on it."""
    if device.type != "cuda":
        return str(device)
    return f"{device} ({torch.cuda.get_device_name(device)})"


def run_provenance(
    device: torch.device, dataset_version_id: str, warnings: Sequence[str] = ()
) -> dict[str, Any]:
    """The provenance entry of a run starting (or resuming) now on `device`."""
    return {
        "karnet_version": __version__,
        "torch_version": torch.__version__,
        "python_version": platform.python_version(),
        "device": device_name(device),
        "argv": list(sys.argv),
        "dataset_version_id": dataset_version_id,
        "git_commit": git_commit(),
        "warnings": list(warnings),
    }
