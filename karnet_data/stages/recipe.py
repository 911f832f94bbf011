"""The recipe of everything after the source: one config composed of every stage's config.

It sits with the stages (not with the build) so a stage, a source's preset and the pipeline can all
name it without importing upward.
"""

from __future__ import annotations

from dataclasses import dataclass

from karnet_data.format.shards import ShardConfig
from karnet_data.stages.actions import ActionConfig
from karnet_data.stages.align import AlignConfig
from karnet_data.stages.ekf import EkfConfig
from karnet_data.stages.images import ImageConfig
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
