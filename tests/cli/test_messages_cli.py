"""What the CLI says matches what happened: the training bar names the loss in use, a resumed finished
run says it was finished (with its last loss, never nan), a stopped run that kept last.pt points to
--resume, and `dataset info` of something that is no dataset suggests an ingest that then works."""

from __future__ import annotations

import contextlib
import re
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

import karnet_cli.train.ae as ae_cli
import karnet_cli.train.shared as shared
from karnet_cli.app import app
from tests.karnet_data import bag_factory as bf

runner = CliRunner()
EKF = ["train", "classifier", "--input", "ekf", "--batch-size", "4", "--device", "cpu", "--seed", "1"]


def invoke(*args: object) -> tuple[int, str, list[str]]:
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result.exit_code, result.stdout, result.stderr.strip().splitlines()


def test_the_autoencoder_bar_names_the_loss_it_trains_with(
    tiny_highway: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    shown: list[str] = []
    real = ae_cli.progress

    def recording(description: str, out: Path | None = None) -> contextlib.AbstractContextManager[object]:
        shown.append(description)
        return real(description, out)

    monkeypatch.setattr(ae_cli, "progress", recording)
    small = [
        "--image-size",
        "64",
        "--widths",
        "8,8,8,8",
        "--max-steps",
        "1",
        "--batch-size",
        "4",
        "--device",
        "cpu",
    ]
    for loss in ("mse", "msssim"):
        code, _, err = invoke(
            "train", "ae", "--data", tiny_highway, "--out", tmp_path / loss, "--loss", loss, *small
        )
        assert code == 0, err
    assert shown == ["train ae (64 px, MSE)", "train ae (64 px, MS-SSIM 3 scales)"]


def test_resuming_a_finished_run_says_it_was_finished_with_its_last_loss(
    tiny_highway: Path, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    code, out, err = invoke(*EKF, "--data", tiny_highway, "--out", run, "--max-steps", "2")
    assert code == 0, err
    final = re.search(r"final loss (\d+\.\d{4})", out)
    assert final is not None and float(final.group(1)) > 0, out  # a finite loss was reported
    code, out, err = invoke(*EKF, "--data", tiny_highway, "--out", run, "--max-steps", "2", "--resume")
    assert code == 0, err
    assert out.strip().startswith(f"{run}: already finished (2 steps, ") and "nan" not in out
    assert f"nothing trained; its final loss {final.group(1)}" in out


@contextlib.contextmanager
def stopping_at(step: int) -> Iterator[Callable[[], object]]:
    """progress_bar whose `advance` is Ctrl-C at the `step`-th step (as a stop lands in a real run)."""

    @contextlib.contextmanager
    def bar(description: str, total: int | None) -> Iterator[Callable[[int, str], None]]:
        done = [0]

        def advance(n: int, message: str = "") -> None:
            done[0] += n
            if done[0] >= step:
                raise KeyboardInterrupt

        yield advance

    yield bar


def test_a_stopped_run_that_kept_last_pt_points_to_resume(
    tiny_highway: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    run = tmp_path / "run"
    with stopping_at(3) as bar:
        monkeypatch.setattr(shared, "progress_bar", bar)
        code, _, err = invoke(
            *EKF, "--data", tiny_highway, "--out", run, "--max-steps", "6", "--checkpoint-every", "1"
        )
    assert code == 130 and err[-1] == (
        f"karnet: stopped by SIGINT; {run} keeps its last checkpoint (last.pt): continue with the same command "
        "and --resume"
    )
    assert (run / "last.pt").is_file() and not list(run.glob("*.tmp"))
    monkeypatch.undo()
    code, out, err = invoke(*EKF, "--data", tiny_highway, "--out", run, "--max-steps", "6", "--checkpoint-every",
                            "1", "--resume")  # fmt: skip
    assert code == 0 and "6 steps" in out, err


def test_a_stop_before_any_checkpoint_does_not_claim_one(
    tiny_highway: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with stopping_at(1) as bar:
        monkeypatch.setattr(shared, "progress_bar", bar)
        code, _, err = invoke(*EKF, "--data", tiny_highway, "--out", tmp_path / "run", "--max-steps", "6")
    assert (
        code == 130 and "holds no checkpoint yet: the same command with --resume starts it again" in err[-1]
    )


def test_info_of_a_bag_suggests_an_ingest_that_then_works(tmp_path: Path) -> None:
    bag = bf.write_drive(tmp_path / "bags", bf.BagSpec(duration_s=3.0, extras=False)).paths[0]
    for path in (bag, bag.parent):
        code, _, err = invoke("dataset", "info", path)
        assert code == 1 and len(err) == 1, err
        suggested = re.search(r"`(karnet ingest udacity [^`]+)`", err[0])
        assert suggested is not None and "--out NEW_DIR" in suggested.group(1), err
    new = tmp_path / "ds"
    args = suggested.group(1).replace("NEW_DIR", str(new)).split()[1:]
    code, _, err = invoke(*args)
    assert code == 0, err
    assert invoke("dataset", "info", new)[0] == 0


def test_info_of_other_paths_suggests_nothing_that_would_be_refused(tmp_path: Path) -> None:
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("mine")
    (tmp_path / "file.txt").write_text("mine")
    (tmp_path / "empty").mkdir()
    cases = {
        tmp_path
        / "notes": "not a karnet dataset (meta/info.json is missing); pass the folder that `karnet ingest` wrote",
        tmp_path / "file.txt": "not a folder; pass the folder that `karnet ingest` wrote",
        tmp_path / "empty": f"build one with `karnet ingest highway --out {tmp_path / 'empty'}`",
        tmp_path / "missing": f"build one with `karnet ingest highway --out {tmp_path / 'missing'}`",
    }
    for path, text in cases.items():
        code, _, err = invoke("dataset", "info", path)
        assert code == 1 and len(err) == 1 and text in err[0], err
