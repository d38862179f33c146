"""Exceptions of soc_cli.

Library code raises these; only :mod:`soc_cli.cli` turns them into a one-line message and an
exit code (2 for every :class:`SocError`). Anything else is a bug.
"""


class SocError(Exception):
    """Base class: a problem the user can fix (bad input, stale artifact, numerical breakdown)."""


class ConfigError(SocError):
    """The config file or a command-line value is wrong (names the dotted key)."""


class ArtifactError(SocError):
    """An artifact is missing, corrupt, of another schema, or stale (names the file)."""


class ModelError(SocError):
    """A model (built-in or plugin) cannot be built or misbehaves (wrong shapes, non-finite output)."""


class NumericalError(SocError):
    """A numerical breakdown: divergence, singular matrix, indefinite covariance.

    The message names the stage or routine, the time step and the quantity, with a hint.
    """
