"""The contact sheet of an episode: what it reads, where it writes, what it refuses; the card's link."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from karnet_data.errors import DatasetError
from karnet_data.export.sheet import first_episode, picked_frames, read_episode, sheet_path, write_sheet
from karnet_data.format.dataset import open_dataset, read_content_meta
from karnet_data.lineage.card import render_card, sheet_files


def test_twelve_frames_are_spread_from_the_first_to_the_last() -> None:
    assert picked_frames(24) == [0, 2, 4, 6, 8, 10, 13, 15, 17, 19, 21, 23]
    assert picked_frames(5) == [0, 1, 2, 3, 4]  # fewer than asked: every frame
    assert picked_frames(30, 1) == [0]


def test_the_gnss_fixes_land_on_the_ekf_track_in_its_own_frame(tiny_highway: Path) -> None:
    ds = open_dataset(tiny_highway)
    view = read_episode(ds, first_episode(ds))
    assert len(view.fixes_m) >= 2  # 1 Hz fixes over a short episode
    # each fix against the nearest EKF position: metres (the fix noise and the filter's first seconds after
    # a 3-s warm-up), not the thousands of kilometres of a fix left in latitude/longitude or converted at
    # another origin
    nearest = np.min(np.linalg.norm(view.fixes_m[:, None, :] - view.track_m[None, :, :], axis=2), axis=1)
    assert float(nearest.max()) < 15.0 and float(np.median(nearest)) < 3.0
    assert view.t_s[0] == 0.0 and np.all(np.diff(view.t_s) > 0)  # time order across the split shards
    assert len(view.images) == len(view.t_s) == len(view.split)


def test_a_sheet_is_a_png_and_an_existing_file_is_kept_without_overwrite(
    tiny_highway: Path, tmp_path: Path
) -> None:
    ds = open_dataset(tiny_highway)
    episode = first_episode(ds)
    out = write_sheet(ds, episode, tmp_path / "sheets" / "one.png")
    image = cv2.imread(str(out))
    assert image is not None and image.shape == (1280, 1200, 3)  # 15 x 16 in at 80 dpi
    before = out.read_bytes()
    with pytest.raises(DatasetError, match=r"one\.png: already exists; pass --overwrite"):
        write_sheet(ds, episode, out)
    write_sheet(ds, episode, out, overwrite=True)
    assert out.read_bytes() == before  # the same episode draws the same bytes
    assert [p.name for p in out.parent.iterdir()] == ["one.png"]  # no temporary file left


def test_an_unknown_episode_and_a_folder_as_out_are_one_line_errors(
    tiny_highway: Path, tmp_path: Path
) -> None:
    ds = open_dataset(tiny_highway)
    with pytest.raises(DatasetError, match=r"no episode 'nope' \(its episodes: .*karnet dataset info"):
        write_sheet(ds, "nope", tmp_path / "x.png")
    with pytest.raises(DatasetError, match="is a folder; pass a file name"):
        write_sheet(ds, first_episode(ds), tmp_path)


def test_the_default_sheet_is_a_derived_file_the_card_links(tiny_highway: Path, tmp_path: Path) -> None:
    ds = open_dataset(tiny_highway)
    assert sheet_path(ds, "ep-1") == tiny_highway / "sheets" / "ep-1.png"
    (tmp_path / "sheets").mkdir()
    (tmp_path / "sheets" / "b.png").write_bytes(b"")
    (tmp_path / "sheets" / "a.png").write_bytes(b"")
    assert sheet_files(tmp_path) == ["sheets/a.png", "sheets/b.png"]
    assert sheet_files(tmp_path / "none") == []


def test_the_card_links_the_sheets_present_and_says_nothing_without_them(tiny_highway: Path) -> None:
    meta = (read_content_meta(tiny_highway), open_dataset(tiny_highway).version_id)
    with_sheets = render_card(*meta, sheets=["sheets/ep-a.png"])
    assert "[ep-a](sheets/ep-a.png)" in with_sheets
    assert "Contact sheets" not in render_card(*meta)
