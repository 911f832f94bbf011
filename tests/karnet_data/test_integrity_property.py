"""Any flipped bit in any file of a dataset is caught and named: at open (the meta files), or by
`verify` and the first full read of the shard (property test over file, position and bit)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from karnet_data.errors import KarnetError
from karnet_data.format.dataset import open_dataset
from karnet_data.format.integrity import read_shard
from karnet_data.format.schema import MANIFEST_PATH
from karnet_data.lineage.manifest import verify


@pytest.fixture(scope="module")
def damaged(tiny_highway: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One copy for the whole property: each example flips a bit and flips it back."""
    return Path(shutil.copytree(tiny_highway, tmp_path_factory.mktemp("flip") / "ds"))


def listed(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


def caught(root: Path, relpath: str) -> str:
    """What names the damage: the error of opening the dataset, else `verify`'s line about the file,
    and for a shard also the error of reading it."""
    try:
        ds = open_dataset(root)
    except KarnetError as err:
        return str(err)
    lines = [line for line in verify(root, ds.manifest) if line.startswith(relpath)]
    if relpath.endswith(".parquet"):
        with pytest.raises(KarnetError, match=relpath.rsplit("/", 1)[-1]):
            read_shard(root, ds.manifest, relpath, set())
    return " ".join(lines)


@settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_a_flipped_bit_anywhere_is_named(damaged: Path, data: st.DataObject) -> None:
    files = [f for f in listed(damaged) if f != MANIFEST_PATH]
    relpath = data.draw(st.sampled_from(files), label="file")
    path = damaged / relpath
    original = path.read_bytes()
    position = data.draw(st.integers(0, len(original) - 1), label="byte")
    bit = data.draw(st.integers(0, 7), label="bit")
    flipped = bytearray(original)
    flipped[position] ^= 1 << bit
    path.write_bytes(bytes(flipped))
    try:
        message = caught(damaged, relpath)
    finally:
        path.write_bytes(original)
    assert relpath in message or Path(relpath).name in message, message
