"""A commit that cannot replace what it did not create (build/destination.py): `--out` is claimed before
the build reads anything, a second build to it is refused while the first runs, and the final rename
replaces only what the claim found there; anything that appeared meanwhile is left as it is."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pytest

from karnet_data.build.destination import claim, found_at, is_dataset, rename_noreplace
from karnet_data.build.pipeline import build_dataset
from karnet_data.errors import DatasetError
from karnet_data.format.dataset import open_dataset
from karnet_data.lineage.manifest import verify
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource
from karnet_data.stages.frame_pool import IngestDrive
from karnet_data.stages.recipe import IngestConfig

ONE_EPISODE = HighwayConfig(episodes=1, steps=24)


class Meddling:
    """A highway source that, while the build reads it, does something to `--out` (`meddle`)."""

    name = "highway"

    def __init__(self, meddle: Callable[[], object]) -> None:
        self.inner, self.meddle = HighwaySource(ONE_EPISODE), meddle

    def drives(self) -> Sequence[IngestDrive]:
        self.meddle()
        return self.inner.drives()

    def describe(self) -> dict[str, Any]:
        return self.inner.describe()


def build(out: Path, meddle: Callable[[], object] = lambda: None, *, overwrite: bool = False) -> None:
    build_dataset(Meddling(meddle), IngestConfig(), out, overwrite=overwrite)


def only(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("what", ["a folder with a user's file", "an empty folder", "a file"])
def test_something_made_at_out_during_the_build_is_never_replaced(tmp_path: Path, what: str) -> None:
    out = tmp_path / "hw"

    def meddle() -> None:
        if what == "a file":
            out.write_text("mine")
        else:
            out.mkdir()
            if what != "an empty folder":
                (out / "notes.txt").write_text("mine")

    with pytest.raises(DatasetError, match=r"hw: changed during the build \(it held nothing when the build"):
        build(out, meddle)
    if what == "a file":
        assert out.read_text() == "mine"
    else:
        assert out.is_dir() and only(out) == ([] if what == "an empty folder" else ["notes.txt"])
    assert only(tmp_path) == ["hw"]  # no temporary folder, no lock left beside it


def test_a_file_put_into_an_empty_out_during_the_build_is_kept(tmp_path: Path) -> None:
    out = tmp_path / "hw"
    out.mkdir()  # an empty folder is a valid --out
    with pytest.raises(DatasetError, match=r"it held an empty folder when the build started, other files"):
        build(out, lambda: (out / "notes.txt").write_text("mine"))
    assert (out / "notes.txt").read_text() == "mine"


def test_an_empty_folder_and_a_dataset_are_replaced_when_nothing_changed(tmp_path: Path) -> None:
    out = tmp_path / "hw"
    out.mkdir()
    build(out)
    first = open_dataset(out).version_id
    build(out, overwrite=True)
    assert open_dataset(out).version_id == first and verify(out, open_dataset(out).manifest) == []
    assert only(tmp_path) == ["hw"]


def test_a_dataset_replaced_by_another_during_an_overwrite_is_kept(
    tmp_path: Path, tiny_highway: Path
) -> None:
    out = tmp_path / "hw"
    build(out)

    def swap() -> None:  # someone else's dataset takes the place of the one found at the start
        shutil.rmtree(out)
        shutil.copytree(tiny_highway, out)

    with pytest.raises(
        DatasetError, match=r"it held a dataset when the build started, a dataset now, not the same"
    ):
        build(out, swap, overwrite=True)
    assert open_dataset(out).version_id == open_dataset(tiny_highway).version_id


def test_a_second_build_to_the_same_out_is_refused_while_the_first_holds_it(tmp_path: Path) -> None:
    out = tmp_path / "hw"
    held = claim(out, overwrite=False)
    try:
        with pytest.raises(
            DatasetError, match=rf"hw: another karnet process \(pid {os.getpid()}, lock .*is writing"
        ):
            build(out)
        assert not out.exists()
    finally:
        held.release()
    assert only(tmp_path) == []  # the lock file goes with its claim
    build(out)
    assert is_dataset(out)


def test_a_lock_left_by_a_killed_build_does_not_block_the_next(tmp_path: Path) -> None:
    (tmp_path / ".hw.lock").write_text(
        "999999999 deadbeef\n"
    )  # a SIGKILLed build's: the kernel dropped its lock
    build(tmp_path / "hw")
    assert only(tmp_path) == ["hw"]


def test_the_final_rename_never_replaces_anything(tmp_path: Path) -> None:
    source = tmp_path / "new"
    source.mkdir()
    for target in (tmp_path / "empty", tmp_path / "file"):
        target.mkdir() if target.name == "empty" else target.write_text("x")
        with pytest.raises(FileExistsError):
            rename_noreplace(source, target)
        assert source.is_dir() and os.path.lexists(target)
    rename_noreplace(source, tmp_path / "fresh")
    assert (tmp_path / "fresh").is_dir() and found_at(tmp_path / "fresh").kind == "an empty folder"


def test_two_ingests_to_one_out_at_once_one_fails_in_one_line_the_other_commits(tmp_path: Path) -> None:
    out = tmp_path / "hw"
    command = [sys.executable, "-m", "karnet_cli", "ingest", "highway", "--out", str(out), "--episodes", "1",
               "--steps", "24", "--seed", "{seed}"]  # fmt: skip
    runs = [
        subprocess.Popen([a.format(seed=seed) for a in command], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
        for seed in (1, 2)
    ]  # fmt: skip
    results = [(run.wait(timeout=300), run.communicate()) for run in runs]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 1], results
    (failed_err,) = [err for code, (_, err) in results if code == 1]
    last = failed_err.strip().splitlines()[-1]
    assert last.startswith(f"error: {out}") and (
        "another karnet process" in last or "already exists" in last
    ), failed_err
    (won_out,) = [out_ for code, (out_, _) in results if code == 0]
    version = won_out.split("version id: ")[1].split()[0]
    ds = open_dataset(out)  # the winner's dataset, whole
    assert ds.version_id == version and verify(out, ds.manifest) == []
    assert only(tmp_path) == ["hw"]
