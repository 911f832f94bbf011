"""`karnet dataset upgrade`: a format-1 dataset refused by the other commands, converted by this one."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from karnet_cli.app import app
from tests.karnet_data.format1 import write_format1

runner = CliRunner()


def test_an_old_dataset_is_refused_then_upgraded_to_one_that_verifies(
    tiny_highway: Path, tmp_path: Path
) -> None:
    old = write_format1(tiny_highway, tmp_path / "old")
    refused = runner.invoke(app, ["dataset", "info", str(old)])
    assert refused.exit_code == 1
    assert f"`karnet dataset upgrade {old} --out NEW`" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
    upgraded = runner.invoke(app, ["dataset", "upgrade", str(old), "--out", str(tmp_path / "new")])
    assert upgraded.exit_code == 0, upgraded.stderr
    assert "upgraded" in upgraded.stdout
    verified = runner.invoke(app, ["dataset", "verify", str(tmp_path / "new")])
    assert verified.exit_code == 0 and verified.stdout.startswith("ok:")
