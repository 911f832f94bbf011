"""Sources of drives. Each is one module with a `Source` class registered by name."""

from karnet_data.sources.base import Source, get_source, register_source, source_names

__all__ = ["Source", "get_source", "register_source", "source_names"]
