"""The `karnet` application: one module per command group, composed here."""

from __future__ import annotations

import logging
import sys
from typing import Annotated

import typer

from . import dagger, dataset, drive, evaluate, export, ingest, reproduce, train, world
from . import inspect as inspect_cmd
from .common import OneLineUsageGroup
from .help_text import App

app = App(
    name="karnet",
    help=(
        "Driving logs into versioned KARNet datasets, and the KARNet world model trained on them.\n\n"
        "Start with `karnet ingest highway --out data/hw` (no download needed)."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=OneLineUsageGroup,  # usage errors as one line, exit 2 (see common.py for every exit code)
)


def _print_version(value: bool) -> None:
    if value:
        from karnet_data import __version__

        typer.echo(f"karnet {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log debug messages.")] = False,
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_print_version, is_eager=True, help="Print karnet's version and exit."
        ),
    ] = False,
) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


app.add_typer(ingest.app, name="ingest")
app.add_typer(dataset.app, name="dataset")
app.add_typer(export.app, name="export")
app.add_typer(train.app, name="train")
app.command("dagger")(dagger.dagger)
app.command("eval-classifier")(evaluate.eval_classifier)
app.command("eval-drive")(drive.eval_drive)
app.command("eval-world-model")(world.eval_world_model)
app.command("inspect")(inspect_cmd.inspect)
app.command("reproduce")(reproduce.reproduce)


def main() -> None:
    app()
