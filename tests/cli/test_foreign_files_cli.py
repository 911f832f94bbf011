"""Nothing is overwritten that karnet did not write: `export mcap --overwrite` replaces only karnet's MCAP
exports, `dataset show --overwrite` only karnet's contact sheets, and `train --out` only reuses a run
folder, checked before anything is written (no feature cache in a dataset, no user's metrics.csv lost)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.writer import Writer
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data.export.overwrite import karnet_sheet
from karnet_data.format.dataset import open_dataset
from tests.karnet_data import bag_factory as bf

runner = CliRunner()
TRAIN_EKF = [
    "train",
    "classifier",
    "--input",
    "ekf",
    "--max-steps",
    "1",
    "--batch-size",
    "4",
    "--device",
    "cpu",
]


def invoke(*args: object) -> tuple[int, list[str]]:
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result.exit_code, result.stderr.strip().splitlines()


def first_episode(dataset: Path) -> str:
    return str(open_dataset(dataset).episodes().column("episode_id")[0])


def foreign_mcap(path: Path) -> Path:
    """A valid MCAP file someone else wrote (a ROS2 recording, say): no karnet metadata record."""
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2", library="someone")
        writer.add_metadata("recording", {"robot": "theirs"})
        writer.finish()  # type: ignore[no-untyped-call]
    return path


def foreign_files(tmp_path: Path) -> dict[str, Path]:
    bag = bf.write_drive(tmp_path / "bags", bf.BagSpec(duration_s=0.5, extras=False)).paths[0]
    png = tmp_path / "photo.png"
    cv2.imwrite(str(png), np.zeros((8, 8), np.uint8))
    text = tmp_path / "notes.mcap"
    text.write_text("not an mcap at all")
    return {"bag": bag, "mcap": foreign_mcap(tmp_path / "theirs.mcap"), "png": png, "text": text}


@pytest.mark.parametrize("kind", ["bag", "mcap", "png", "text"])
def test_export_mcap_overwrite_never_replaces_a_file_karnet_did_not_write(
    tiny_highway: Path, tmp_path: Path, kind: str
) -> None:
    target = foreign_files(tmp_path)[kind]
    before = target.read_bytes()
    code, err = invoke("export", "mcap", tiny_highway, "--episode", first_episode(tiny_highway), "--out", target,
                       "--overwrite")  # fmt: skip
    assert code == 1 and len(err) == 1, err
    assert err[0] == (
        f"error: {target}: exists and is not an MCAP file karnet wrote; --overwrite replaces only karnet's own "
        "exports: choose another --out (or move the file away)"
    )
    assert target.read_bytes() == before
    assert not [p for p in target.parent.iterdir() if ".tmp-" in p.name]


def test_export_mcap_all_overwrite_refuses_a_foreign_file_before_writing_any(
    tiny_highway: Path, tmp_path: Path
) -> None:
    views = tmp_path / "views"
    assert invoke("export", "mcap", tiny_highway, "--all", "--out", views)[0] == 0
    episodes = sorted(p.name for p in views.iterdir())
    foreign_mcap(views / episodes[-1])  # one of them replaced by someone else's recording
    written = {p.name: p.read_bytes() for p in views.iterdir()}
    code, err = invoke("export", "mcap", tiny_highway, "--all", "--out", views, "--overwrite")
    assert code == 1 and [line for line in err if line.startswith("error:")] == err[-1:]  # and the bar
    assert "is not an MCAP file karnet wrote" in err[-1]
    assert {p.name: p.read_bytes() for p in views.iterdir()} == written  # not even karnet's own rewritten


def test_dataset_show_overwrite_replaces_only_a_sheet_karnet_drew(tiny_highway: Path, tmp_path: Path) -> None:
    files = foreign_files(tmp_path)
    for kind in ("png", "text", "bag"):
        before = files[kind].read_bytes()
        code, err = invoke(
            "dataset", "show", tiny_highway, "--out", files[kind], "--overwrite", "--frames", "2"
        )
        assert code == 1 and len(err) == 1 and "is not a contact sheet karnet wrote" in err[0], err
        assert files[kind].read_bytes() == before
    sheet = tmp_path / "sheet.png"
    assert invoke("dataset", "show", tiny_highway, "--out", sheet, "--frames", "2")[0] == 0
    assert karnet_sheet(sheet)
    assert invoke("dataset", "show", tiny_highway, "--out", sheet, "--overwrite", "--frames", "2")[0] == 0


def test_train_refuses_an_out_inside_the_dataset_before_writing_anything(
    tiny_highway: Path, tmp_path: Path
) -> None:
    copy = tmp_path / "hw"
    shutil.copytree(tiny_highway, copy)
    for out in (copy / "run", copy / "meta"):
        code, err = invoke(*TRAIN_EKF, "--data", copy, "--out", out)
        assert code == 1 and len(err) == 1 and "is inside the dataset" in err[0], err
    assert not (copy / "run").exists() and not list(copy.rglob("features-*"))
    assert invoke("dataset", "verify", copy)[0] == 0  # the dataset's files are as they were


def test_train_refuses_a_folder_that_is_not_a_run_and_the_working_folder(
    tiny_highway: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    mine = tmp_path / "results"
    mine.mkdir()
    (mine / "metrics.csv").write_text("my,own\n1,2\n")
    (mine / "loss.png").write_bytes(b"my plot")
    code, err = invoke(*TRAIN_EKF, "--data", tiny_highway, "--out", mine)
    assert (code, err) == (1, [
        f"error: --out {mine}: a non-empty folder that is not a run (no config.json); a run is written into a "
        "new or empty folder, or continued in its own: choose another --out"
    ])  # fmt: skip
    assert sorted(p.name for p in mine.iterdir()) == ["loss.png", "metrics.csv"]
    assert (mine / "metrics.csv").read_text() == "my,own\n1,2\n"
    (tmp_path / "file").write_text("x")
    code, err = invoke(*TRAIN_EKF, "--data", tiny_highway, "--out", tmp_path / "file")
    assert code == 1 and err == [
        f"error: --out {tmp_path / 'file'}: exists and is not a folder; choose another --out"
    ]
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    for out in (".", str(work.parent)):
        code, err = invoke(*TRAIN_EKF, "--data", tiny_highway, "--out", out)
        assert code == 1 and len(err) == 1 and "is the working folder (or holds it)" in err[0], err
    assert os.listdir(work) == []


def test_train_reuses_only_its_own_run_folder(tiny_highway: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    assert invoke(*TRAIN_EKF, "--data", tiny_highway, "--out", run)[0] == 0
    code, err = invoke(*TRAIN_EKF, "--data", tiny_highway, "--out", run)
    assert code == 1 and err == [
        f"error: {run} already holds a run; pass --resume to continue it, or choose a new --out"
    ]
