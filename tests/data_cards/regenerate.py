"""Regenerate the generated data cards: `python -m tests.data_cards.regenerate [CARD ...]`.

Builds each card's recipe (`cards.GENERATED`) into a temporary folder and copies its README.md over
data_cards/CARD, and records the machine's float kernels in data_cards/kernels.json. Run it after any change that moves a version id (the test
`tests/data_cards/test_committed_cards.py` says which card is stale); all cards by default.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

import typer

from karnet_cli.app import app
from tests.data_cards.cards import CARDS_DIR, GENERATED, KERNELS_FILE, float_kernels


def regenerate(name: str) -> None:
    with tempfile.TemporaryDirectory() as scratch:
        out = Path(scratch) / "ds"
        typer.main.get_command(app).main([*GENERATED[name], "--out", str(out)], standalone_mode=False)
        shutil.copyfile(out / "README.md", CARDS_DIR / name)
    kernels = json.loads(KERNELS_FILE.read_text()) if KERNELS_FILE.is_file() else {}
    KERNELS_FILE.write_text(json.dumps(kernels | {name: float_kernels()}, indent=1, sort_keys=True) + "\n")
    print(f"wrote {CARDS_DIR / name}")


def main(names: list[str]) -> None:
    unknown = sorted(set(names) - set(GENERATED))
    if unknown:
        raise SystemExit(f"unknown card(s) {unknown}; generated cards: {', '.join(sorted(GENERATED))}")
    for name in names or sorted(GENERATED):
        regenerate(name)


if __name__ == "__main__":
    main(sys.argv[1:])
