"""Errors raised by the csm client library.

Every error derives from :class:`CsmError`, so a controller can catch one type. Errors from zenoh and mcap
are translated into these at the boundary.
"""

from __future__ import annotations

__all__ = [
    "ChecksumMismatchError",
    "ConfigError",
    "CsmError",
    "InputError",
    "QueryTimeoutError",
    "RangeError",
    "RecordingError",
    "RemoteError",
    "ResultError",
    "ServiceError",
    "TableChecksumError",
    "TableError",
    "TableFormatError",
    "TableVersionError",
]


class CsmError(Exception):
    """Base of every csm error."""


class TableError(CsmError):
    """A table file cannot be trusted or read."""


class TableFormatError(TableError):
    """The file is not a csm table, or its header does not match its contents."""


class TableVersionError(TableError):
    """The table was written in a format version this library does not read."""


class TableChecksumError(TableError):
    """The table's contents do not match the checksum in its header."""


class InputError(CsmError, ValueError):
    """A state (q, qd, qdd) has the wrong shape, a non-finite value, or is otherwise malformed."""


class RangeError(InputError):
    """A joint position lies outside the range a table covers."""


class ResultError(InputError):
    """A state's result is not finite: its velocities or accelerations are too large for float64."""


class ConfigError(CsmError, ValueError):
    """A configuration file, option or environment variable is invalid (Zenoh's, or ``CSM_*``)."""


class ServiceError(CsmError):
    """Talking to a csm server failed."""


class QueryTimeoutError(ServiceError, TimeoutError):
    """No reply arrived before the timeout."""


class RemoteError(ServiceError):
    """The server answered with an error; the message is the server's."""


class ChecksumMismatchError(ServiceError):
    """The reply came from a table other than the one the client pinned."""


class AmbiguousTableError(ServiceError):
    """The robot is served with more than one table and the client pinned none: answers could be either's."""


class RecordingError(CsmError):
    """A recording cannot be read."""
