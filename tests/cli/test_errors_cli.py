"""One line and the documented exit code for every refusal (1 bad input, 2 usage), never a traceback,
and nothing an input needs is ever overwritten."""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from karnet_cli.app import app
from karnet_data.format.dataset import open_dataset
from karnet_models.errors import RunError
from karnet_models.training.run_folder import load_checkpoint, read_checkpoint
from tests.karnet_data import bag_factory as bf

runner = CliRunner()


def invoke(*args: object) -> tuple[int, list[str]]:
    """Exit code and stderr lines of `karnet ARGS`, through the real app (and its error formatting)."""
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result.exit_code, result.stderr.strip().splitlines()


# --- usage errors: one line, exit 2 --------------------------------------------------------------


@pytest.mark.parametrize(
    ("flag", "value", "line"),
    [
        ("--episodes", "0", "--episodes must be >= 1, got 0"),
        ("--workers", "0", "--workers must be >= 1, got 0"),
        ("-j", "-3", "--workers must be >= 1, got -3"),
        ("--steering-impulse-rad", "2", "--steering-impulse-rad must be <= 0.5, got 2"),
        ("--steps", "many", "--steps: input should be a valid integer, unable to parse string as an integer, "
                            "got 'many'"),
    ],
)  # fmt: skip
def test_a_bad_option_value_is_one_line_and_exit_2(tmp_path: Path, flag: str, value: str, line: str) -> None:
    code, err = invoke("ingest", "highway", "--out", tmp_path / "x", flag, value)
    assert code == 2
    assert err == [f"karnet ingest highway: {line} (see `karnet ingest highway --help`)"]
    assert not (tmp_path / "x").exists()


def test_a_missing_option_and_an_unknown_command_are_one_line_and_exit_2() -> None:
    assert invoke("ingest", "highway") == (
        2,
        ["karnet ingest highway: missing option '--out' / '-o' (see `karnet ingest highway --help`)"],
    )
    assert invoke("nosuch") == (2, ["karnet: no such command 'nosuch' (see `karnet --help`)"])


def test_a_group_without_a_command_still_shows_its_help() -> None:
    result = runner.invoke(app, ["ingest"])
    assert result.exit_code == 2 and "highway" in result.output


# --- bad input: one line, exit 1 -----------------------------------------------------------------


def test_a_folder_as_topic_map_is_one_line(tmp_path: Path) -> None:
    code, err = invoke("ingest", "rosbag", tmp_path, "--topics", tmp_path, "--out", tmp_path / "ds")
    assert (code, err) == (1, [f"error: topic map {tmp_path} is a folder; pass the .toml file to --topics"])


def test_a_topic_map_that_is_not_utf8_is_one_line(tmp_path: Path) -> None:
    topics = tmp_path / "map.toml"
    topics.write_bytes(b'name = "caf\xe9"\n')  # Latin-1
    code, err = invoke("ingest", "rosbag", tmp_path, "--topics", topics, "--out", tmp_path / "ds")
    assert (code, err) == (
        1,
        [f"error: topic map {topics} is not UTF-8 text (byte 11); save it as UTF-8 TOML"],
    )


def test_overwrite_never_deletes_the_bag_being_ingested(tmp_path: Path) -> None:
    folder = tmp_path / "v"
    bag = bf.write_drive(folder, bf.BagSpec(duration_s=1.0, extras=False)).paths[0]
    before = bag.read_bytes()
    code, err = invoke("ingest", "udacity", bag, "--out", folder, "--overwrite")
    assert code == 1 and err[-1].startswith(f"error: --out {folder} holds the input {bag}")
    assert bag.read_bytes() == before


# --- export mcap: an existing file is replaced only with --overwrite ---------------------------


def test_export_mcap_refuses_to_overwrite_a_file_without_overwrite(
    tiny_highway: Path, tmp_path: Path
) -> None:
    episode = str(open_dataset(tiny_highway).episodes().column("episode_id")[0])
    out = tmp_path / "drive.mcap"
    out.write_bytes(b"someone's file")
    code, err = invoke("export", "mcap", tiny_highway, "--episode", episode, "--out", out)
    assert (code, err) == (1, [f"error: {out}: already exists; pass --overwrite to replace it"])
    assert out.read_bytes() == b"someone's file"
    code, err = invoke("export", "mcap", tiny_highway, "--episode", episode, "--out", out, "--overwrite")
    assert code == 1 and len(err) == 1 and "is not an MCAP file karnet wrote" in err[0]
    assert out.read_bytes() == b"someone's file"  # --overwrite replaces karnet's own exports only
    out.unlink()
    assert invoke("export", "mcap", tiny_highway, "--episode", episode, "--out", out)[0] == 0
    code, _ = invoke("export", "mcap", tiny_highway, "--episode", episode, "--out", out, "--overwrite")
    assert code == 0 and out.read_bytes()[:5] == b"\x89MCAP"


def test_export_mcap_all_refuses_before_writing_any_file(tiny_highway: Path, tmp_path: Path) -> None:
    views = tmp_path / "views"
    assert invoke("export", "mcap", tiny_highway, "--all", "--out", views)[0] == 0
    written = {p.name: p.stat().st_mtime_ns for p in views.iterdir()}
    code, err = invoke("export", "mcap", tiny_highway, "--all", "--out", views)
    assert code == 1 and err[-1].endswith(
        f"and {len(written) - 1} more: already exists; pass --overwrite to replace it"
    )
    assert {p.name: p.stat().st_mtime_ns for p in views.iterdir()} == written


def test_export_mcap_out_inside_the_dataset_is_a_usage_error(tiny_highway: Path, tmp_path: Path) -> None:
    copy = tmp_path / "hw"
    shutil.copytree(tiny_highway, copy)
    code, err = invoke("export", "mcap", copy, "--all", "--out", copy / "views")
    assert code == 2 and len(err) == 1 and "lies inside the dataset" in err[0]
    assert not (copy / "views").exists()


# --- checkpoints: a damaged or foreign file is one line, never torch's advice ------------------


class Evil:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (print, ("this ran",))


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b"not a checkpoint at all", "UnpicklingError"),
        ("truncated", "RuntimeError"),
        (pickle.dumps(Evil()), "UnpicklingError"),
    ],
)
def test_an_unreadable_checkpoint_is_one_line(tmp_path: Path, content: bytes | str, reason: str) -> None:
    path = tmp_path / "best.pt"
    if content == "truncated":
        torch.save({"model": {"w": torch.zeros(100)}}, path)
        path.write_bytes(path.read_bytes()[:200])
    else:
        path.write_bytes(content)  # type: ignore[arg-type]
    with pytest.raises(RunError, match=f"best.pt: not a readable karnet checkpoint \\({reason}\\)") as caught:
        load_checkpoint(tmp_path)
    assert "weights_only" not in str(caught.value) and "\n" not in str(caught.value)


def test_a_checkpoint_of_another_shape_is_one_line(tmp_path: Path) -> None:
    torch.save([torch.zeros(3)], tmp_path / "best.pt")
    with pytest.raises(RunError, match=r"best.pt: not a karnet checkpoint \(no 'model' table\)"):
        load_checkpoint(tmp_path)
    torch.save({"model": {}, "optimizer": {}}, tmp_path / "last.pt")
    with pytest.raises(RunError, match=r"no 'scheduler', 'position', 'rng' table"):
        read_checkpoint(tmp_path / "last.pt", ("model", "optimizer", "scheduler", "position", "rng"))
