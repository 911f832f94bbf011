"""`karnet ingest highway --view front`: the forward camera as a recorded view of the highway source."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data.build.pipeline import build_dataset
from karnet_data.config import from_dict, to_dict
from karnet_data.errors import ConfigError
from karnet_data.format.dataset import open_dataset
from karnet_data.sources.highway.command import ingest_command
from karnet_data.sources.highway.front_camera import FrontCameraConfig
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource, highway_ingest_config

runner = CliRunner()
FRONT = HighwayConfig(episodes=2, steps=12, view="front")


def files_of(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_the_front_view_records_its_camera_and_the_top_down_views_record_none() -> None:
    for view in ("heading_up", "world"):
        assert "front" not in HighwaySource(HighwayConfig(view=view)).describe()  # their recipe ids unchanged
    described = HighwaySource(FRONT).describe()
    assert described["front"] == to_dict(FrontCameraConfig())
    assert from_dict(HighwayConfig, described) == FRONT


def test_the_camera_belongs_to_the_front_view_and_shares_its_frame_size() -> None:
    with pytest.raises(ConfigError, match="is for view 'front', not 'world'"):
        HighwayConfig(view="world", front=FrontCameraConfig())
    with pytest.raises(ConfigError, match=r"front.image_px \(128\) must equal image_px \(256\)"):
        HighwayConfig(view="front", front=FrontCameraConfig(image_px=128))
    assert HighwayConfig(view="front", image_px=128).front == FrontCameraConfig(image_px=128)


def test_front_frames_show_sky_above_the_horizon_and_road_below() -> None:
    frames = [f.image for f in HighwaySource(FRONT).drives()[0].iter_frames()]
    camera = FrontCameraConfig()
    assert len(frames) == 12
    for image in frames:
        assert image is not None and image.shape == (256, 256) and image.dtype == np.uint8
        assert (image[: int(camera.horizon_row) - 1] == camera.sky_shade).all()  # nothing stands that high
        below = image[int(camera.horizon_row) + 20 :]
        assert (below == camera.road_shade).mean() > 0.3 and (below == camera.marking_shade).any()


def test_a_front_view_build_is_byte_identical_whatever_the_workers_and_threads(tmp_path: Path) -> None:
    ingest = highway_ingest_config()
    build_dataset(HighwaySource(FRONT), ingest, tmp_path / "one", workers=1, threads=1)
    build_dataset(HighwaySource(FRONT), ingest, tmp_path / "two", workers=2, threads=2)
    assert files_of(tmp_path / "one") == files_of(tmp_path / "two")


def test_ingest_view_front_records_the_camera_flags_and_the_card_prints_them(tmp_path: Path) -> None:
    out = tmp_path / "hw"
    args = ["ingest", "highway", "--out", str(out), "--episodes", "1", "--steps", "6", "--view", "front"]
    result = runner.invoke(app, [*args, "--camera-pitch-deg", "5", "--camera-hfov-deg", "70"])
    assert result.exit_code == 0, result.output
    source = json.loads((out / "meta" / "provenance.json").read_text())["source"]
    assert source["view"] == "front"
    camera = source["front"]
    assert (camera["pitch_deg"], camera["hfov_deg"], camera["height_m"]) == (5, 70, 1.5)
    command = ingest_command(
        {k: v for k, v in source.items() if k != "name"}, to_dict(highway_ingest_config())
    )
    assert "--view front --camera-height-m 1.5 --camera-pitch-deg 5.0 --camera-hfov-deg 70.0" in (
        command or ""
    )
    assert open_dataset(out).info.frames == 6


def test_camera_flags_without_the_front_view_are_a_usage_error(tmp_path: Path) -> None:
    result = runner.invoke(
        app, ["ingest", "highway", "--out", str(tmp_path / "hw"), "--camera-pitch-deg", "5"]
    )
    assert result.exit_code == 2 and "add --view front" in result.stderr
