"""The source protocol: what every source of drives gives the pipeline.

A source turns its inputs (bag files, a simulator recipe) into a sorted list of drives. Everything after
that (alignment, EKF, classes, images, shards) is shared, so a new source is a new module, plus its
factory in the table of sources (`registry.py`), which rebuilds it from what it recorded.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    from karnet_data.stages.frame_pool import IngestDrive


class Source(Protocol):
    """Yields the drives of a dataset, sorted by a stable id, and describes itself for provenance."""

    name: str

    def drives(self) -> Sequence[IngestDrive]:
        """Every drive, sorted by `drive_id` (never by discovery or completion order)."""
        ...

    def describe(self) -> dict[str, Any]:
        """The source's full configuration as JSON values: recorded in provenance.json.

        Source files appear as `{"name", "sha256", "size"}` (their own names, `SourceFile`), never as
        paths: the description is part of the recipe and version ids, which must not depend on where
        the files lie or how their path was spelt.
        """
        ...
