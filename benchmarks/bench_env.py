"""What every benchmark prints beside its figures: the machine's load while it ran."""

from __future__ import annotations

import os


def load_average() -> str:
    """The 1, 5 and 15-minute load averages ("n/a" where the platform has none)."""
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"
