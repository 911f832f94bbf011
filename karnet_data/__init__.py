"""karnet_data: driving logs into versioned, deterministic KARNet datasets.

The flow (see the README): a source yields drives; each drive's raw streams are aligned to the front
camera, filtered offline by the EKF, discretised into nine action classes, and written as Parquet
shards with a manifest whose sha256 is the dataset version id.
"""

from karnet_data.errors import KarnetError

# The one version source: pyproject.toml reads it (`dynamic = ["version"]`), recipes record it.
__version__ = "0.1.0"
FORMAT_VERSION = "2.1"  # 2.1: `command` a ClassLabel (int64), info.json columns with shape, names, units

__all__ = ["FORMAT_VERSION", "KarnetError", "__version__"]
