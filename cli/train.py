"""`karnet train ae | karnet | classifier` (being written)."""

import typer

app = typer.Typer(help="Train the autoencoder, KARNet and the classifier.", no_args_is_help=True)
