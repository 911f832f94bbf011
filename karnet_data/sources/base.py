"""The source protocol and the typed registry of sources.

A source turns its inputs (bag files, a simulator recipe) into a sorted list of `Drive`s. Everything after
that (alignment, EKF, classes, images, shards) is shared, so a new source is a new module only.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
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
        """The source's full configuration as JSON values: recorded in provenance.json.

        Source files appear as `{"name", "sha256", "size"}` (their own names, `SourceFile`), never as
        paths: the description is part of the recipe and version ids, which must not depend on where
        the files lie or how their path was spelt.
        """
        ...


# factory(described, located): `described` is what `describe()` recorded; `located` maps the sha256 of
# each recorded source file to where `karnet dataset rebuild` found it on this machine.
SourceFactory = Callable[[dict[str, Any], Mapping[str, Path]], Source]
_REGISTRY: dict[str, SourceFactory] = {}


def register_source(name: str, factory: SourceFactory) -> None:
    """Register `factory(described, located) -> Source`, used by `karnet dataset rebuild`."""
    _REGISTRY[name] = factory


def source_names() -> list[str]:
    return sorted(_REGISTRY)


def get_source(name: str, described: dict[str, Any], located: Mapping[str, Path] | None = None) -> Source:
    """Rebuild a source from what its `describe()` recorded and where its files were found."""
    if name not in _REGISTRY:
        raise ConfigError(f"unknown source {name!r}; known sources: {', '.join(source_names())}")
    return _REGISTRY[name](described, located or {})
