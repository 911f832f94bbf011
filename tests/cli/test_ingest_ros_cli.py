"""CliRunner over `karnet inspect` and `karnet ingest udacity | rosbag`.

The commands are mounted on a local app so these tests do not depend on where `cli/app.py` registers
them; tests/cli/test_app.py checks the real app's command tree.
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from karnet_cli.dataset import app as dataset_app
from karnet_cli.ingest import rosbag, udacity
from karnet_cli.inspect import inspect
from tests.karnet_data import bag_factory as bf

runner = CliRunner()
app = typer.Typer()
app.command("inspect")(inspect)
app.command("udacity")(udacity)
app.command("rosbag")(rosbag)
app.add_typer(dataset_app, name="dataset")


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two drives in two folders, the first split by sensor group as Udacity splits them."""
    root = tmp_path_factory.mktemp("bags")
    bf.write_drive(root / "run_a", bf.BagSpec(duration_s=3.0, split="sensor", extras=False))
    bf.write_drive(
        root / "run_b", bf.BagSpec(duration_s=3.0, seed=1, extras=False, cameras=("center", "right"))
    )
    return root


# A complete map of the factory's bags (no camera choices).
CAR_MAP = """
[camera]
topics = ["/center_camera/image_color/compressed"]
[imu]
topics = ["/vehicle/imu/data_raw"]
[gnss]
topics = ["/vehicle/gps/fix"]
[[steering.topics]]
topic = "/vehicle/steering_report"
fields = { steering_rad = "steering_wheel_angle" }
[[speed.topics]]
topic = "/vehicle/steering_report"
fields = { speed_mps = "speed" }
"""


def version_id(out: Path) -> str:
    return str(json.loads((out / "meta" / "manifest.json").read_text())["version_id"])


def test_ingest_udacity_builds_one_episode_per_drive(tmp_path: Path, bags: Path) -> None:
    out = tmp_path / "ds"
    result = runner.invoke(app, ["udacity", str(bags), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert f"version id: {version_id(out)}" in result.stdout and "episodes:   2" in result.stdout
    provenance = json.loads((out / "meta" / "provenance.json").read_text())
    assert "udacity" in json.dumps(provenance) and "sha256" in json.dumps(provenance)


def test_ingest_udacity_mcap_writes_one_file_per_episode(tmp_path: Path, bags: Path) -> None:
    out = tmp_path / "ds"
    result = runner.invoke(app, ["udacity", str(bags / "run_b"), "--out", str(out), "--mcap"])
    assert result.exit_code == 0, result.output
    assert len(list((out / "mcap").glob("*.mcap"))) == 1


def test_ingest_udacity_is_the_same_dataset_with_two_workers(tmp_path: Path, bags: Path) -> None:
    one, two = tmp_path / "one", tmp_path / "two"
    assert runner.invoke(app, ["udacity", str(bags), "--out", str(one)]).exit_code == 0
    result = runner.invoke(app, ["udacity", str(bags), "--out", str(two), "--workers", "2"])
    assert result.exit_code == 0, result.output
    assert version_id(one) == version_id(two)


def test_ingest_rosbag_with_the_starter_map_from_inspect(tmp_path: Path, bags: Path) -> None:
    shown = runner.invoke(app, ["inspect", str(bags / "run_b"), "--topic-map"])
    assert shown.exit_code == 0, shown.output
    tomllib.loads(shown.stdout)  # valid TOML on stdout, nothing else
    map_path = tmp_path / "car.toml"
    map_path.write_text(shown.stdout.replace("steering_ratio = 1.0", "steering_ratio = 14.8"))
    result = runner.invoke(
        app, ["rosbag", str(bags / "run_b"), "--topics", str(map_path), "--out", str(tmp_path / "ds")]
    )
    assert result.exit_code == 0, result.output
    assert "episodes:   1" in result.stdout


def test_inspect_shows_topics_drives_and_preset_matches(bags: Path) -> None:
    result = runner.invoke(app, ["inspect", str(bags)])
    assert result.exit_code == 0, result.output
    for text in ("/vehicle/steering_report", "dbw_mkz_msgs/msg/SteeringReport", "drives (one episode each)"):
        assert text in result.stdout, text
    # drives are named by their first bag's own name (here the id and one path), never by their folder
    assert re.search(r"2016-11-18-10-00-00_camera\s", result.stdout) and "run_a-" not in result.stdout
    assert "topic map 'udacity'" in result.stdout and "MISSING" not in result.stdout


def test_inspect_help_says_how_files_group_into_drives() -> None:
    result = runner.invoke(app, ["inspect", "--help"])
    assert result.exit_code == 0 and "join-gap-s" in result.stdout and "new drive" in result.stdout


@pytest.mark.parametrize("command", ["udacity", "rosbag"])
def test_ingest_help_says_how_files_group_into_drives(command: str) -> None:
    result = runner.invoke(app, [command, "--help"])
    assert result.exit_code == 0 and "merged by time" in result.stdout and "new drive" in result.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["udacity", "{tmp}/nope.bag", "--out", "{tmp}/o"], "nope.bag does not exist"),
        (["udacity", "{tmp}/x.bag.active", "--out", "{tmp}/o"], "rosbag reindex"),
        (["rosbag", "{bags}", "--topics", "{tmp}/none.toml", "--out", "{tmp}/o"], "none.toml does not exist"),
        (
            ["rosbag", "{bags}", "--topics", "{tmp}/map.toml", "--camera", "rear", "--out", "{tmp}/o"],
            "no camera choices",
        ),
    ],
)
def test_bad_input_is_one_line_on_stderr_and_exit_1(
    tmp_path: Path, bags: Path, args: list[str], message: str
) -> None:
    (tmp_path / "x.bag.active").write_bytes(b"#ROSBAG V2.0\n")
    (tmp_path / "map.toml").write_text(CAR_MAP)
    filled = [a.format(tmp=tmp_path, bags=bags) for a in args]
    result = runner.invoke(app, filled)
    assert result.exit_code == 1, result.output
    assert message in result.stderr and result.stderr.strip().count("\n") == 0
    assert "Traceback" not in result.output


def test_when_no_frame_survives_the_error_counts_the_drops_per_signal(tmp_path: Path, bags: Path) -> None:
    # Steering read from the 1 Hz GNSS: no frame has samples within 100 ms on both sides.
    slow = CAR_MAP.replace(
        '"/vehicle/steering_report"\nfields = { steering_rad', '"/vehicle/gps/fix"\nfields = { steering_rad'
    )
    (tmp_path / "slow.toml").write_text(slow.replace('"steering_wheel_angle"', '"latitude"'))
    args = [
        "rosbag",
        str(bags / "run_b"),
        "--topics",
        str(tmp_path / "slow.toml"),
        "--out",
        str(tmp_path / "o"),
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 1, result.output
    error = result.stderr.strip().splitlines()[-1]  # after the progress lines
    assert "no frame survived alignment (60 camera frame(s); dropped because of: steering 60, " in error


def test_a_starter_map_with_required_false_on_steering_is_refused_naming_the_key(
    tmp_path: Path, bags: Path
) -> None:
    (tmp_path / "m.toml").write_text(
        CAR_MAP.replace("[[steering.topics]]", "[steering]\nrequired = false\n[[steering.topics]]")
    )
    args = ["rosbag", str(bags / "run_b"), "--topics", str(tmp_path / "m.toml"), "--out", str(tmp_path / "o")]
    result = runner.invoke(app, args)
    assert result.exit_code == 1 and "m.toml: steering.required = false is not allowed" in result.stderr


def test_an_unknown_camera_is_refused_by_the_option(tmp_path: Path, bags: Path) -> None:
    result = runner.invoke(app, ["udacity", str(bags), "--camera", "rear", "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "rear" in result.output


def test_ingest_udacity_records_the_imu_orientation_attitude(tmp_path: Path, bags: Path) -> None:
    out = tmp_path / "ds"
    args = ["udacity", str(bags / "run_b"), "--out", str(out), "--attitude", "imu-orientation"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    ekf = json.loads((out / "meta" / "provenance.json").read_text())["config"]["ekf"]
    assert (ekf["attitude"], ekf["orientation_frame"]) == ("imu_orientation", "enu_to_body")


def test_ingest_rejects_an_unknown_attitude(tmp_path: Path, bags: Path) -> None:
    result = runner.invoke(
        app, ["udacity", str(bags / "run_b"), "--out", str(tmp_path / "x"), "--attitude", "magic"]
    )
    assert result.exit_code == 2 and "--attitude must be gyro or imu-orientation" in result.output


@pytest.fixture(scope="module")
def ros_dataset(tmp_path_factory: pytest.TempPathFactory, bags: Path) -> Path:
    out = tmp_path_factory.mktemp("ros_ds") / "ds"
    result = runner.invoke(app, ["udacity", str(bags / "run_b"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


def test_info_of_a_real_drive_says_dropped_none_and_shows_the_ekf_figures(ros_dataset: Path) -> None:
    result = runner.invoke(app, ["dataset", "info", str(ros_dataset)])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    dropped = next(line for line in lines if line.startswith("dropped:"))
    assert dropped.strip() != "dropped:"  # "none", or the reasons with their counts
    ekf = [line for line in lines if line.startswith("EKF:")]
    assert re.fullmatch(r"EKF: \d+ GNSS fixes used, \d+ gap\(s\), longest \d+\.\d{3} s", ekf[0])
    assert re.fullmatch(r"EKF: RMS distance to the fixes after update \d+\.\d{3} m \(worst episode\)", ekf[1])


def test_verify_of_a_damaged_dataset_suggests_a_rebuild_command_that_runs(
    tmp_path: Path, ros_dataset: Path
) -> None:
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(ros_dataset, copy)
    shard = next((copy / "data").rglob("*.parquet"))
    shard.write_bytes(shard.read_bytes()[:-1] + bytes([shard.read_bytes()[-1] ^ 1]))
    result = runner.invoke(app, ["dataset", "verify", str(copy)])
    assert result.exit_code == 1
    assert f"`karnet dataset rebuild {copy} --out NEW_DIR`" in result.stderr


def test_inspect_lists_a_karnet_mcap_export_and_exits_0(tmp_path: Path) -> None:
    from tests.karnet_data.test_inspect import write_json_mcap

    export = write_json_mcap(tmp_path / "episode.mcap")
    result = runner.invoke(app, ["inspect", str(export)])
    assert result.exit_code == 0, result.output
    assert "/karnet/frame" in result.stdout and "karnet.Frame (json)" in result.stdout
    assert "not a ROS bag (mcap, profile '')" in result.stdout and "Foxglove" in result.stdout
    assert "Profile is not" not in result.output
