"""CliRunner over `karnet dataset show`: a contact sheet where asked, or the dataset's own derived one."""

from __future__ import annotations

import shutil
from pathlib import Path

import typer
from typer.testing import CliRunner, Result

from karnet_cli import dataset as dataset_cli
from karnet_data.format.dataset import open_dataset
from karnet_data.format.schema import CARD_PATH

runner = CliRunner()


def make_app() -> typer.Typer:
    app = typer.Typer()
    dataset = typer.Typer()
    for name in ("show", "verify"):
        dataset.command(name)(getattr(dataset_cli, name))
    app.add_typer(dataset, name="dataset")
    return app


APP = make_app()


def invoke(*args: str | Path) -> Result:
    return runner.invoke(APP, [str(a) for a in args])


def _first(root: Path) -> str:
    return str(open_dataset(root).episodes().column("episode_id")[0])


def test_show_writes_the_sheet_where_asked_and_refuses_to_replace_it(
    tiny_highway: Path, tmp_path: Path
) -> None:
    out = tmp_path / "sheet.png"
    episode = _first(tiny_highway)
    result = invoke("dataset", "show", tiny_highway, "--episode", episode, "--out", out, "--frames", "4")
    assert result.exit_code == 0, result.output
    assert result.output.strip() == f"wrote {out}"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    again = invoke("dataset", "show", tiny_highway, "--out", out)  # no --episode: the first one
    assert again.exit_code == 1
    assert "already exists; pass --overwrite to replace it" in again.output
    assert invoke("dataset", "show", tiny_highway, "--out", out, "--overwrite").exit_code == 0


def test_show_without_out_adds_a_sheet_the_manifest_lists_and_the_card_links(
    tiny_highway: Path, tmp_path: Path
) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(tiny_highway, copy)
    version = open_dataset(copy).version_id
    episode = _first(copy)
    result = invoke("dataset", "show", copy, "-e", episode)
    assert result.exit_code == 0, result.output
    sheet = f"sheets/{episode}.png"
    assert (copy / sheet).is_file()
    ds = open_dataset(copy)
    assert ds.version_id == version  # a derived view: the content and its id are unchanged
    assert sheet in [f.path for f in ds.manifest.files]
    assert f"[{episode}]({sheet})" in (copy / CARD_PATH).read_text()
    assert invoke("dataset", "verify", copy).exit_code == 0
    assert invoke("dataset", "show", copy, "-e", episode).exit_code == 0  # its own file: redrawn freely


def test_show_refuses_an_out_inside_the_dataset_and_an_unknown_episode(tiny_highway: Path) -> None:
    inside = invoke("dataset", "show", tiny_highway, "--out", tiny_highway / "x.png")
    assert inside.exit_code == 2
    assert "lies inside the dataset" in " ".join(inside.output.replace("│", " ").split())  # rich's box
    unknown = invoke("dataset", "show", tiny_highway, "-e", "nope", "--out", "/nonexistent/x.png")
    assert unknown.exit_code == 1
    assert "no episode 'nope'" in unknown.output
