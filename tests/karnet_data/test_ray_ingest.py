"""`--ray`: drives as Ray tasks on a local 2-CPU instance give the files of `--workers 1`, byte for byte;
retries, failures, stops and progress. Ray starts once for the module (a few seconds), except in the
first test, which checks that a build starts and stops its own instance."""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from karnet_data.build.pipeline import build_dataset
from karnet_data.build.ray_runner import RayCluster
from karnet_data.errors import ConfigError, SourceError
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource
from karnet_data.sources.rosbag.udacity import UdacitySource
from karnet_data.stages.recipe import IngestConfig
from tests.karnet_data import bag_factory as bf

ray = pytest.importorskip("ray")


def files_of(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


class Ticks:
    """A build's progress: frames and episodes reported."""

    def __init__(self) -> None:
        self.frames = self.episodes = 0

    def __call__(self, kind: str, n: int) -> None:
        if kind == "frames":
            self.frames += n
        else:
            self.episodes += n


def test_a_local_ray_instance_builds_highway_rollouts_as_one_worker_does(
    tmp_path: Path, tiny_highway: Path
) -> None:
    from tests.conftest import TINY_HIGHWAY

    assert not ray.is_initialized(), "this test must run before the module's Ray instance starts"
    handlers: set[Any] = set()

    def own_handler(signum: int, frame: Any) -> None:  # stands for the CLI's (SIGTERM -> exception)
        raise AssertionError("not called")

    def progress(kind: str, n: int) -> None:
        ticks(kind, n)
        handlers.add(signal.getsignal(signal.SIGTERM))

    ticks, previous = Ticks(), signal.signal(signal.SIGTERM, own_handler)
    try:
        result = build_dataset(
            HighwaySource(HighwayConfig(**TINY_HIGHWAY)),
            IngestConfig(),
            tmp_path / "ray",
            ray=RayCluster(local_cpus=2),
            progress=progress,
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert files_of(tmp_path / "ray") == files_of(tiny_highway)  # the same shards, hence the version id
    assert (ticks.frames, ticks.episodes) == (result.frames, 3)
    assert handlers == {own_handler}  # ray.init's own SIGTERM handler (sys.exit) was undone
    assert not ray.is_initialized()  # the instance it started is stopped


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    """A 2-CPU local instance for the module; builds use it and leave it running."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1")
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two Udacity-shaped drives of 40 frames, in two folders."""
    root = tmp_path_factory.mktemp("bags")
    spec = bf.BagSpec(duration_s=2.0, texture=12.0)
    bf.write_drive(root / "a", spec, stem="2016-11-18-10-00-00")
    bf.write_drive(root / "b", bf.BagSpec(duration_s=2.0, texture=12.0, seed=1), stem="2016-11-18-11-00-00")
    return root


@pytest.fixture(scope="module")
def one_worker(bags: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    out = tmp_path_factory.mktemp("one") / "ds"
    build_dataset(UdacitySource([bags]), IngestConfig(), out, workers=1)
    return files_of(out)


def test_ray_builds_udacity_bags_as_one_worker_does(
    local_ray: None, bags: Path, one_worker: dict[str, bytes], tmp_path: Path
) -> None:
    ticks = Ticks()
    result = build_dataset(
        UdacitySource([bags]), IngestConfig(), tmp_path / "ray", ray=RayCluster(), progress=ticks
    )
    assert len([name for name in one_worker if name.endswith(".parquet")]) >= 2
    assert files_of(tmp_path / "ray") == one_worker
    assert (ticks.frames, ticks.episodes) == (result.frames, 2)


class FlakySource:
    """The bags' source whose first drive fails on its first try only (a marker file says it was tried),
    in the way `fault` names; its recipe and files are those of the plain source."""

    name = "udacity"

    def __init__(self, bags: Path, marker: Path, fault: str) -> None:
        self.inner, self.marker, self.fault = UdacitySource([bags]), marker, fault

    def drives(self) -> list[Any]:
        first, *rest = self.inner.drives()
        return [FlakyDrive(first, self.marker, self.fault), *rest]

    def describe(self) -> dict[str, Any]:
        return self.inner.describe()


class FlakyDrive:
    def __init__(self, inner: Any, marker: Path, fault: str) -> None:
        self.inner, self.marker, self.fault = inner, marker, fault

    def __getattr__(self, name: str) -> Any:  # the inner drive's attributes (once unpickled)
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    def _first_try(self) -> bool:
        tried = self.marker.exists()
        self.marker.touch()
        return not tried

    def read_signals(self) -> Any:
        if self.fault == "os_error" and self._first_try():
            raise OSError("the share went away")
        return self.inner.read_signals()

    def camera_jobs(self) -> Any:
        return self  # its own camera jobs, so that it can die reading them

    def iter_camera_jobs(self) -> Iterator[Any]:
        return self._dying(self.inner.iter_camera_jobs())

    def _dying(self, jobs: Iterator[Any]) -> Iterator[Any]:
        for i, job in enumerate(jobs):
            if i == 36 and self.fault == "worker_dies" and self._first_try():
                os._exit(1)  # most of the 40 frames read, some ticked: the worker dies mid-drive
            yield job


@pytest.mark.parametrize("fault", ["worker_dies", "os_error"])
def test_a_failed_task_is_retried_and_its_frames_count_once(
    local_ray: None, bags: Path, one_worker: dict[str, bytes], tmp_path: Path, fault: str
) -> None:
    marker, ticks = tmp_path / "tried", Ticks()
    result = build_dataset(
        FlakySource(bags, marker, fault), IngestConfig(), tmp_path / "ray", ray=RayCluster(), progress=ticks
    )
    assert marker.exists()  # the fault happened
    assert files_of(tmp_path / "ray") == one_worker
    assert (ticks.frames, ticks.episodes) == (result.frames, 2)


def test_a_drive_that_fails_for_good_is_one_error_naming_its_bag_and_nothing_is_committed(
    local_ray: None, bags: Path, tmp_path: Path
) -> None:
    import shutil

    copy = tmp_path / "bags"
    shutil.copytree(bags, copy)
    source = UdacitySource([copy])
    source.drives()  # planned while the bags are there; then one goes missing (a node without the share)
    (missing,) = (copy / "b").glob("*.bag")
    missing.unlink()
    with pytest.raises(SourceError) as err:
        build_dataset(source, IngestConfig(), tmp_path / "ds", ray=RayCluster())
    message = str(err.value)
    assert "\n" not in message and str(missing) in message and "drive " in message
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bags"]  # no dataset, no temporary folder


def test_a_stop_during_the_build_cancels_it_and_leaves_nothing(
    local_ray: None, bags: Path, tmp_path: Path
) -> None:
    def stop(kind: str, n: int) -> None:
        raise KeyboardInterrupt  # what Ctrl-C raises in the CLI, here at the first progress report

    with pytest.raises(KeyboardInterrupt):
        build_dataset(UdacitySource([bags]), IngestConfig(), tmp_path / "ds", ray=RayCluster(), progress=stop)
    assert list(tmp_path.iterdir()) == []
    assert ray.is_initialized()  # a connection the build did not make is left alone


def test_threads_beyond_the_largest_node_are_refused(local_ray: None, bags: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--threads 3: each Ray task takes that many CPUs, but the largest"):
        build_dataset(UdacitySource([bags]), IngestConfig(), tmp_path / "ds", threads=3, ray=RayCluster())
    assert list(tmp_path.iterdir()) == []


def test_the_address_is_the_flag_then_ray_address_then_none(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RAY_ADDRESS", "head:6379")
    assert RayCluster("ray://other:10001").resolved_address() == "ray://other:10001"
    assert RayCluster().resolved_address() == "head:6379"
    monkeypatch.delenv("RAY_ADDRESS")
    assert RayCluster().resolved_address() is None  # a local instance


runner = CliRunner()


def test_cli_ingest_highway_with_ray(local_ray: None, tmp_path: Path) -> None:
    from karnet_cli.app import app

    out = tmp_path / "hw"
    args = ["ingest", "highway", "--out", str(out), "--episodes", "1", "--steps", "5", "--ray"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    version = json.loads((out / "meta" / "manifest.json").read_text())["version_id"]
    assert f"version id: {version}" in result.stdout and "episodes:   1" in result.stdout


def test_cli_without_ray_installed_names_the_extra(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from karnet_cli.app import app

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    out = tmp_path / "hw"
    result = runner.invoke(
        app, ["ingest", "highway", "--out", str(out), "--episodes", "1", "--steps", "2", "--ray"]
    )
    assert result.exit_code == 1
    assert result.stderr.strip().splitlines()[-1] == (
        'error: --ray needs the Ray package, which is not installed: pip install -e ".[ray]"'
    )
    assert not out.exists() and "Traceback" not in result.output


def test_a_node_with_other_library_versions_is_refused(
    local_ray: None, bags: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from karnet_data.build import ray_runner

    driver = {**ray_runner.library_versions(), "pyarrow": "0.0-elsewhere"}  # the workers keep theirs
    monkeypatch.setattr(ray_runner, "library_versions", lambda: driver)
    with pytest.raises(SourceError, match=r"ran on Ray node .* with other versions of pyarrow than this"):
        build_dataset(UdacitySource([bags]), IngestConfig(), tmp_path / "ds", ray=RayCluster())
    assert list(tmp_path.iterdir()) == []


def test_cli_ingest_udacity_with_ray_into_s3_is_the_one_worker_dataset(
    local_ray: None, bags: Path, one_worker: dict[str, bytes], monkeypatch: pytest.MonkeyPatch
) -> None:
    """`--ray` and an `s3://` `--out` together: the tasks' shards reach the local build that is uploaded."""
    moto_server = pytest.importorskip("moto.server")
    pafs = pytest.importorskip("pyarrow.fs")
    from karnet_cli.app import app

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0)
    server.start()
    try:
        host, port = server.get_host_and_port()
        for name, value in {
            "AWS_ACCESS_KEY_ID": "testing",
            "AWS_SECRET_ACCESS_KEY": "testing",
            "AWS_DEFAULT_REGION": "us-east-1",
            "AWS_EC2_METADATA_DISABLED": "true",
            "AWS_ENDPOINT_URL": f"http://{host}:{port}",
        }.items():
            monkeypatch.setenv(name, value)
        fs = pafs.S3FileSystem(endpoint_override=f"http://{host}:{port}", allow_bucket_creation=True)
        fs.create_dir("karnet")
        result = runner.invoke(app, ["ingest", "udacity", str(bags), "--out", "s3://karnet/ray/ds", "--ray"])
        assert result.exit_code == 0, result.output
        manifest = json.loads(one_worker["meta/manifest.json"])
        assert f"version id: {manifest['version_id']}" in result.stdout
        with fs.open_input_stream("karnet/ray/ds/data/train/shard-00000.parquet") as stream:
            assert stream.read() == one_worker["data/train/shard-00000.parquet"]
    finally:
        server.stop()
