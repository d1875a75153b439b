"""Errors raised at the boundary (configs, datasets, run directories).

The CLI turns every :class:`PbomacError` into a one-line message and a non-zero exit code.
"""


class PbomacError(Exception):
    """Base class of the errors a user can cause and fix."""


class ConfigError(PbomacError):
    """An invalid configuration value or file."""


class DatasetError(PbomacError):
    """A missing, truncated or inconsistent dataset file."""


class RunDirError(PbomacError):
    """A run directory that cannot be created, resumed or evaluated."""


class RunLocked(RunDirError):
    """A run directory another live process is training into (its ``.lock``)."""
