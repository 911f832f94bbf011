"""Where a dataset lives: a local folder, or a URL that pyarrow's file systems read (`s3://bucket/prefix`).

`open_store` turns a location string into a `Store`: a local path keeps pathlib (today's behaviour and
messages, symlink checks included); a URL is resolved with `pyarrow.fs.FileSystem.from_uri`, so its
query can carry pyarrow's options (`?endpoint_override=host:port&scheme=http`). An S3-compatible
endpoint can also come from AWS_ENDPOINT_URL_S3 or AWS_ENDPOINT_URL (added to the query here: older
pyarrow releases ignore them), the credentials and region from the usual AWS variables and files.
Messages show a URL without any credentials written into it.

A store reads files by their POSIX path inside the dataset (`meta/info.json`); object keys have no
symlinks, so a remote path is refused only when it is absolute or climbs with `..`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

import pyarrow as pa
import pyarrow.fs as pafs

from karnet_data.errors import DatasetError
from karnet_data.records import sha256_file, sha256_stream

URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
ENDPOINT_VARIABLES = ("AWS_ENDPOINT_URL_S3", "AWS_ENDPOINT_URL")  # the AWS SDKs' names, specific first
CHUNK_BYTES = 1 << 20
CHECK_ACCESS = (
    "check the URL, the endpoint (AWS_ENDPOINT_URL or ?endpoint_override=) and the credentials "
    "(AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY)"
)


class StoreError(DatasetError):
    """A location cannot be resolved or its object store cannot be reached."""


def is_url(location: str | Path) -> bool:
    """True for `scheme://...` text (a Path is always local)."""
    return isinstance(location, str) and URL.match(location) is not None


@dataclass(frozen=True)
class Store:
    """A dataset's files: `local` set for a folder, `fs` and `base` (`bucket/prefix`) for a URL."""

    where: str  # what messages show: the path as given, or the URL without credentials
    local: Path | None = None
    fs: pafs.FileSystem | None = None
    base: str = ""

    @property
    def remote(self) -> bool:
        return self.local is None

    @property
    def location(self) -> str:
        """What a run records: the absolute folder, or the URL."""
        return str(self.local.resolve()) if self.local is not None else self.where

    def show(self, relpath: str) -> str:
        """A file of the dataset as messages name it (`DIR/meta/info.json`, `s3://b/ds/meta/info.json`)."""
        if self.local is not None:
            return str(self.local / relpath)
        return _join_url(self.where, relpath)

    def key(self, relpath: str) -> str:
        """The path inside `fs` of a file of a remote dataset; `..` or an absolute path is refused."""
        parts = relpath.split("/")
        if relpath.startswith("/") or ".." in parts or "" in parts:
            raise StoreError(f"{self.show(relpath)}: not a path inside the dataset; rebuild the dataset")
        return f"{self.base}/{relpath}" if self.base else relpath

    def child(self, relpath: str) -> Store:
        """The store of a folder inside this one (a remote sibling's staging prefix, say)."""
        if self.local is not None:
            return Store(str(self.local / relpath), local=self.local / relpath)
        return Store(_join_url(self.where, relpath), fs=self.fs, base=self.key(relpath))

    @property
    def filesystem(self) -> pafs.FileSystem:
        """The pyarrow file system of a remote dataset (`key` paths inside it); a folder has none."""
        if self.fs is None:
            raise StoreError(f"{self.where}: not a remote location")
        return self.fs

    def info(self, relpath: str) -> pafs.FileInfo:
        try:
            return self.filesystem.get_file_info(self.key(relpath))
        except (OSError, pa.ArrowException) as err:
            raise self.unreachable(relpath, err) from None

    def is_file(self, relpath: str) -> bool:
        if self.local is not None:
            return (self.local / relpath).is_file()
        return bool(self.info(relpath).type == pafs.FileType.File)

    def size(self, relpath: str) -> int | None:
        """The file's size in bytes; None when there is none."""
        if self.local is not None:
            path = self.local / relpath
            return path.stat().st_size if path.is_file() else None
        info = self.info(relpath)
        return int(info.size) if info.type == pafs.FileType.File else None

    def read_bytes(self, relpath: str) -> bytes:
        if self.local is not None:
            return (self.local / relpath).read_bytes()
        try:
            with self.filesystem.open_input_stream(self.key(relpath)) as stream:
                data: bytes = stream.read()
                return data
        except FileNotFoundError:
            raise DatasetError(f"{self.show(relpath)}: missing") from None
        except (OSError, pa.ArrowException) as err:
            raise self.unreachable(relpath, err) from None

    def sha256(self, relpath: str) -> str:
        """Hex sha256 of a file, streamed in chunks."""
        if self.local is not None:
            return sha256_file(self.local / relpath)
        try:
            with self.filesystem.open_input_stream(self.key(relpath)) as stream:
                return sha256_stream(stream, CHUNK_BYTES)
        except (OSError, pa.ArrowException) as err:
            raise self.unreachable(relpath, err) from None

    def open_input(self, relpath: str) -> str | pa.NativeFile:
        """What `pyarrow.parquet.ParquetFile` reads with random access: a local path, or a remote file."""
        if self.local is not None:
            return str(self.local / relpath)
        try:
            return self.filesystem.open_input_file(self.key(relpath))
        except (OSError, pa.ArrowException) as err:
            raise self.unreachable(relpath, err) from None

    def sizes(self) -> dict[str, int]:
        """Every file below the store and its size, by POSIX relative path (one listing for a URL)."""
        if self.local is not None:
            root = self.local
            if not root.is_dir():
                return {}
            return {p.relative_to(root).as_posix(): p.stat().st_size for p in root.rglob("*") if p.is_file()}
        return {rel: int(info.size) for rel, info in self._listing()}

    def _listing(self) -> Iterator[tuple[str, pafs.FileInfo]]:
        selector = pafs.FileSelector(self.base, recursive=True, allow_not_found=True)
        try:
            infos = self.filesystem.get_file_info(selector)
        except (OSError, pa.ArrowException) as err:
            raise self.unreachable("", err) from None
        prefix = f"{self.base}/" if self.base else ""
        for info in infos:
            if info.type == pafs.FileType.File and info.path.startswith(prefix):
                yield info.path[len(prefix) :], info

    def list_files(self) -> list[str]:
        """Every file below the store, as sorted POSIX relative paths."""
        return sorted(self.sizes())

    def unreachable(self, relpath: str, err: BaseException) -> StoreError:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        where = self.show(relpath) if relpath else self.where
        return StoreError(f"{where}: cannot be read ({first}); {CHECK_ACCESS}")


def open_store(location: str | Path | Store) -> Store:
    """The store of a dataset location: a Store as it is, a local path (str or Path), or a URL."""
    if isinstance(location, Store):
        return location
    if not is_url(location):
        return Store(str(Path(location)), local=Path(location))
    text = str(location)
    parts = urlsplit(text)
    if parts.scheme.lower() == "file":
        return Store(parts.path, local=Path(parts.path))
    shown = _without_credentials(text)
    try:
        fs, base = pafs.FileSystem.from_uri(_with_endpoint(text))
    except (OSError, pa.ArrowException) as err:
        raise StoreError(
            f"{shown}: not a location karnet can read ({str(err).strip().splitlines()[0]}); give a local "
            "path or a URL such as s3://bucket/prefix"
        ) from None
    return Store(_join_url(shown, ""), fs=fs, base=base.rstrip("/"))


def _with_endpoint(url: str) -> str:
    """`url` with the endpoint of AWS_ENDPOINT_URL_S3 / AWS_ENDPOINT_URL unless its query names one."""
    parts = urlsplit(url)
    if parts.scheme.lower() != "s3":
        return url
    query = parse_qsl(parts.query, keep_blank_values=True)
    endpoint = next((os.environ[v] for v in ENDPOINT_VARIABLES if os.environ.get(v)), None)
    if endpoint is None or any(key == "endpoint_override" for key, _ in query):
        return url
    return urlunsplit(parts._replace(query=urlencode([*query, ("endpoint_override", endpoint)])))


def _without_credentials(url: str) -> str:
    """`s3://KEY:SECRET@bucket/x` shown as `s3://bucket/x`."""
    parts = urlsplit(url)
    if "@" not in parts.netloc:
        return url
    return urlunsplit(parts._replace(netloc=parts.netloc.rsplit("@", 1)[1]))


def _join_url(url: str, relpath: str) -> str:
    """`relpath` below the URL's path, its query (pyarrow's options) kept at the end."""
    parts = urlsplit(url)
    path = parts.path.rstrip("/") + (f"/{relpath}" if relpath else "")
    return urlunsplit(parts._replace(path=path))
