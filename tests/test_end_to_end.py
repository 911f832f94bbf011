"""The whole product on tiny data: ingest highway, train the three stages, evaluate, from the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from karnet_cli.app import app

runner = CliRunner()
COMMON = ["--max-steps", "3", "--batch-size", "4", "--seed", "1", "--device", "cpu"]


def run(*args: str) -> str:
    result = runner.invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return result.stdout


def test_ingest_train_and_evaluate_on_a_tiny_highway_dataset(tmp_path: Path) -> None:
    data, runs = tmp_path / "hw", tmp_path / "runs"
    run("ingest", "highway", "--out", str(data), "--episodes", "3", "--steps", "30", "--seed", "2")
    run("train", "ae", "--data", str(data), "--out", str(runs / "ae"), *COMMON)
    run(
        "train",
        "karnet",
        "--data",
        str(data),
        "--ae",
        str(runs / "ae"),
        "--fusion",
        "late",
        "--out",
        str(runs / "k"),
        *COMMON,
    )
    run(
        "train",
        "classifier",
        "--data",
        str(data),
        "--karnet",
        str(runs / "k"),
        "--out",
        str(runs / "c"),
        *COMMON,
    )
    report = json.loads(run("eval-classifier", "--data", str(data), "--model", str(runs / "c"), "--json"))
    matrix = np.array(report["confusion_matrix"])
    assert matrix.shape == (9, 9)
    assert report["accuracy"] == np.trace(matrix) / matrix.sum()
    for run_dir in ("ae", "k", "c"):
        assert (runs / run_dir / "best.pt").is_file() and (runs / run_dir / "last.pt").is_file()
    version = json.loads((data / "meta" / "manifest.json").read_text())["version_id"]
    assert json.loads((runs / "c" / "config.json").read_text())["dataset"]["version_id"] == version
