"""CliRunner over `karnet train ae | karnet | classifier | waypoints` and `karnet eval-classifier` on a tiny
dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from karnet_cli.app import app
from tests.karnet_models.tiny_dataset import EpisodeSpec, write_tiny_dataset

runner = CliRunner()
COMMON = ["--max-steps", "3", "--batch-size", "4", "--seed", "1", "--device", "cpu"]
# small: few validation windows, so the three stages and the evaluation take seconds
EPISODES = (
    EpisodeSpec("ep-a", (("train", 10),)),
    EpisodeSpec("ep-b", (("train", 8), ("validation", 6))),
    EpisodeSpec("ep-c", (("test", 9),)),
)


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> None:
    torch.set_num_threads(1)  # see tests/karnet_models/conftest.py


def _invoke(*args: str) -> tuple[int, str, str]:
    result = runner.invoke(app, list(args))
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One chain ae -> karnet (early) -> classifier, trained through the CLI once for the module."""
    root = tmp_path_factory.mktemp("cli")
    data = write_tiny_dataset(root / "dataset", EPISODES)
    paths = {"data": data, "ae": root / "ae", "karnet": root / "k-early", "classifier": root / "c-early"}
    steps = [
        ["train", "ae", "--data", str(data), "--out", str(paths["ae"])],
        ["train", "karnet", "--data", str(data), "--ae", str(paths["ae"]), "--fusion", "early",
         "--out", str(paths["karnet"])],
        ["train", "classifier", "--data", str(data), "--karnet", str(paths["karnet"]),
         "--out", str(paths["classifier"])],
    ]  # fmt: skip
    for args in steps:
        code, out, err = _invoke(*args, *COMMON)
        assert code == 0, out + err
        assert "3 steps" in out
    return paths


@pytest.mark.parametrize("stage", ["ae", "karnet", "classifier"])
def test_each_training_command_writes_a_complete_run_folder(runs: dict[str, Path], stage: str) -> None:
    run = runs[stage]
    files = {p.name for p in run.iterdir()}
    assert {"config.json", "metrics.csv", "last.pt", "best.pt", "loss.png"} <= files
    assert ("frames.png" in files) == (stage != "classifier")
    record = json.loads((run / "config.json").read_text())
    assert record["stage"] == stage
    assert record["config"]["train"]["max_steps"] == 3 and record["config"]["train"]["batch_size"] == 4
    checkpoint = torch.load(run / "last.pt", weights_only=True)
    assert checkpoint["position"]["step"] == 3


def test_eval_classifier_json_accuracy_agrees_with_its_confusion_matrix(runs: dict[str, Path]) -> None:
    code, out, err = _invoke("eval-classifier", "--data", str(runs["data"]), "--model", str(runs["classifier"]),
                             "--split", "test", "--json", "--device", "cpu")  # fmt: skip
    assert code == 0, out + err
    report = json.loads(out)
    matrix = np.array(report["confusion_matrix"])
    assert matrix.shape == (9, 9) and matrix.sum() == 6  # 9 test frames: 6 windows of 4
    assert report["accuracy"] == pytest.approx(np.trace(matrix) / matrix.sum())
    assert (runs["classifier"] / "eval-test.json").is_file()
    assert (runs["classifier"] / "confusion-test.png").is_file()


def test_eval_classifier_warns_on_another_dataset_version(runs: dict[str, Path], tmp_path: Path) -> None:
    other = write_tiny_dataset(tmp_path / "other", EPISODES, seed=5)
    code, out, err = _invoke(
        "eval-classifier", "--data", str(other), "--model", str(runs["classifier"]), "--device", "cpu"
    )
    assert code == 0, out + err
    assert err.startswith("warning: ") and "the classifier was trained on" in err
    assert "accuracy" in out


def test_resume_refuses_other_options_and_accepts_the_recorded_ones(runs: dict[str, Path]) -> None:
    code, _, err = _invoke("train", "karnet", "--data", str(runs["data"]), "--out", str(runs["karnet"]),
                           "--fusion", "late", "--resume", *COMMON)  # fmt: skip
    assert code == 1
    assert err.count("\n") == 1 and err.startswith("error: ") and "karnet.fusion = 'early'" in err
    # resuming a finished run with the same options has nothing left to do and succeeds
    code, out, err = _invoke(
        "train", "ae", "--data", str(runs["data"]), "--out", str(runs["ae"]), "--resume", *COMMON
    )
    assert code == 0, out + err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["train", "ae", "--data", "{tmp}", "--out", "{tmp}/ae"], "not a karnet dataset"),
        (["train", "karnet", "--data", "{data}", "--ae", "{classifier}", "--out", "{tmp}/k"],
         "holds a `classifier` run, but --ae needs the --out of `karnet train ae`"),
        (["train", "classifier", "--data", "{data}", "--karnet", "{ae}", "--out", "{tmp}/c"],
         "holds a `ae` run, but --karnet needs the --out of `karnet train karnet`"),
        (["eval-classifier", "--data", "{data}", "--model", "{karnet}"],
         "holds a `karnet` run, but --model needs the --out of `karnet train classifier`"),
        (["train", "ae", "--data", "{data}", "--out", "{tmp}/ae2", "--batch-size", "64"],
         "train split has 18 window(s)"),
        (["train", "karnet", "--data", "{data}", "--ae", "{ae}", "--out", "{tmp}/k2", "--window", "12"],
         "train split has 0 window(s) of 12 consecutive frames"),
        (["train", "ae", "--data", "{data}", "--out", "{ae}"], "already holds a run; pass --resume"),
        (["train", "waypoints", "--data", "{data}", "--karnet", "{karnet}", "--out", "{classifier}"],
         "already holds a run; pass --resume"),
        (["train", "waypoints", "--data", "{data}", "--out", "{tmp}/w"], "--karnet is required"),
        (["train", "ae", "--data", "{data}", "--out", "{data}/runs/ae"], "is inside the dataset"),
    ],
)  # fmt: skip
def test_bad_input_is_one_line_on_stderr_and_exit_1(
    runs: dict[str, Path], tmp_path: Path, args: list[str], message: str
) -> None:
    values = {k: str(v) for k, v in runs.items()} | {"tmp": str(tmp_path)}
    extra = [] if "--batch-size" in args else ["--batch-size", "4"]
    if args[0] == "train":
        extra += ["--max-steps", "1", "--device", "cpu"]
    code, _, err = _invoke(*[a.format(**values) for a in args], *extra)
    assert code == 1
    assert err.startswith("error: ") and err.count("\n") == 1
    assert message in err


def test_an_ekf_classifier_takes_its_state_form_class_weights_and_validation_interval(
    runs: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "c-ekf"
    code, stdout, err = _invoke(
        "train", "classifier", "--data", str(runs["data"]), "--input", "ekf", "--state", "ego",
        "--class-weights", "none", "--eval-every", "1", "--out", str(out), *COMMON,
    )  # fmt: skip
    assert code == 0, stdout + err
    assert "best val balanced accuracy" in stdout
    config = json.loads((out / "config.json").read_text())["config"]
    assert config["classifier"]["class_weights"] == "none" and config["data"]["normaliser"]["state"] == "ego"
    assert sum(",val," in row for row in (out / "metrics.csv").read_text().splitlines()) == 3
    code, _, err = _invoke("train", "classifier", "--data", str(runs["data"]), "--karnet", str(runs["karnet"]),
                           "--state", "ego", "--out", str(tmp_path / "c-bad"), *COMMON)  # fmt: skip
    assert code == 1 and "reads paper states" in err
