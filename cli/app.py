"""The `karnet` application: one module per command group, composed here."""

from __future__ import annotations

import typer

from . import dataset, dataset_extra, evaluate, export, ingest, ingest_ros, reproduce, train
from . import inspect as inspect_cmd
from .common import setup_logging

app = typer.Typer(
    name="karnet",
    help=(
        "Driving logs into versioned KARNet datasets, and the KARNet world model trained on them.\n\n"
        "Start with `karnet ingest highway --out data/hw` (no download needed)."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages.")) -> None:
    setup_logging(verbose)


ingest.app.command("udacity")(ingest_ros.udacity)
ingest.app.command("rosbag")(ingest_ros.rosbag)
dataset.app.command("diff")(dataset_extra.diff)
dataset.app.command("rebuild")(dataset_extra.rebuild)
dataset.app.command("card")(dataset_extra.card)

app.add_typer(ingest.app, name="ingest")
app.add_typer(dataset.app, name="dataset")
app.add_typer(export.app, name="export")
app.add_typer(train.app, name="train")
app.command("eval-classifier")(evaluate.eval_classifier)
app.command("inspect")(inspect_cmd.inspect)
app.command("reproduce")(reproduce.reproduce)


def main() -> None:
    app()
