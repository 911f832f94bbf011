"""Typed records of the meta files: info.json, manifest.json and one column's train statistics.

Each is parsed once when a dataset is opened (a column's statistics when first asked for); a missing or
mistyped key is a DatasetError naming the file and the key. `raw` keeps the JSON object as read, for the
parts only passed through (the schema and class tables, counts, the card, `karnet dataset diff`). The
files on disk stay what the pipeline writes; these records only read them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from karnet_data.errors import DatasetError


class _Fields:
    """Typed access to one JSON object of `path`; `prefix` names where it sits (`image.`)."""

    def __init__(self, data: Any, path: Path, prefix: str = "") -> None:
        if not isinstance(data, dict):
            raise DatasetError(
                f"{path}: {prefix.rstrip('.') or 'the file'} is not a JSON object; rebuild the dataset"
            )
        self.data: dict[str, Any] = data
        self.path = path
        self.prefix = prefix

    def _get(self, key: str, kinds: tuple[type, ...], what: str, optional: bool) -> Any:
        if key not in self.data:
            if optional:
                return None
            raise DatasetError(f"{self.path}: missing key '{self.prefix}{key}'; rebuild the dataset")
        value = self.data[key]
        if value is None and optional:
            return None
        if isinstance(value, bool) or not isinstance(value, kinds):
            raise DatasetError(
                f"{self.path}: key '{self.prefix}{key}' is {value!r}, expected {what}; rebuild the dataset"
            )
        return value

    def text(self, key: str) -> str:
        return str(self._get(key, (str,), "a string", optional=False))

    def optional_text(self, key: str) -> str | None:
        value = self._get(key, (str,), "a string", optional=True)
        return None if value is None else str(value)

    def integer(self, key: str) -> int:
        return int(self._get(key, (int,), "an integer", optional=False))

    def number(self, key: str) -> float:
        return float(self._get(key, (int, float), "a number", optional=False))

    def optional_number(self, key: str) -> float | None:
        value = self._get(key, (int, float), "a number", optional=True)
        return None if value is None else float(value)

    def array(self, key: str) -> list[Any]:
        return list(self._get(key, (list,), "a list", optional=False))

    def child(self, key: str) -> _Fields:
        return _Fields(
            self._get(key, (dict,), "an object", optional=False), self.path, f"{self.prefix}{key}."
        )


@dataclass(frozen=True, kw_only=True)
class ImageInfo:
    height: int
    width: int
    channels: int
    codec: str
    resize: str | None = None  # absent from hand-made test datasets

    @staticmethod
    def parse(f: _Fields) -> ImageInfo:
        return ImageInfo(
            height=f.integer("height"),
            width=f.integer("width"),
            channels=f.integer("channels"),
            codec=f.text("codec"),
            resize=f.optional_text("resize"),
        )


@dataclass(frozen=True, kw_only=True)
class SplitInfo:
    episodes: int
    frames: int


@dataclass(frozen=True, kw_only=True)
class DatasetInfo:
    """meta/info.json: what the dataset holds, for readers that must not open the shards."""

    format_version: str
    episodes: int
    frames: int
    shards: tuple[str, ...]
    fps: float
    image: ImageInfo
    splits: Mapping[str, SplitInfo]
    class_histogram: Mapping[str, tuple[int, ...]]
    source: str | None = None  # the pipeline always writes these three
    recipe_id: str | None = None
    split_method: str | None = None
    raw: Mapping[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @staticmethod
    def parse(data: Any, path: Path) -> DatasetInfo:
        f = _Fields(data, path)
        splits, histogram = f.child("splits"), f.child("class_histogram")
        return DatasetInfo(
            format_version=f.text("format_version"),
            episodes=f.integer("episodes"),
            frames=f.integer("frames"),
            shards=tuple(str(s) for s in f.array("shards")),
            fps=f.number("fps"),
            image=ImageInfo.parse(f.child("image")),
            splits={
                s: SplitInfo(episodes=c.integer("episodes"), frames=c.integer("frames"))
                for s, c in ((s, splits.child(s)) for s in splits.data)
            },
            class_histogram={s: tuple(int(n) for n in histogram.array(s)) for s in histogram.data},
            source=f.optional_text("source"),
            recipe_id=f.optional_text("recipe_id"),
            split_method=f.optional_text("split_method"),
            raw=f.data,
        )


@dataclass(frozen=True, kw_only=True)
class FileEntry:
    path: str
    size: int
    sha256: str

    def to_dict(self) -> dict[str, Any]:
        """As written in manifest.json."""
        return {"path": self.path, "size": self.size, "sha256": self.sha256}


@dataclass(frozen=True, kw_only=True)
class Manifest:
    """meta/manifest.json: every file with its size and sha256, and the version id of the content."""

    version_id: str
    files: tuple[FileEntry, ...]
    format_version: str | None = None

    @staticmethod
    def parse(data: Any, path: Path) -> Manifest:
        f = _Fields(data, path)
        entries = [_Fields(e, path, f"files[{i}].") for i, e in enumerate(f.array("files"))]
        return Manifest(
            version_id=f.text("version_id"),
            files=tuple(
                FileEntry(path=e.text("path"), size=e.integer("size"), sha256=e.text("sha256"))
                for e in entries
            ),
            format_version=f.optional_text("format_version"),
        )

    def entries(self) -> list[dict[str, Any]]:
        """The file entries as plain dicts, the form `version_id_of` hashes."""
        return [e.to_dict() for e in self.files]


@dataclass(frozen=True, kw_only=True)
class ColumnStats:
    """One column's train-split moments in stats.json; all but `count` are None for an empty split."""

    count: int
    mean: float | None
    std: float | None
    min: float | None
    max: float | None

    @staticmethod
    def parse(data: Any, path: Path, column: str) -> ColumnStats:
        f = _Fields(data, path, f"columns.{column}.")
        return ColumnStats(
            count=f.integer("count"),
            mean=f.optional_number("mean"),
            std=f.optional_number("std"),
            min=f.optional_number("min"),
            max=f.optional_number("max"),
        )
