"""Drive logs (sources.highway.drive_log): a recorded closed-loop episode round-trips, byte for byte."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from karnet_data.errors import SourceError
from karnet_data.sources.highway.drive_log import DriveLog, read_drive_log, write_drive_log


def _log(seed: int = 7) -> DriveLog:
    rng = np.random.default_rng(seed)
    steps, frame_steps = 12, np.array([3, 8], np.int64)
    return DriveLog(
        seed=seed,
        state=rng.normal(size=(steps, 7)),
        decisions=rng.normal(size=(steps, 2)),
        lane_change=np.array([0] * 6 + [1] * 4 + [-1] * 2, np.int64),
        frame_steps=frame_steps,
        frames=[rng.integers(0, 256, (16, 16), dtype=np.uint8) for _ in frame_steps],
        plans=rng.normal(size=(2, 5)),
        crashed=True,
        lineage={"round": 2, "policy": "runs/wp", "expert_share": 0.25},
    )


def test_a_drive_log_reads_back_what_was_written(tmp_path: Path) -> None:
    log = _log()
    write_drive_log(log, tmp_path / "a.parquet")
    back = read_drive_log(tmp_path / "a.parquet")
    for name in ("state", "decisions", "lane_change", "frame_steps", "plans"):
        np.testing.assert_array_equal(getattr(back, name), getattr(log, name), err_msg=name)
    assert all(np.array_equal(a, b) for a, b in zip(back.frames, log.frames, strict=True))
    assert (back.seed, back.crashed, back.lineage) == (7, True, log.lineage)


def test_the_same_log_gives_the_same_bytes_and_no_temporary_file(tmp_path: Path) -> None:
    write_drive_log(_log(), tmp_path / "a.parquet")
    write_drive_log(_log(), tmp_path / "b.parquet")
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.parquet", "b.parquet"]


def test_a_file_that_is_no_drive_log_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "notes.parquet"
    bad.write_text("not parquet")
    with pytest.raises(SourceError, match=r"notes.parquet: not a karnet drive log"):
        read_drive_log(bad)
