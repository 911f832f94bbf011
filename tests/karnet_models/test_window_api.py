"""The package's Python API: `WindowDataset` from `karnet_models`, in a DataLoader, and offsets in seconds."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from karnet_models import Normaliser, StateForm, WindowDataset, collate_windows, open_dataset
from karnet_models.errors import WindowError
from karnet_models.windows import frame_offsets
from tests.karnet_models.tiny_dataset import EpisodeSpec

LONG = (EpisodeSpec("ep-a", (("train", 30),)), EpisodeSpec("ep-b", (("validation", 12),)))


def test_importing_the_package_imports_no_torch() -> None:
    code = "import sys, karnet_models; print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"


def test_an_unknown_name_is_an_attribute_error() -> None:
    import karnet_models

    with pytest.raises(AttributeError, match="no attribute 'Nothing'"):
        karnet_models.Nothing  # noqa: B018


def test_a_dataloader_over_the_exported_window_dataset_gives_batches(tiny_dataset: Path) -> None:
    dataset = open_dataset(tiny_dataset)
    normaliser = Normaliser.from_dataset(dataset, StateForm.EGO)
    windows = WindowDataset(dataset, "train", window=4, normaliser=normaliser)
    batch = next(iter(DataLoader(windows, batch_size=3, collate_fn=collate_windows)))
    assert {k: tuple(v.shape) for k, v in batch.items()} == {
        "frames": (3, 4, 1, 256, 256), "state_c": (3, 4, 4), "state_p": (3, 4, 4), "label": (3,)
    }  # fmt: skip
    assert batch["frames"].dtype == torch.uint8 and batch["label"].dtype == torch.int64


@pytest.mark.parametrize(
    ("fps", "offsets_s", "frames"),
    [(20.0, (-0.5, -0.25, 0.0), (-10, -5, 0)), (10.0, (-0.5, -0.2, 0.0), (-5, -2, 0)),
     (20.0, (-0.15, -0.05), (-3, -1))],
)  # fmt: skip
def test_offsets_in_seconds_pick_those_frames_at_the_camera_rate(
    make_dataset: Callable[..., Path], fps: float, offsets_s: tuple[float, ...], frames: tuple[int, ...]
) -> None:
    dataset = open_dataset(make_dataset(episodes=LONG, image_size=32, fps=fps))
    normaliser = Normaliser.from_dataset(dataset)
    picked = WindowDataset.at_seconds(dataset, "train", offsets_s, normaliser=normaliser)
    whole = WindowDataset(dataset, "train", window=1 - frames[0], normaliser=normaliser)
    assert picked.window == whole.window and len(picked) == len(whole) > 0
    rows = np.asarray(frames) - frames[0]  # the offsets' rows of the whole window
    for i in (0, len(whole) - 1):
        item, full = picked[i], whole[i]
        assert torch.equal(item["frames"], full["frames"][rows])
        assert torch.equal(item["state_c"], full["state_c"][rows])
        assert item["label"] == full["label"]  # the window's last frame's, at offset 0 or not


def test_an_offset_between_frames_is_refused_with_the_rate_and_the_nearest_offsets(
    make_dataset: Callable[..., Path],
) -> None:
    dataset = open_dataset(make_dataset(episodes=LONG, image_size=32, fps=10.0))
    with pytest.raises(WindowError, match=r"offset -0.25 s is -2.5 frames at 10 fps.*-0.3 s \(-3 frames\) "
                       r"and -0.2 s \(-2 frames\)"):  # fmt: skip
        WindowDataset.at_seconds(dataset, "train", (-0.25, 0.0), normaliser=Normaliser.from_dataset(dataset))


def test_an_offset_within_one_percent_of_a_frame_is_that_frame() -> None:
    assert frame_offsets((-0.1004, -0.0498, 0.0), 20.0, "d") == (-2, -1, 0)
    with pytest.raises(WindowError, match="not a whole number"):
        frame_offsets((-0.1006,), 20.0, "d")


def test_offsets_after_the_last_frame_or_out_of_order_are_refused(tiny_dataset: Path) -> None:
    dataset = open_dataset(tiny_dataset)
    normaliser = Normaliser.from_dataset(dataset)
    with pytest.raises(WindowError, match="each <= 0"):
        WindowDataset.at_seconds(dataset, "train", (0.0, 0.5), normaliser=normaliser)
    with pytest.raises(WindowError, match="must increase"):
        WindowDataset(dataset, "train", window=4, normaliser=normaliser, offsets=(0, -2))
