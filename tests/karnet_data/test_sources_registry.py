"""The table of sources: importing it imports no source and registers nothing; every name rebuilds its
source from what that source recorded; an unknown name is refused with the known ones."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from karnet_data.errors import ConfigError
from karnet_data.sources import SOURCES, get_source, source_names
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource


def test_importing_the_table_imports_no_source_module() -> None:
    code = (
        "import json, sys; import karnet_data.sources.registry; "
        "print(json.dumps(sorted(m for m in sys.modules if m.startswith('karnet_data.sources.'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == ["karnet_data.sources.base", "karnet_data.sources.registry"]


def test_every_source_is_in_the_table() -> None:
    assert source_names() == sorted(SOURCES) == ["dagger", "highway", "rosbag", "udacity"]


def test_a_recorded_highway_source_rebuilds_to_its_description() -> None:
    source = HighwaySource(HighwayConfig(episodes=2, steps=3, seed=7))
    described = {"name": source.name, **source.describe()}
    rebuilt = get_source("highway", described)
    assert rebuilt.describe() == source.describe() and rebuilt.name == "highway"


def test_an_unknown_source_names_the_known_ones() -> None:
    with pytest.raises(
        ConfigError, match=r"unknown source 'carla'; known sources: dagger, highway, rosbag, udacity"
    ):
        get_source("carla", {})
