"""The `karnet` app: every command group and command is registered where the README says."""

from __future__ import annotations

import typer
from typer.core import TyperGroup

from karnet_cli.app import app

EXPECTED = {
    "ingest": {"highway": None, "udacity": None, "rosbag": None},
    "dataset": {
        "info": None,
        "verify": None,
        "diff": None,
        "rebuild": None,
        "card": None,
        "show": None,
        "upgrade": None,
    },
    "export": {"mcap": None},
    "train": {"ae": None, "karnet": None, "classifier": None, "waypoints": None, "rl": None},
    "eval-classifier": None,
    "dagger": None,
    "eval-drive": None,
    "eval-world-model": None,
    "inspect": None,
    "reproduce": None,
}


def tree(command: object) -> dict[str, object] | None:
    """Command names, nested by group (None for a leaf command)."""
    if not isinstance(command, TyperGroup):
        return None
    return {name: tree(sub) for name, sub in command.commands.items()}


def test_the_karnet_app_registers_these_commands() -> None:
    assert tree(typer.main.get_command(app)) == EXPECTED


def test_version_prints_the_one_package_version_and_exits_0() -> None:
    from typer.testing import CliRunner

    from karnet_data import __version__

    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0, result.output
    assert result.output == f"karnet {__version__}\n"
