"""The episode cache: a build restores the episodes built before, and writes the same bytes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from karnet_data.build.episode_cache import EpisodeCache
from karnet_data.build.pipeline import build_dataset
from karnet_data.build.ray_runner import RayCluster
from karnet_data.errors import ConfigError
from karnet_data.sources.highway import rollout
from karnet_data.sources.highway.dagger import DaggerSource
from karnet_data.sources.highway.drive_log import write_drive_log
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource, highway_ingest_config
from karnet_data.stages.splits import PROVISIONAL, TIME_BLOCKS, plan_splits
from karnet_models.experiment.closed_loop.environment import DriveConfig, logged_episode
from karnet_models.experiment.closed_loop.policies import StraightPolicy

BASE = HighwayConfig(episodes=3, steps=30, image_px=32)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def aggregate(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, DaggerSource]:
    """A DAgger-shaped source: the base recipe's episodes and one logged drive."""
    root = tmp_path_factory.mktemp("cache")
    drive = dataclasses.replace(DriveConfig(highway=BASE), route_m=20.0, time_limit_s=3.0)
    log = logged_episode(StraightPolicy(), drive, 11, expert_share=0.0, lineage={"round": 1})[1]
    write_drive_log(log, root / "round-01-drive-000.parquet")
    return root, DaggerSource.of(BASE, [root / "round-01-drive-000.parquet"])


def test_the_aggregate_restores_the_base_episodes_and_writes_the_same_bytes(
    aggregate: tuple[Path, DaggerSource], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root, source = aggregate
    cache, ingest = EpisodeCache(tmp_path / "cache"), highway_ingest_config()
    build_dataset(HighwaySource(BASE), ingest, tmp_path / "base", cache=cache)
    assert len(list(cache.root.iterdir())) == 3  # one entry per base episode
    plain = build_dataset(source, ingest, tmp_path / "plain", inputs=[root])

    def no_simulation(*_: object) -> None:
        raise AssertionError("a cached episode was simulated again")

    monkeypatch.setattr(rollout, "simulate", no_simulation)
    cached = build_dataset(source, ingest, tmp_path / "cached", inputs=[root], cache=cache)
    assert cached.version_id == plain.version_id
    assert _files(tmp_path / "cached") == _files(tmp_path / "plain")
    assert len(list(cache.root.iterdir())) == 4  # and the log's episode, for the next round


def test_a_changed_entry_is_built_again(aggregate: tuple[Path, DaggerSource], tmp_path: Path) -> None:
    root, source = aggregate
    cache, ingest = EpisodeCache(tmp_path / "cache"), highway_ingest_config()
    first = build_dataset(source, ingest, tmp_path / "first", inputs=[root], cache=cache)
    shard = next(cache.root.rglob("*.parquet"))
    shard.write_bytes(shard.read_bytes()[:-10])  # a damaged entry
    entries = len(list(cache.root.iterdir()))
    again = build_dataset(source, ingest, tmp_path / "again", inputs=[root], cache=cache)
    assert again.version_id == first.version_id
    assert len(list(cache.root.iterdir())) == entries  # stored again, intact
    drives = source.drives()
    plan = plan_splits([d.drive_id for d in drives], ingest.split, [getattr(d, "train_only", False) for d in drives])
    assert all(cache.restore(cache.key(d, i, plan[i], ingest), tmp_path / "r") for i, d in enumerate(drives))


def test_drives_without_a_cache_key_are_never_cached(tmp_path: Path) -> None:
    class Bag:  # a drive of a source whose reading is the work: no cache_key
        pass

    assert EpisodeCache(tmp_path).key(Bag(), 0, "train", highway_ingest_config()) is None
    assert EpisodeCache(tmp_path).restore(None, tmp_path) is None


def test_the_key_follows_the_drive_index_plan_and_config(aggregate: tuple[Path, DaggerSource]) -> None:
    _, source = aggregate
    drive, other = HighwaySource(BASE).drives()[:2]
    logged = source.drives()[-1]
    cache, ingest = EpisodeCache(Path("unused")), highway_ingest_config()
    smaller = dataclasses.replace(ingest, image=dataclasses.replace(ingest.image, size_px=16))
    keys = [
        cache.key(drive, 0, TIME_BLOCKS, ingest),
        cache.key(drive, 1, TIME_BLOCKS, ingest),
        cache.key(drive, 0, PROVISIONAL, ingest),
        cache.key(drive, 0, TIME_BLOCKS, smaller),
        cache.key(other, 0, TIME_BLOCKS, ingest),
        cache.key(logged, 0, TIME_BLOCKS, ingest),
    ]
    assert len(set(keys)) == len(keys) and keys[0] == cache.key(drive, 0, TIME_BLOCKS, ingest)


def test_ray_and_a_cache_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="episode cache builds on this machine"):
        build_dataset(
            HighwaySource(BASE), highway_ingest_config(), tmp_path / "out", ray=RayCluster(),
            cache=EpisodeCache(tmp_path / "cache"),
        )  # fmt: skip
