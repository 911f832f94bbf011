"""Sources of drives: one module per source, and the table of them by name (`registry.py`)."""

from karnet_data.sources.base import Source
from karnet_data.sources.registry import SOURCES, get_source, source_names

__all__ = ["SOURCES", "Source", "get_source", "source_names"]
