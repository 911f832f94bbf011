"""The source protocol and the typed registry of sources.

A source turns its inputs (bag files, a simulator recipe) into a sorted list of `Drive`s. Everything after
that (alignment, EKF, classes, images, shards) is shared, so a new source is a new module only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

from karnet_data.errors import ConfigError
from karnet_data.records import Drive


@runtime_checkable
class Source(Protocol):
    """Yields the drives of a dataset, sorted by a stable id, and describes itself for provenance."""

    name: str

    def drives(self) -> Sequence[Drive]:
        """Every drive, sorted by `drive_id` (never by discovery or completion order)."""
        ...

    def describe(self) -> dict[str, Any]:
        """The source's full configuration as JSON values: recorded in provenance.json."""
        ...


SourceFactory = Callable[[dict[str, Any]], Source]
_REGISTRY: dict[str, SourceFactory] = {}


def register_source(name: str, factory: SourceFactory) -> None:
    """Register `factory(described_config) -> Source`, used by `karnet dataset rebuild`."""
    _REGISTRY[name] = factory


def source_names() -> list[str]:
    return sorted(_REGISTRY)


def get_source(name: str, described: dict[str, Any]) -> Source:
    """Rebuild a source from what its `describe()` recorded."""
    if name not in _REGISTRY:
        raise ConfigError(f"unknown source {name!r}; known sources: {', '.join(source_names())}")
    return _REGISTRY[name](described)
