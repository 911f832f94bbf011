"""Datasets on object storage, against a real S3 API: moto's server on 127.0.0.1, read through pyarrow.

The manifest is the commit point: a prefix without one is not a dataset (an interrupted upload), and
`--overwrite` stages the new files beside the old dataset before replacing it.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

import karnet_data.build.publish as publish_module
from karnet_cli.app import app
from karnet_data.build.publish import Destination, PublishError, publish
from karnet_data.errors import DatasetError
from karnet_data.format.dataset import open_dataset
from karnet_data.format.integrity import IntegrityError
from karnet_data.format.schema import MANIFEST_PATH
from karnet_data.lineage.manifest import verify
from karnet_models.windows import FrameIndex

pafs = pytest.importorskip("pyarrow.fs")
moto_server = pytest.importorskip("moto.server")  # the `dev` extra

BUCKET = "karnet"
SHARD = "data/train/shard-00001.parquet"
runner = CliRunner()


@dataclass(frozen=True)
class S3:
    endpoint: str  # http://127.0.0.1:PORT
    fs: Any  # pyarrow.fs.S3FileSystem on it

    def put(self, key: str, data: bytes) -> None:
        with self.fs.open_output_stream(f"{BUCKET}/{key}") as out:
            out.write(data)

    def get(self, key: str) -> bytes:
        with self.fs.open_input_stream(f"{BUCKET}/{key}") as stream:
            data: bytes = stream.read()
            return data


@pytest.fixture(scope="module")
def s3() -> Iterator[S3]:
    """moto's S3 server in a thread, the bucket made through pyarrow, the AWS variables pointing at it."""
    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    with pytest.MonkeyPatch.context() as env:
        for name, value in {
            "AWS_ACCESS_KEY_ID": "testing",
            "AWS_SECRET_ACCESS_KEY": "testing",
            "AWS_DEFAULT_REGION": "us-east-1",
            "AWS_EC2_METADATA_DISABLED": "true",
            "AWS_ENDPOINT_URL": endpoint,  # what a user sets for an S3-compatible store
        }.items():
            env.setenv(name, value)
        fs = pafs.S3FileSystem(endpoint_override=endpoint, region="us-east-1", allow_bucket_creation=True)
        fs.create_dir(BUCKET)
        yield S3(endpoint, fs)
    server.stop()


def _invoke(*args: str) -> tuple[int, str, str]:
    result = runner.invoke(app, list(args))
    return result.exit_code, result.stdout, result.stderr


def _uploaded(tiny_highway: Path, name: str) -> str:
    url = f"s3://{BUCKET}/{name}"
    publish(tiny_highway, url, overwrite=False)
    return url


def test_ingest_to_s3_then_verify_info_and_train_from_it(s3: S3, tmp_path: Path) -> None:
    url = f"s3://{BUCKET}/cli/hw"
    code, out, err = _invoke("ingest", "highway", "--out", url, "--episodes", "3", "--steps", "24")
    assert code == 0, out + err
    assert f"dataset:    {url}" in out and "uploaded:   15 files" in out
    version = out.split("version id: ")[1].split()[0]
    code, out, err = _invoke("dataset", "verify", url)
    assert (code, out.strip()) == (0, f"ok: 14 files match version {version}"), err
    code, out, err = _invoke("dataset", "info", url, "--json")
    info = json.loads(out)
    assert code == 0 and (info["path"], info["version_id"]) == (url, version)
    assert (info["episodes"], info["frames"]) == (3, 72)
    tiny = ["--max-steps", "2", "--batch-size", "4", "--seed", "1", "--device", "cpu"]
    runs = {
        "classifier": ["train", "classifier", "--input", "ekf", "--data", url, "--out", str(tmp_path / "c")],
        # frames read a row group at a time from the remote shards
        "ae": ["train", "ae", "--data", url, "--out", str(tmp_path / "ae"), "--image-size", "64",
               "--widths", "8,8,8,8", "--latent", "spatial", "--loss", "mse"],
    }  # fmt: skip
    for name, args in runs.items():
        code, out, err = _invoke(*args, *tiny)
        assert code == 0, out + err
        config = json.loads((tmp_path / ("c" if name == "classifier" else "ae") / "config.json").read_text())
        assert (config["config"]["data"]["path"], config["config"]["data"]["version_id"]) == (url, version)


def test_a_published_dataset_is_the_local_one_byte_for_byte(s3: S3, tiny_highway: Path) -> None:
    url = _uploaded(tiny_highway, "same/hw")
    local, remote = open_dataset(tiny_highway), open_dataset(url)
    assert remote.version_id == local.version_id and remote.where == url
    assert verify(remote.store, remote.manifest) == []
    assert (FrameIndex(remote).label == FrameIndex(local).label).all()  # every shard hashed on the way
    code, out, err = _invoke("dataset", "diff", url, str(tiny_highway))
    assert code == 0 and "identical: same version id" in out, out + err


def test_a_dataset_whose_manifest_is_missing_is_refused_in_one_line(s3: S3, tiny_highway: Path) -> None:
    url = _uploaded(tiny_highway, "nomanifest/hw")
    s3.fs.delete_file(f"{BUCKET}/nomanifest/hw/{MANIFEST_PATH}")
    message = (
        f"{url}: not a karnet dataset (meta/manifest.json is missing: an upload that did not finish, "
        f"or none); build one with `karnet ingest highway --out {url}`"
    )
    with pytest.raises(DatasetError) as raised:
        open_dataset(url)
    assert str(raised.value) == message
    code, _, err = _invoke("dataset", "verify", url)
    assert (code, err) == (1, f"error: {message}\n")


def test_an_upload_stopped_before_its_manifest_removes_what_it_wrote(
    s3: S3, tiny_highway: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    url = f"s3://{BUCKET}/interrupted/hw"
    upload = publish_module._upload
    uploaded: list[str] = []

    def stopped_before_the_manifest(local: Path, store: Any, relpaths: list[str]) -> None:
        if relpaths == [MANIFEST_PATH]:
            uploaded.extend(store.list_files())
            raise KeyboardInterrupt  # Ctrl-C just before the commit point
        upload(local, store, relpaths)

    monkeypatch.setattr(publish_module, "_upload", stopped_before_the_manifest)
    with pytest.raises(KeyboardInterrupt):
        publish(tiny_highway, url, overwrite=False)
    assert len(uploaded) == 14 and MANIFEST_PATH not in uploaded  # everything else was there
    assert s3.fs.get_file_info(pafs.FileSelector(f"{BUCKET}/interrupted/hw", allow_not_found=True)) == []


def test_an_upload_killed_before_its_manifest_is_not_a_dataset_until_overwritten(
    s3: S3, tiny_highway: Path, tmp_path: Path
) -> None:
    url = f"s3://{BUCKET}/killed/hw"
    partial = Path(shutil.copytree(tiny_highway, tmp_path / "hw"))
    (partial / MANIFEST_PATH).unlink()  # what a SIGKILL before the commit point leaves
    pafs.copy_files(str(partial), f"{BUCKET}/killed/hw", destination_filesystem=s3.fs)
    with pytest.raises(DatasetError, match=r"meta/manifest\.json is missing: an upload that did not finish"):
        open_dataset(url)
    code, _, err = _invoke("dataset", "info", url)
    assert code == 1 and "not a karnet dataset" in err and len(err.splitlines()) == 1
    with pytest.raises(
        PublishError, match=r"already holds an unfinished upload \(no manifest\); pass --overwrite"
    ):
        Destination(url, overwrite=False)
    assert publish(tiny_highway, url, overwrite=True).staged
    assert verify(open_dataset(url).store, open_dataset(url).manifest) == []


def test_the_local_build_of_a_killed_upload_is_removed_by_the_next_one(
    s3: S3, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    killed = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    killed.kill()
    killed.wait()  # its pid is free now: what a SIGKILLed ingest leaves
    abandoned = tmp_path / f"karnet-upload-{killed.pid}-x1"
    ours = tmp_path / f"karnet-upload-{os.getpid()}-x2"
    for folder in (abandoned, ours, tmp_path / "karnet-upload-notapid"):
        (folder / "dataset").mkdir(parents=True)
    destination = Destination(f"s3://{BUCKET}/after-kill/hw", overwrite=False)
    assert not abandoned.exists()
    assert ours.is_dir() and (tmp_path / "karnet-upload-notapid").is_dir()  # alive, or not ours to judge
    assert destination.path.parent.name.startswith(f"karnet-upload-{os.getpid()}-")


def test_overwrite_keeps_the_old_dataset_readable_until_the_new_one_is_staged(
    s3: S3, tiny_highway: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    url = _uploaded(tiny_highway, "replace/hw")
    with pytest.raises(PublishError, match=rf"^{url}: already holds a dataset; pass --overwrite"):
        publish(tiny_highway, url, overwrite=False)
    damaged = bytearray(s3.get(f"replace/hw/{SHARD}"))
    damaged[len(damaged) // 2] ^= 0xFF
    s3.put(f"replace/hw/{SHARD}", bytes(damaged))  # so the replacement can be told from the old one
    seen: list[tuple[str, str]] = []
    upload = publish_module._upload

    def watching(local: Path, store: Any, relpaths: list[str]) -> None:
        if relpaths != [MANIFEST_PATH]:  # the new files go to the staging prefix, the old one still opens
            seen.append((store.base.rsplit("-", 2)[0], open_dataset(url).version_id))
        upload(local, store, relpaths)

    monkeypatch.setattr(publish_module, "_upload", watching)
    result = publish(tiny_highway, url, overwrite=True)
    version = open_dataset(tiny_highway).version_id
    assert result.staged and result.version_id == version
    assert seen == [(f"{BUCKET}/replace/.hw.staging", version)]
    listing = s3.fs.get_file_info(pafs.FileSelector(f"{BUCKET}/replace", recursive=False))
    assert [i.base_name for i in listing] == ["hw"]  # the staging prefix is gone
    assert verify(open_dataset(url).store, open_dataset(url).manifest) == []


def test_a_replacement_that_fails_after_the_old_one_is_removed_keeps_the_staged_copy(
    s3: S3, tiny_highway: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    url = _uploaded(tiny_highway, "lost/hw")

    def failing(source: Any, target: Any, relpaths: list[str]) -> None:
        raise OSError("copy refused")

    monkeypatch.setattr(publish_module, "_copy", failing)
    with pytest.raises(PublishError, match=r"no longer a dataset .* the new build is whole under .*staging"):
        publish(tiny_highway, url, overwrite=True)
    listing = s3.fs.get_file_info(pafs.FileSelector(f"{BUCKET}/lost", recursive=False))
    (staged,) = [i.path for i in listing if ".hw.staging-" in i.base_name]
    files = {
        i.path[len(staged) + 1 :] for i in s3.fs.get_file_info(pafs.FileSelector(staged, recursive=True))
    }
    assert {f for f in files if f.endswith(".parquet")} >= {SHARD}  # the new shards survive there
    monkeypatch.undo()
    assert publish(tiny_highway, url, overwrite=True).version_id == open_dataset(tiny_highway).version_id


def test_a_flipped_byte_in_a_remote_shard_is_named_by_verify_and_the_reader(
    s3: S3, tiny_highway: Path
) -> None:
    url = _uploaded(tiny_highway, "flip/hw")
    data = bytearray(s3.get(f"flip/hw/{SHARD}"))
    data[len(data) // 2] ^= 0xFF
    s3.put(f"flip/hw/{SHARD}", bytes(data))
    ds = open_dataset(url)  # sizes match: the cheap check at open passes
    with pytest.raises(
        IntegrityError, match=rf"^{url}/{SHARD}: sha256 .* modified; run `karnet dataset verify {url}`"
    ):
        ds.read_shard(SHARD)
    code, _, err = _invoke("dataset", "verify", url)
    assert code == 1
    assert err.splitlines()[0] == f"{url}/{SHARD}: sha256 differs from the manifest (the file was modified)"


@pytest.mark.parametrize(
    ("name", "error"),
    [
        (
            "foreign/hw",
            r"holds objects that are not a karnet dataset's \(notes.txt\); --overwrite replaces only datasets",
        ),
        ("", r"^s3://karnet: a whole bucket; give a prefix inside it \(s3://karnet/NAME\)"),
    ],
)
def test_a_destination_that_is_not_a_dataset_is_refused(s3: S3, name: str, error: str) -> None:
    s3.put("foreign/hw/notes.txt", b"mine")
    with pytest.raises(PublishError, match=error):
        Destination(f"s3://{BUCKET}/{name}".rstrip("/"), overwrite=True)


def test_a_missing_bucket_is_refused_before_the_build(s3: S3) -> None:
    code, _, err = _invoke("ingest", "highway", "--out", "s3://no-such-bucket/hw", "--episodes", "1")
    assert code == 1
    assert err.startswith("error: s3://no-such-bucket/hw: bucket 'no-such-bucket' not found; create it first")


def test_the_endpoint_can_be_given_in_the_url(
    s3: S3, tiny_highway: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _uploaded(tiny_highway, "query/hw")
    monkeypatch.delenv("AWS_ENDPOINT_URL")
    host = s3.endpoint.removeprefix("http://")
    url = f"s3://{BUCKET}/query/hw?endpoint_override={host}&scheme=http"
    ds = open_dataset(url)
    assert ds.where == url and ds.show("meta/info.json") == (
        f"s3://{BUCKET}/query/hw/meta/info.json?endpoint_override={host}&scheme=http"
    )


@pytest.mark.parametrize(
    "args",
    [
        ["dataset", "card", "{url}"],
        ["dataset", "show", "{url}"],
        ["dataset", "rebuild", "{url}", "--check"],
        ["export", "mcap", "{url}", "--all"],
    ],
)
def test_commands_that_write_into_a_dataset_refuse_a_remote_one(s3: S3, args: list[str]) -> None:
    url = f"s3://{BUCKET}/any/hw"
    code, _, err = _invoke(*[a.format(url=url) for a in args])
    assert code == 1 and len(err.splitlines()) == 1
    assert "needs a local dataset folder" in err and "copy the dataset to a local folder first" in err


def test_an_endpoint_lost_right_after_the_old_manifest_is_deleted_says_what_state_the_prefix_is_in(
    s3: S3, tiny_highway: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A store of its own, stopped mid-replacement; moto keeps its objects in this process, so the same
    store comes back on the same port and the same command finishes the job."""
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0)
    server.start()
    host, port = server.get_host_and_port()
    url = f"s3://{BUCKET}/endpoint-lost/hw?endpoint_override={host}:{port}&scheme=http"
    publish(tiny_highway, url, overwrite=False)
    delete_manifest = publish_module._delete_manifest

    def and_the_endpoint_goes(store: Any) -> None:
        delete_manifest(store)
        server.stop()

    monkeypatch.setattr(publish_module, "_delete_manifest", and_the_endpoint_goes)
    where = url.split("?")[0]
    with pytest.raises(PublishError) as raised:
        publish(tiny_highway, url, overwrite=True)
    message = str(raised.value)
    assert "\n" not in message and "nothing was committed" not in message
    assert message.startswith(f"{where}?endpoint_override={host}:{port}&scheme=http: no longer a dataset")
    assert "the new build is whole under s3://karnet/endpoint-lost/.hw.staging-" in message
    assert message.endswith("(kept): rerun the same command (with --overwrite) to finish")
    monkeypatch.undo()
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=port)
    server.start()  # the endpoint is back
    try:
        with pytest.raises(DatasetError, match=r"meta/manifest\.json is missing"):
            open_dataset(url)  # as the message said: not a dataset
        assert publish(tiny_highway, url, overwrite=True).version_id == open_dataset(tiny_highway).version_id
        assert verify(open_dataset(url).store, open_dataset(url).manifest) == []
    finally:
        server.stop()


def test_objects_that_appear_at_the_prefix_during_the_build_are_never_replaced(
    s3: S3, tiny_highway: Path
) -> None:
    url = _uploaded(tiny_highway, "raced/hw")
    destination = Destination(url, overwrite=True)  # the dataset there recorded before the build
    s3.put("raced/hw/meta/manifest.json", b"another upload's manifest")  # another writer, meanwhile
    shutil.copytree(tiny_highway, destination.path)
    with pytest.raises(
        PublishError, match=r"raced/hw: changed during the build \(another upload\?\); .*nothing was"
    ):
        destination.publish()
    assert s3.get("raced/hw/meta/manifest.json") == b"another upload's manifest"
    fresh = Destination(f"s3://{BUCKET}/raced/new", overwrite=False)  # an empty prefix, then not empty
    s3.put("raced/new/data/train/shard-00000.parquet", b"theirs")
    shutil.copytree(tiny_highway, fresh.path)
    with pytest.raises(PublishError, match=r"raced/new: already holds an unfinished upload"):
        fresh.publish()
    assert s3.get("raced/new/data/train/shard-00000.parquet") == b"theirs"
