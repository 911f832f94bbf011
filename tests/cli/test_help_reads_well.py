"""Every command's `--help` reads as Typer's own docs do (cli/help_text.py): no type noise on flags and
paths, no braces in a Usage line, help on every option, each default in brackets rather than in prose,
paragraphs that the terminal wraps, and arguments that say what the command really accepts."""

from __future__ import annotations

import re

import pytest
from typer._click.core import Command, Parameter
from typer.testing import CliRunner

from karnet_cli.app import app
from tests.cli.command_tree import commands

WIDE = {"COLUMNS": "1000"}  # one line per option row, so a row can be read whole
runner = CliRunner()


PATHS = [path for path, _ in commands(groups=True)]
LEAVES = [path for path, _ in commands()]
# The commands that write into or beside a dataset, or read it as local files: a folder, never a URL.
LOCAL_ONLY = ["dataset card", "dataset show", "dataset rebuild", "dataset upgrade", "export mcap"]


def command_at(path: str) -> Command:
    return dict(commands(groups=True))[path]


def help_of(path: str) -> str:
    result = runner.invoke(app, [*path.split(), "--help"], env=WIDE)
    assert result.exit_code == 0, result.output
    return result.stdout


def row(text: str, param: Parameter) -> str:
    """The help line of an option: the table row that starts with its longest switch."""
    switch = max(param.opts, key=len)
    lines = [line for line in text.splitlines() if re.match(rf"│\s+(\*\s+)?{re.escape(switch)}\s", line)]
    assert lines, f"{switch} is not in the help"
    return lines[0]


@pytest.mark.parametrize("path", PATHS)
def test_the_help_shows_no_type_noise_and_no_braces(path: str) -> None:
    text = help_of(path)
    for noise in ("<bool>", "<str>", "{"):
        assert noise not in text, f"`karnet {path} --help` shows {noise}"


@pytest.mark.parametrize("path", PATHS)
def test_every_parameter_has_help_text(path: str) -> None:
    missing = [p.name for p in command_at(path).params if not getattr(p, "hidden", False) and not p.help]  # type: ignore[attr-defined]
    assert missing == []


@pytest.mark.parametrize("path", PATHS)
def test_each_default_is_shown_in_brackets_not_in_prose(path: str) -> None:
    text = help_of(path)
    for param in command_at(path).params:
        helped = getattr(param, "help", None) or ""
        assert "(default" not in helped and "default:" not in helped, (param.name, "a default in prose")
        off_switch = getattr(param, "is_flag", False) and param.default is False
        has_default = param.default is not None or isinstance(getattr(param, "show_default", None), str)
        if param.param_type_name == "option" and has_default and not off_switch:
            assert "[default: " in row(text, param), f"{param.name}: its default is not shown"


@pytest.mark.parametrize("path", PATHS)
def test_help_paragraphs_are_single_lines_the_terminal_wraps(path: str) -> None:
    for paragraph in (command_at(path).help or "").split("\n\n"):
        assert "\n" not in paragraph or paragraph.startswith("\b"), paragraph


@pytest.mark.parametrize(
    ("path", "usage"),
    [("dataset card", "[OPTIONS] DIR"), ("dataset diff", "[OPTIONS] A B"), ("inspect", "[OPTIONS] BAG...")],
)
def test_a_usage_line_names_arguments_by_their_metavar(path: str, usage: str) -> None:
    (line,) = [line.strip() for line in help_of(path).splitlines() if "Usage:" in line]
    assert line == f"Usage: karnet {path} {usage}"


@pytest.mark.parametrize("path", LOCAL_ONLY)
def test_the_local_only_commands_say_they_take_a_folder_and_refuse_a_url(path: str) -> None:
    (argument,) = [p for p in command_at(path).params if p.param_type_name == "argument"]
    assert argument.metavar == "DIR" and "local folder" in (argument.help or "")  # type: ignore[attr-defined]
    extra = {"dataset rebuild": ["--check"], "dataset upgrade": ["--out", "x"], "export mcap": ["--all"]}
    result = runner.invoke(app, [*path.split(), "s3://bucket/ds", *extra.get(path, [])])
    assert result.exit_code == 1 and "needs a local dataset folder" in result.stderr, result.output


@pytest.mark.parametrize("path", ["dataset info", "dataset verify", "dataset diff"])
def test_the_reading_commands_say_they_take_a_folder_or_a_url(path: str) -> None:
    arguments = [p for p in command_at(path).params if p.param_type_name == "argument"]
    assert arguments and all("URL" in (p.help or "") for p in arguments)  # type: ignore[attr-defined]


def test_the_autoencoder_batch_counts_frames_and_the_others_windows() -> None:
    assert "Frames per batch." in row(help_of("train ae"), _option("train ae", "--batch-size"))
    for stage in ("karnet", "classifier", "waypoints"):
        path = f"train {stage}"
        assert "Windows per batch." in row(help_of(path), _option(path, "--batch-size"))


def _option(path: str, switch: str) -> Parameter:
    return next(p for p in command_at(path).params if switch in p.opts)


@pytest.mark.parametrize("path", LEAVES)
def test_an_unknown_option_suggests_nothing_unrelated(path: str) -> None:
    result = runner.invoke(app, [*path.split(), "--bogus"])
    assert result.exit_code == 2
    assert result.stderr.startswith(f"karnet {path}: no such option: --bogus (see ")
    assert "Possible options" not in result.stderr


def test_a_near_miss_suggests_the_option_meant() -> None:
    result = runner.invoke(app, ["train", "ae", "--epoch", "3"])
    assert result.exit_code == 2 and "(Possible options: --epochs)" in result.stderr
