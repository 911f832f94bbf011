"""The committed data cards (data_cards/*.md) and how each is built: shared by the test and `regenerate`.

A generated card is the README.md of a build, so it names a version id only that build's bytes give.
Its YAML header records `karnet_version_id`, `karnet_recipe_id` and `karnet_recipe` (the command that
builds it, with `DIR` for the output folder).
"""

from __future__ import annotations

import json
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
# card -> the float kernels of the machine that built it (`float_kernels`), written by `regenerate`
KERNELS_FILE = CARDS_DIR / "kernels.json"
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


def float_kernels() -> str:
    """What picks this machine's float kernels: numpy's SIMD targets and OpenBLAS's core. Another CPU
    computes the simulator's and the EKF's floats with other kernels, whose last bits differ (the
    tiny card's build: another version id with OpenBLAS's Haswell core than with its SkylakeX one)."""
    import numpy as np
    from numpy._core._multiarray_umath import __cpu_features__  # what numpy.show_runtime reads
    from threadpoolctl import threadpool_info

    np.ones((2, 2)) @ np.ones((2, 2))  # threadpoolctl lists the loaded libraries: numpy's OpenBLAS is
    simd = " ".join(sorted(name for name, found in __cpu_features__.items() if found))
    found = threadpool_info()
    blas = sorted({f"{i['internal_api']} {i.get('architecture')}" for i in found if "numpy" in i["filepath"]})
    return f"{'; '.join(blas)}; numpy {simd}"


def recorded_kernels(name: str) -> str | None:
    """The float kernels the card `name` was built with (None: not recorded)."""
    recorded: dict[str, str] = json.loads(KERNELS_FILE.read_text()) if KERNELS_FILE.is_file() else {}
    return recorded.get(name)
