"""Fixtures: tiny datasets in the pipeline's layout (see tiny_dataset.py)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from tests.karnet_models.tiny_dataset import write_tiny_dataset


@pytest.fixture(autouse=True, scope="session")
def _one_thread() -> None:
    # Small models on a shared 2-core machine: with 2 threads every op waits at a barrier for a thread
    # the neighbours descheduled (the suite took 150 s under load, 25 s with one thread). Session-wide,
    # so module fixtures (set up before function ones) train with the tests' thread count: float sums,
    # and so reruns, depend on it.
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The default tiny dataset, written once per session; tests must not modify it."""
    return write_tiny_dataset(tmp_path_factory.mktemp("tiny") / "dataset")


@pytest.fixture
def make_dataset(tmp_path: Path) -> Callable[..., Path]:
    """`make_dataset(episodes=..., row_group_frames=...)` writes a fresh dataset under tmp_path."""
    counter = iter(range(1000))

    def make(**kwargs: object) -> Path:
        return write_tiny_dataset(tmp_path / f"dataset-{next(counter)}", **kwargs)  # type: ignore[arg-type]

    return make
