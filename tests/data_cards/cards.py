"""The committed data cards (data_cards/*.md) and how each is built: shared by the test and `regenerate`.

A generated card is the README.md of a build, so it names a version id only that build's bytes give.
Its YAML header records `karnet_version_id`, `karnet_recipe_id` and `karnet_recipe` (the command that
builds it, with `DIR` for the output folder).
"""

from __future__ import annotations

import shlex
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CARDS_DIR = REPO / "data_cards"

# card -> the `karnet` arguments that build it (--out is added). The tiny card is rebuilt by the test
# (a few seconds); the default one (12 x 300 frames, about a minute) only by `regenerate`.
GENERATED = {
    "highway-tiny.md": ["ingest", "highway", "--episodes", "2", "--steps", "40", "--seed", "0"],
    "highway-default.md": ["ingest", "highway"],
}
# Written by hand from a reference, with `[from build]` markers: no build pins their numbers.
HAND_WRITTEN = ("TEMPLATE.md", "udacity-ch2-ch3.md")


def header(card: Path) -> dict[str, str]:
    """The `key: value` lines of a card's YAML header (top-level scalars only), quotes removed."""
    lines = card.read_text().split("\n")
    end = lines.index("---", 1)
    fields: dict[str, str] = {}
    for line in lines[1:end]:
        key, sep, value = line.partition(":")
        if sep and not line.startswith((" ", "-", "#")) and value.strip():
            fields[key.strip()] = value.split(" #")[0].strip().strip("'")
    return fields


def recipe_args(card: Path, out: Path) -> list[str]:
    """The card's recorded `karnet_recipe` as `karnet` arguments, building into `out`."""
    words = shlex.split(header(card)["karnet_recipe"])
    if words[:1] != ["karnet"]:
        raise ValueError(f"{card}: karnet_recipe does not start with `karnet`: {words}")
    return [str(out) if w == "DIR" else w for w in words[1:]]


def library_line(card: Path) -> dict[str, str]:
    """{library: version} from the card's `Library versions:` sentence."""
    text = card.read_text().split("Library versions: ", 1)[1].split(".\n", 1)[0]
    return dict(item.strip().split(" ", 1) for item in text.replace("\n", " ").split(", "))
