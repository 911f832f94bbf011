"""One base error for karnet. Messages name the file, the bad value and the fix."""


class KarnetError(Exception):
    """Base class: the CLI prints these as one line and exits 1."""


class ConfigError(KarnetError):
    """A configuration value is out of range or inconsistent."""


class SourceError(KarnetError):
    """A source file cannot be read or lacks what the recipe needs."""


class DatasetError(KarnetError):
    """A dataset folder is missing, incomplete or does not match its manifest."""
