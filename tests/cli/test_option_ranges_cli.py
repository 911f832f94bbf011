"""One option-validation rule for the whole CLI: a value outside its range is a usage error, exit 2 in one
line naming the flag, checked where the option is parsed (before anything is read or written). The
walk below feeds bad values to every numeric option of every command, so a new option cannot escape."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer._click.core import Command, Parameter
from typer.testing import CliRunner

from karnet_cli.app import app
from tests.cli.command_tree import commands

runner = CliRunner()


def numeric_options() -> list[tuple[str, str]]:
    return [
        (path, max(param.opts, key=len))
        for path, command in commands()
        for param in command.params
        if param.param_type_name == "option" and getattr(param, "bare_type", str)() in ("int", "float")
    ]


def required_args(command: Command, skip: Parameter | None = None) -> list[str]:
    """Placeholders for the command's required arguments and options (never read: parsing stops first)."""
    args: list[str] = []
    for param in command.params:
        if not param.required or param is skip:
            continue
        if param.param_type_name == "argument":
            args.append("placeholder")
        else:
            args += [max(param.opts, key=len), "placeholder"]
    return args


def invoke(path: str, *args: str) -> tuple[int, list[str]]:
    result = runner.invoke(app, [*path.split(), *args])
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return result.exit_code, result.stderr.strip().splitlines()


def test_the_walk_sees_every_numeric_option() -> None:
    found = numeric_options()
    assert len(found) > 50 and ("ingest highway", "--gnss-sigma-m") in found and ("train ae", "--lr") in found


@pytest.mark.parametrize(("path", "flag"), numeric_options())
@pytest.mark.parametrize("value", ["-1", "nan", "inf", ""])
def test_every_numeric_option_refuses_a_value_outside_its_range_in_one_line(
    path: str, flag: str, value: str
) -> None:
    command = dict(commands())[path]
    code, err = invoke(path, flag, value, *required_args(command))
    assert code == 2, (path, flag, value, err)
    assert (
        len(err) == 1
        and err[0].startswith(f"karnet {path}: {flag}")
        and err[0].endswith(f"(see `karnet {path} --help`)")
    ), err


ISSUE_CASES = [
    ("train ae", ["--max-steps", "0"], "--max-steps must be >= 1, got 0"),
    ("train karnet", ["--epochs", "0"], "--epochs must be >= 1, got 0"),
    ("train classifier", ["--batch-size", "0"], "--batch-size must be >= 1, got 0"),
    ("train waypoints", ["--batch-size", "-1"], "--batch-size must be >= 1, got -1"),
    ("train ae", ["--lr", "nan"], "--lr must be a finite number > 0, got nan"),
    ("train ae", ["--lr", "inf"], "--lr must be a finite number > 0, got inf"),
    ("train karnet", ["--lr", "0"], "--lr must be a finite number > 0, got 0.0"),
    ("train classifier", ["--lr", "-1"], "--lr must be a finite number > 0, got -1.0"),
    ("train ae", ["--image-size", "100"], "--image-size must be a power of two >= 8 (256, 128, 64 ...), got 100"),
    ("train ae", ["--image-size", "0"], "--image-size must be a power of two >= 8 (256, 128, 64 ...), got 0"),
    ("train ae", ["--widths", "16,x"], "--widths must be positive integers separated by commas, e.g. "
     "16,32,64,64, got '16,x'"),
    ("train karnet", ["--window", "1"], "--window must be >= 2, got 1"),
    ("eval-drive", ["--episodes", "0"], "--episodes must be >= 1, got 0"),
    ("eval-drive", ["--time-limit-s", "0"], "--time-limit-s must be a finite number > 0, got 0.0"),
    ("ingest highway", ["--gnss-sigma-m", "-1"], "--gnss-sigma-m must be a finite number > 0, got -1.0"),
    ("ingest highway", ["--gnss-sigma-m", "nan"], "--gnss-sigma-m must be a finite number > 0, got nan"),
    ("ingest highway", ["--gnss-sigma-m", "inf"], "--gnss-sigma-m must be a finite number > 0, got inf"),
    ("ingest highway", ["--seed", "-1"], "--seed must be >= 0, got -1"),
    ("ingest highway", ["--seed", "4294967296"], "--seed must be <= 4294967295, got 4294967296"),
    ("ingest udacity", ["--workers", "-2"], "--workers must be >= 1, got -2"),
    ("ingest rosbag", ["--join-gap-s", "inf"], "--join-gap-s must be a finite number >= 0, got inf"),
    ("ingest udacity", ["--ray-timeout-s", "0"], "--ray-timeout-s must be a finite number > 0, got 0.0"),
    ("inspect", ["--join-gap-s", "nan"], "--join-gap-s must be >= 0.0, got nan"),
    ("eval-classifier", ["--batch-size", "0"], "--batch-size must be >= 1, got 0"),
    ("eval-classifier", ["--batch-size", "-5"], "--batch-size must be >= 1, got -5"),
    ("train ae", ["--workers", "-1"], "--workers must be >= 0, got -1"),
    ("train ae", ["--seed", "-1"], "--seed must be >= 0, got -1"),
]  # fmt: skip


@pytest.mark.parametrize(("path", "args", "line"), ISSUE_CASES)
def test_the_reported_out_of_range_values_are_usage_errors(path: str, args: list[str], line: str) -> None:
    command = dict(commands())[path]
    assert invoke(path, *args, *required_args(command)) == (
        2,
        [f"karnet {path}: {line} (see `karnet {path} --help`)"],
    )


@pytest.mark.parametrize(
    ("path", "args"),
    [
        ("ingest highway", ["--seed", "0", "--gnss-sigma-m", "0.5", "--steering-impulse-rad", "0"]),
        ("ingest rosbag", ["--join-gap-s", "0"]),
        ("train ae", ["--lr", "1e-4", "--image-size", "64", "--widths", "8, 8,8,8", "--workers", "0"]),
        ("train karnet", ["--window", "2", "--seed", "4294967295"]),
        ("eval-drive", ["--route-m", "0.5", "--seed", "0"]),
    ],
)
def test_the_edges_of_each_range_still_parse(path: str, args: list[str], tmp_path: Path) -> None:
    command = dict(commands())[path]
    context = command.make_context(path, [*args, *required_args(command)])  # parses and checks, runs nothing
    assert context.params
