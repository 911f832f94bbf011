"""The karnet app's commands as the help and option tests walk them."""

from __future__ import annotations

from collections.abc import Iterator

import typer
from typer._click.core import Command
from typer.core import TyperGroup

from karnet_cli.app import app

ROOT = typer.main.get_command(app)


def commands(group: Command = ROOT, path: str = "", *, groups: bool = False) -> Iterator[tuple[str, Command]]:
    """Every command by its path ("train ae"); with `groups` every group too, the root ("") first."""
    if groups:
        yield path, group
    for name, command in getattr(group, "commands", {}).items():
        full = f"{path} {name}".strip()
        if isinstance(command, TyperGroup):
            yield from commands(command, full, groups=groups)
        else:
            yield full, command
