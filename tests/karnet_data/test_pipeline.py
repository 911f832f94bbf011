"""The whole highway-env path into a dataset: format, determinism, verification, safety."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from karnet_data.build import pipeline
from karnet_data.build.pipeline import build_dataset
from karnet_data.errors import DatasetError, SourceError
from karnet_data.format.dataset import open_dataset
from karnet_data.lineage.commit import refresh_derived
from karnet_data.lineage.manifest import verify
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource
from karnet_data.sources.highway.sensors import SensorConfig
from karnet_data.stages.recipe import IngestConfig

REQUIRED_COLUMNS = {
    "episode_id", "frame_index", "t_ns", "image", "steering_rad", "accel_mps2", "action_class",
    "ekf_corrected", "ekf_predicted", "split", "imu_ax_mps2", "gnss_lat_deg", "stale_imu_ns", "stale_gnss_ns",
}  # fmt: skip


def files_of(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_shards_read_with_pyarrow_alone(tiny_highway: Path) -> None:
    ds = open_dataset(tiny_highway)
    # three episodes cut into time blocks: a shard per episode and split, in its split's folder
    assert [p.relative_to(ds.root).parent.as_posix() for p in ds.shard_paths()] == [
        "data/train",
        "data/validation",
        "data/test",
    ] * 3
    for shard in ds.shard_paths():
        table = pq.read_table(shard)
        assert set(table.column_names) >= REQUIRED_COLUMNS
        t_ns = np.asarray(table["t_ns"])
        assert (np.diff(t_ns) > 0).all()
        assert (np.diff(np.asarray(table["frame_index"])) == 1).all()  # the episode's frame numbers
        image = cv2.imdecode(
            np.frombuffer(table["image"][0].as_py()["bytes"], np.uint8), cv2.IMREAD_UNCHANGED
        )
        assert image.shape == (256, 256) and image.dtype == np.uint8
        assert len(set(table["episode_id"].to_pylist())) == 1  # an episode per shard
        assert pq.ParquetFile(shard).metadata.row_group(0).num_rows <= 256


def test_meta_files_describe_the_data(tiny_highway: Path) -> None:
    ds = open_dataset(tiny_highway)
    frames = sum(pq.read_metadata(p).num_rows for p in ds.shard_paths())
    assert ds.info.frames == frames == sum(s.frames for s in ds.info.splits.values())
    assert sum(sum(h) for h in ds.info.class_histogram.values()) == frames
    assert ds.info.split_method == "time_blocks"
    assert all(ds.info.splits[s].frames > 0 for s in ("train", "validation", "test"))
    assert ds.stats.split == "train"
    assert ds.column_stats("ekf_corrected[2]").count == ds.info.splits["train"].frames
    assert len(ds.version_id) == 64 and ds.episodes().num_rows == 3
    card = (tiny_highway / "README.md").read_text()
    assert ds.version_id in card and card.startswith("---\n")


@pytest.mark.parametrize("camera_hz", [10, 25])
def test_info_fps_is_the_camera_rate(tmp_path: Path, camera_hz: int) -> None:
    """Without stamp jitter the frames are exactly 1/camera_hz apart: fps is that rate, whatever the
    library versions (the golden card, which would also catch a wrong fps, skips when they differ)."""
    config = HighwayConfig(
        episodes=2, steps=8, camera_hz=camera_hz, sensors=SensorConfig(camera_jitter_ms=0.0)
    )
    build_dataset(HighwaySource(config), IngestConfig(), tmp_path / "hw")
    ds = open_dataset(tmp_path / "hw")
    assert ds.info.frames > ds.info.episodes  # at least two frames an episode: an interval to measure
    assert ds.info.fps == pytest.approx(camera_hz, abs=1e-3)


def test_same_arguments_give_identical_files_whatever_the_workers(tmp_path: Path, tiny_highway: Path) -> None:
    from tests.conftest import TINY_HIGHWAY

    build_dataset(HighwaySource(HighwayConfig(**TINY_HIGHWAY)), IngestConfig(), tmp_path / "two", workers=2)
    assert files_of(tmp_path / "two") == files_of(tiny_highway)


def test_verify_names_the_shard_with_one_flipped_byte(tmp_path: Path, tiny_highway: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(tiny_highway, copy)
    assert verify(copy, open_dataset(copy).manifest) == []
    shard = copy / "data" / "train" / "shard-00001.parquet"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    assert verify(copy, open_dataset(copy).manifest) == [
        "data/train/shard-00001.parquet: sha256 differs from the manifest (the file was modified)"
    ]


def test_a_refreshed_card_is_the_built_card(tmp_path: Path, tiny_highway: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(tiny_highway, copy)
    refresh_derived(copy)
    assert files_of(copy) == files_of(tiny_highway)


def test_existing_output_is_refused_without_overwrite(tiny_highway: Path) -> None:
    with pytest.raises(DatasetError, match="already exists and is not empty; pass --overwrite"):
        build_dataset(HighwaySource(HighwayConfig(episodes=1, steps=2)), IngestConfig(), tiny_highway)


def test_an_interrupted_build_leaves_nothing_behind(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = pipeline.process_drive

    def fail_on_second(drive, index, *args, **kwargs):  # type: ignore[no-untyped-def]
        if index == 1:
            raise SourceError("simulated crash in episode 1")
        return real(drive, index, *args, **kwargs)

    monkeypatch.setattr(pipeline, "process_drive", fail_on_second)
    with pytest.raises(SourceError, match="simulated crash"):
        build_dataset(HighwaySource(HighwayConfig(episodes=2, steps=4)), IngestConfig(), tmp_path / "hw")
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_only_when_complete(tmp_path: Path) -> None:
    out = tmp_path / "hw"
    first = build_dataset(HighwaySource(HighwayConfig(episodes=1, steps=4, seed=1)), IngestConfig(), out)
    second = build_dataset(
        HighwaySource(HighwayConfig(episodes=1, steps=4, seed=2)), IngestConfig(), out, overwrite=True
    )
    assert first.version_id != second.version_id
    assert open_dataset(out).version_id == second.version_id
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hw"]


def test_planned_recipe_id_is_the_recorded_one(tiny_highway: Path) -> None:
    from tests.conftest import TINY_HIGHWAY

    source = HighwaySource(HighwayConfig(**TINY_HIGHWAY))
    assert pipeline.planned_recipe_id(source, IngestConfig()) == open_dataset(tiny_highway).recipe_id
