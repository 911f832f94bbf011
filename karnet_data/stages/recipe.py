"""The recipe of everything after the source: one config composed of every stage's config.

It sits with the stages (not with the build) so a stage, a source's preset and the pipeline can all
name it without importing upward.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from karnet_data.config import from_dict
from karnet_data.errors import ConfigError
from karnet_data.format.shards import ShardConfig
from karnet_data.stages.actions import ActionConfig
from karnet_data.stages.align import AlignConfig
from karnet_data.stages.ekf import EkfConfig
from karnet_data.stages.images import RECORDED_BEFORE_STRATEGY, ImageConfig
from karnet_data.stages.splits import SplitConfig


@dataclass(frozen=True, kw_only=True)
class IngestConfig:
    """Everything after the source: recorded whole in provenance.json."""

    align: AlignConfig = AlignConfig()
    ekf: EkfConfig = EkfConfig()
    actions: ActionConfig = ActionConfig()
    image: ImageConfig = ImageConfig()
    split: SplitConfig = SplitConfig()
    shards: ShardConfig = ShardConfig()


def recorded_config(data: Any, where: str) -> IngestConfig:
    """The config a dataset's provenance.json records, with the values of keys added since then that
    the build used (a missing key otherwise reads as today's default, which may encode differently)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected an object for IngestConfig, got {data!r}")
    image = data.get("image")
    if isinstance(image, dict):
        data = {**data, "image": {**RECORDED_BEFORE_STRATEGY, **image}}
    return from_dict(IngestConfig, data, where)
