"""Built episodes kept for the next build of the same drive: DAgger rebuilds its base episodes every round.

An episode's shard bytes and summary depend only on the drive (its `cache_key()`: a simulated episode's
recipe and seed, a recorded drive's file by sha256), its episode index and split plan, the ingest config
and the versions of the format and the libraries (the pipeline's determinism). The key hashes all of
them, so a hit restores the bytes a fresh build would write without simulating or encoding again.
Drives without a `cache_key` (the bags: reading them is the work, and nothing rebuilds them in a loop)
are never cached.

An entry (`<root>/<key>/`: the summary, the shards, their sha256) is written in a temporary folder and
renamed, so a stopped build leaves no half entry; a shard whose sha256 no longer matches is a miss.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import pickle
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import karnet_data
from karnet_data import FORMAT_VERSION
from karnet_data.config import digest, to_dict
from karnet_data.lineage.manifest import library_versions
from karnet_data.records import sha256_file
from karnet_data.stages.drive import EpisodeSummary
from karnet_data.stages.recipe import IngestConfig

log = logging.getLogger(__name__)

SUMMARY = "summary.pkl"
HASHES = "sha256.json"


@functools.cache
def code_digest() -> str:
    """sha256 of karnet_data's sources: an edited stage, sensor or expert makes every key new (the
    package's version alone does not change with each edit)."""
    root = Path(karnet_data.__file__).parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


@dataclass(frozen=True)
class EpisodeCache:
    root: Path

    def key(self, drive: Any, index: int, plan: str, config: IngestConfig) -> str | None:
        """The entry of `drive` built as episode `index` under `plan` and `config`; None: not cacheable."""
        cache_key = getattr(drive, "cache_key", None)
        if cache_key is None:
            return None
        return digest({
            "drive": cache_key(), "kind": type(drive).__qualname__, "index": index, "plan": plan,
            "config": to_dict(config), "versions": library_versions(), "format": FORMAT_VERSION,
            "code": code_digest(),
        })  # fmt: skip

    def restore(self, key: str | None, into: Path) -> EpisodeSummary | None:
        """The summary of entry `key`, its shards copied under the dataset folder `into`; None: a miss
        (a damaged entry is removed, so the build stores it again)."""
        entry = self.root / key if key else None
        if entry is None or not entry.is_dir():
            return None
        try:
            hashes: dict[str, str] = json.loads((entry / HASHES).read_text())
            intact = all(sha256_file(entry / name) == sha for name, sha in hashes.items())
            summary: EpisodeSummary = pickle.loads((entry / SUMMARY).read_bytes())
        except (OSError, ValueError, pickle.UnpicklingError, AttributeError, EOFError):
            intact = False
        if not intact or set(summary.shards) != set(hashes):
            log.warning("episode cache %s: damaged; building the episode again", entry)
            self._remove(entry)
            return None
        for name in summary.shards:
            (into / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(entry / name, into / name)
        return summary

    def store(self, key: str | None, summary: EpisodeSummary, built: Path) -> None:
        """Keep `summary` and its shards (under the dataset folder `built`) as entry `key`."""
        if key is None or (self.root / key).is_dir():
            return
        partial = self.root / f".{key}.{os.getpid()}.tmp"
        try:
            for name in summary.shards:
                (partial / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(built / name, partial / name)
            partial.mkdir(parents=True, exist_ok=True)
            hashes = {name: sha256_file(partial / name) for name in summary.shards}
            (partial / HASHES).write_text(json.dumps(hashes, sort_keys=True))
            (partial / SUMMARY).write_bytes(pickle.dumps(summary))
            try:
                partial.rename(self.root / key)
            except OSError:
                if not (self.root / key / SUMMARY).is_file():  # not "another build stored it first"
                    raise
        finally:
            shutil.rmtree(partial, ignore_errors=True)

    def clear(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)

    def _remove(self, entry: Path) -> None:
        aside = entry.with_name(f".{entry.name}.{os.getpid()}.removed")  # out of the way first: atomic
        try:
            entry.rename(aside)
        except OSError:
            return
        shutil.rmtree(aside, ignore_errors=True)
