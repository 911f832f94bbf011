"""Errors of the model package; all are KarnetErrors, so the CLI prints them as one line."""

from karnet_data.errors import KarnetError


class ModelError(KarnetError):
    """Base of the model package's errors."""


class WindowError(ModelError):
    """A dataset split has too few windows for what was asked."""


class RunError(ModelError):
    """A run folder is missing, of the wrong stage, or holds a checkpoint that does not fit."""
