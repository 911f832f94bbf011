"""Every source by name, in one static table: the factories that rebuild a source from its record.

A factory turns what a source's `describe()` recorded (provenance.json) and where `karnet dataset rebuild`
found its files into the source again. Each imports its source's module when it is called, so importing
this table is cheap and registers nothing; a source module that fails to import fails when its source
is asked for, with its own error. The source modules never import this one.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

from karnet_data.errors import ConfigError
from karnet_data.sources.base import Source

# factory(described, located): `described` is what `describe()` recorded; `located` maps the sha256 of
# each recorded source file to where it was found on this machine.
SourceFactory = Callable[[dict[str, Any], Mapping[str, Path]], Source]


def _highway(described: dict[str, Any], located: Mapping[str, Path]) -> Source:
    from karnet_data.sources.highway.rollout import source_from_description

    return source_from_description(described, located)


def _dagger(described: dict[str, Any], located: Mapping[str, Path]) -> Source:
    from karnet_data.sources.highway.dagger import source_from_description

    return source_from_description(described, located)


def _rosbag(described: dict[str, Any], located: Mapping[str, Path]) -> Source:
    from karnet_data.sources.rosbag.source import source_from_description

    return source_from_description(described, located)


def _udacity(described: dict[str, Any], located: Mapping[str, Path]) -> Source:
    from karnet_data.sources.rosbag.udacity import source_from_description

    return source_from_description(described, located)


SOURCES: Mapping[str, SourceFactory] = MappingProxyType(
    {"dagger": _dagger, "highway": _highway, "rosbag": _rosbag, "udacity": _udacity}
)


def source_names() -> list[str]:
    return sorted(SOURCES)


def get_source(name: str, described: dict[str, Any], located: Mapping[str, Path] | None = None) -> Source:
    """Rebuild a source from what its `describe()` recorded and where its files were found."""
    factory = SOURCES.get(name)
    if factory is None:
        raise ConfigError(f"unknown source {name!r}; known sources: {', '.join(source_names())}")
    return factory(described, located or {})
