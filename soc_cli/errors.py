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


def elide(value, head: int = 6, tail: int = 3, fmt=repr) -> str:
    """``value`` as a message shows it: a long sequence elided to its first ``head`` and last
    ``tail`` entries with the count, e.g. ``[0.0, 0.1, 0.2, 0.3, 0.4, 0.5, ..., 89.7, 89.8, 89.9]
    (900 values)``; nested sequences (a matrix as lists of rows) and the values of a dict are
    elided at every level.

    Lists, tuples and numpy arrays are sequences; anything else is ``fmt(value)`` (default
    ``repr``; numpy scalars as the Python numbers they hold).
    """
    if hasattr(value, "tolist") and hasattr(value, "dtype"):   # a numpy array or scalar
        value = value.tolist()
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k!r}: {elide(v, head, tail, fmt)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        open_, close = ("[", "]") if isinstance(value, list) else ("(", ")")
        n = len(value)
        if n <= head + tail + 1:
            inner = ", ".join(elide(v, head, tail, fmt) for v in value)
            return f"{open_}{inner}{',' if n == 1 and close == ')' else ''}{close}"
        shown = [elide(v, head, tail, fmt) for v in value[:head]] + ["..."]
        shown += [elide(v, head, tail, fmt) for v in value[n - tail:]]
        return f"{open_}{', '.join(shown)}{close} ({n} values)"
    return fmt(value)


def is_long(value, head: int = 6, tail: int = 3) -> bool:
    """Whether :func:`elide` would shorten ``value`` (a sequence longer than ``head + tail + 1``
    anywhere inside it)."""
    if hasattr(value, "tolist") and hasattr(value, "dtype"):
        value = value.tolist()
    if isinstance(value, dict):
        return any(is_long(v, head, tail) for v in value.values())
    if isinstance(value, (list, tuple)):
        return len(value) > head + tail + 1 or any(is_long(v, head, tail) for v in value)
    return False
