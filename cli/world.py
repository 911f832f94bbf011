"""`karnet eval-world-model`: a trained KARNet rolled open loop and scored at horizons, beside the baselines."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from .common import fails_cleanly
from .options import AsJson, Device, DeviceName


def _numbers(text: str | None, kind: type, option: str) -> tuple:  # type: ignore[type-arg]
    if text is None:
        return ()
    try:
        values = tuple(kind(v) for v in text.split(","))
    except ValueError:
        raise typer.BadParameter(
            f"give numbers separated by commas, got {text!r}", param_hint=option
        ) from None
    if not values or any(v <= 0 for v in values):
        raise typer.BadParameter(f"every horizon must be > 0, got {text!r}", param_hint=option)
    return values


@fails_cleanly
def eval_world_model(
    model: Annotated[
        Path, typer.Option("--model", metavar="RUN", help="The --out of `karnet train karnet`.")
    ],
    data: Annotated[str, typer.Option("--data", metavar="DIR|URL", help="A dataset folder or an s3:// URL.")],
    split: Annotated[
        str, typer.Option(metavar="<train|validation|test>", help="The split to score.")
    ] = "test",
    horizons: Annotated[
        str | None,
        typer.Option(metavar="N,N,...", help="Frames ahead to score.", show_default="1,2,5,10,20"),
    ] = None,
    horizons_s: Annotated[
        str | None,
        typer.Option(
            "--horizons-s",
            metavar="S,S,...",
            help="Seconds ahead instead, at the dataset's camera rate, e.g. 0.05,0.5,1.",
        ),
    ] = None,
    context: Annotated[
        int, typer.Option(min=1, max=100, help="Frames the model reads before rolling out.")
    ] = 4,
    max_windows: Annotated[
        int | None,
        typer.Option(
            "--max-windows",
            min=1,
            help="Score at most N windows spread over the split.",
            show_default="all",
        ),
    ] = None,
    device: Device = DeviceName.AUTO,
    as_json: AsJson = False,
) -> None:
    """MS-SSIM of KARNet's open-loop predictions at each horizon against copying the last frame, the latent
    copied, the autoencoder's ceiling and the last frame moved by the EKF's motion (heading-up highway
    data); writes RUN/world-model-SPLIT.json and a picture of true against predicted frames."""
    from karnet_models.evaluate import evaluate_world_model
    from karnet_models.world_model import HORIZONS

    if horizons is not None and horizons_s is not None:
        raise typer.BadParameter("give --horizons or --horizons-s, not both", param_hint="--horizons")
    frames = _numbers(horizons, int, "--horizons") or HORIZONS
    seconds = _numbers(horizons_s, float, "--horizons-s") or None
    report = evaluate_world_model(
        model, data, split=split, horizons=frames, horizons_s=seconds, context=context, max_windows=max_windows,
        device=device.value,
    )  # fmt: skip
    if as_json:
        typer.echo(json.dumps(report, sort_keys=True))
        return
    series = {"model": report["model"]} | ({"+detail": report["detail"]} if "detail" in report else {})
    series |= report["baselines"]
    typer.echo(f"{'horizon':>14} " + " ".join(f"{n:>12}" for n in series))
    for h, s in zip(report["horizons"], report["horizons_s"], strict=True):
        row = [values[f"horizon_{h}"]["msssim_mean"] for values in series.values()]
        typer.echo(f"{h:>4} ({s:5.2f} s) " + " ".join(f"{v:>12.3f}" for v in row))
    if "detail" in report:
        weights = ", ".join(f"{w:g}" for w in report["detail"]["weights"])
        typer.echo(
            f"+detail: the model's frame plus w x the last frame's reconstruction error, w per horizon "
            f"({weights}) fitted on the {report['detail_fit_split']} split"
        )
    typer.echo(f"({report['windows']} windows; {model}/world-model-{split}.json)")
