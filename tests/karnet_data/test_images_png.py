"""The PNG settings of the frame encoder: lossless, smaller and pinned; recorded recipes from before
the settings existed keep the encoding they were built with."""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest

from karnet_data.errors import ConfigError
from karnet_data.format.images import decode_image
from karnet_data.stages.images import RECORDED_BEFORE_STRATEGY, ImageConfig, encode, to_square
from karnet_data.stages.recipe import IngestConfig, recorded_config
from tests.karnet_data import bag_factory as bf

LEGACY = ImageConfig(**RECORDED_BEFORE_STRATEGY)  # type: ignore[arg-type]


def camera_frame(texture: float = 12.0) -> np.ndarray:
    bgr = bf.frame_bgr(7, 1.0, texture=texture)
    grey = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), np.uint8)
    return to_square(grey, ImageConfig())


@pytest.mark.parametrize("strategy", ["default", "filtered", "huffman", "rle", "fixed"])
@pytest.mark.parametrize("row_filter", ["adaptive", "none", "sub", "up", "avg", "paeth"])
def test_every_png_setting_is_lossless(strategy: str, row_filter: str) -> None:
    frame = camera_frame()
    config = ImageConfig(png_strategy=strategy, png_filter=row_filter)  # type: ignore[arg-type]
    assert np.array_equal(decode_image(encode(frame, config)), frame)


def test_the_legacy_settings_are_opencvs_plain_level_1() -> None:
    frame = camera_frame()
    plain = bytes(cv2.imencode(".png", frame, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1])
    assert encode(frame, LEGACY) == plain


@pytest.mark.parametrize("texture", [12.0, 0.0])
def test_the_default_settings_give_frames_no_larger_than_the_legacy_ones(texture: float) -> None:
    frame = camera_frame(texture)
    assert len(encode(frame, ImageConfig())) < len(encode(frame, LEGACY))


def test_the_default_encoding_is_pinned() -> None:
    if cv2.__version__ != "5.1.0":  # its libpng and zlib make the bytes (as for the cards' version ids)
        pytest.skip(f"pinned with OpenCV 5.1.0, this is {cv2.__version__}")
    new = encode(camera_frame(), ImageConfig())
    assert (
        hashlib.sha256(new).hexdigest()[:16] == "dff1d290383754a7"
    )  # libpng and zlib as in opencv-python-headless 5.1


def test_a_recorded_recipe_without_the_settings_reads_as_the_legacy_encoding() -> None:
    recorded = {"image": {"size_px": 256, "resize": "crop", "codec": "png", "png_compression": 1}}
    assert recorded_config(recorded, "provenance.json: config").image == LEGACY
    assert recorded_config({}, "x").image == ImageConfig()  # nothing recorded: today's defaults
    explicit = {"image": {**recorded["image"], "png_strategy": "rle", "png_filter": "up"}}
    assert recorded_config(explicit, "x") == IngestConfig()


def test_a_recorded_recipe_that_is_not_an_object_is_one_error_naming_where() -> None:
    with pytest.raises(ConfigError, match=r"provenance\.json: config: expected an object"):
        recorded_config([1], "provenance.json: config")
