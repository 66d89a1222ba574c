"""Exception classes whose messages name the offending column, row, key or value.

The command line prints these as one line without a traceback.
"""

from __future__ import annotations


class IcnnMpcError(Exception):
    """Base class of every error that is the user's input, not a bug."""


class DataError(IcnnMpcError, ValueError):
    """A measurement table, weather file or forecast is malformed or implausible."""


class ArtifactError(IcnnMpcError, ValueError):
    """A model artifact is unreadable, of another version, or does not match the schema."""


class ConfigError(IcnnMpcError, ValueError):
    """A parameter file or setting is missing, malformed or out of range."""


#: characters of an offending value that a message quotes at the most
QUOTED_CHARS = 60


def quoted(value: str) -> str:
    """``value`` as a message quotes it: its repr, cut to :data:`QUOTED_CHARS` characters
    (with ``...`` where cut), so that one bad cell keeps the error to one short line."""
    if len(value) <= QUOTED_CHARS:
        return repr(value)
    return f"{value[:QUOTED_CHARS]!r}... ({len(value)} characters)"
