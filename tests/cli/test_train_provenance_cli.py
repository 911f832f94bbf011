"""What a run records of what made it (provenance), and the warnings of a split too small to select on."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data import __version__
from karnet_data.format.dataset import open_dataset
from karnet_models.training.config import Stage
from karnet_models.training.run_folder import read_run_config
from tests.karnet_models.tiny_dataset import EpisodeSpec, write_tiny_dataset

runner = CliRunner()
COMMON = ["--input", "ekf", "--batch-size", "4", "--window", "2", "--device", "cpu"]
# the validation episode drives one class throughout: 1 of 9 classes, 9 windows
ONE_CLASS = (
    EpisodeSpec("ep-a", (("train", 24),)),
    EpisodeSpec("ep-b", (("validation", 10),), action_class=4),
)
ONE_CLASS_WARNING = "validation holds 1 of 9 classes: best val balanced accuracy says little"


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> None:
    torch.set_num_threads(1)  # see tests/karnet_models/conftest.py


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("prov") / "dataset", ONE_CLASS, image_size=32)


def _train(data: Path, out: Path, *extra: str) -> tuple[int, str, str]:
    args = ["train", "classifier", "--data", str(data), "--out", str(out), *COMMON, *extra]
    result = runner.invoke(app, args)
    return result.exit_code, result.stdout, result.stderr


def _record(run: Path) -> dict[str, object]:
    record: dict[str, object] = json.loads((run / "config.json").read_text())
    return record


def test_a_run_records_its_provenance_beside_its_config(data: Path, tmp_path: Path) -> None:
    code, out, err = _train(data, tmp_path / "c", "--max-steps", "1")
    assert code == 0, out + err
    provenance = _record(tmp_path / "c")["provenance"]
    assert isinstance(provenance, dict)
    assert provenance["karnet_version"] == __version__
    assert provenance["torch_version"] == torch.__version__
    assert provenance["python_version"].count(".") == 2
    assert provenance["device"] == "cpu"
    assert isinstance(provenance["argv"], list) and provenance["argv"]
    assert provenance["dataset_version_id"] == open_dataset(data).version_id
    commit = provenance["git_commit"]  # these tests run from a checkout, where git is installed
    assert commit is None or (len(commit) == 40 and int(commit, 16) >= 0)


def test_a_resume_keeps_the_provenance_and_adds_its_own(data: Path, tmp_path: Path) -> None:
    run = tmp_path / "c"
    code, out, err = _train(data, run, "--max-steps", "1")
    assert code == 0, out + err
    before = _record(run)
    code, out, err = _train(data, run, "--max-steps", "1", "--resume")
    assert code == 0, out + err
    assert "already finished" in out
    after = _record(run)
    assert after["provenance"] == before["provenance"] and after["config"] == before["config"]
    resumes = after["resumes"]
    assert isinstance(resumes, list) and len(resumes) == 1 and resumes[0]["device"] == "cpu"


def test_a_run_folder_written_before_provenance_still_reads_and_resumes(data: Path, tmp_path: Path) -> None:
    run = tmp_path / "c"
    code, out, err = _train(data, run, "--max-steps", "1")
    assert code == 0, out + err
    record = _record(run)
    del record["provenance"]
    (run / "config.json").write_text(json.dumps(record))
    assert read_run_config(run, expect=Stage.CLASSIFIER).stage is Stage.CLASSIFIER
    code, out, err = _train(data, run, "--max-steps", "1", "--resume")
    assert code == 0, out + err
    assert "provenance" not in _record(run) and len(_record(run)["resumes"]) == 1  # type: ignore[arg-type]


def test_a_validation_split_of_one_class_warns_at_the_start_and_in_the_summary(
    data: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="karnet_models.training.loop"):
        code, out, err = _train(data, tmp_path / "c", "--max-steps", "1")
    assert code == 0, out + err
    assert any(ONE_CLASS_WARNING in r.getMessage() for r in caplog.records)  # at the start, logged
    lines = err.splitlines()
    assert f"warning: {ONE_CLASS_WARNING}" in lines  # after the summary
    assert "warning: validation holds 9 windows (fewer than 32)" in err
    assert "best val balanced accuracy" in out
    warnings = _record(tmp_path / "c")["provenance"]["warnings"]  # type: ignore[index]
    assert ONE_CLASS_WARNING in warnings


def test_a_validation_split_of_several_classes_and_enough_windows_warns_of_nothing(tmp_path: Path) -> None:
    episodes = (EpisodeSpec("ep-a", (("train", 24),)), EpisodeSpec("ep-b", (("validation", 40),)))
    data = write_tiny_dataset(tmp_path / "dataset", episodes, image_size=32)
    code, out, err = _train(data, tmp_path / "c", "--max-steps", "1")
    assert code == 0, out + err
    assert "warning:" not in err
    assert _record(tmp_path / "c")["provenance"]["warnings"] == []  # type: ignore[index]
