"""The csm client: query csm servers, open tables in-process, and replay recordings.

This package needs numpy, eclipse-zenoh and mcap; it never imports Pinocchio.
"""

from ._validate import ROBOT_NAME
from .client import Client
from .config import COMPACT_RUNTIME, use_compact_runtime, zenoh_config
from .discovery import RobotListing, ServerToken, ServerWatch, list_robots
from .drives import Drives
from .errors import (
    AmbiguousTableError,
    ChecksumMismatchError,
    ConfigError,
    CsmError,
    InputError,
    QueryTimeoutError,
    RangeError,
    RecordingError,
    RemoteError,
    ResultError,
    ServiceError,
    TableChecksumError,
    TableError,
    TableFormatError,
    TableVersionError,
)
from .interpolation import RULES, Axis
from .payload import Payload
from .replay import RecordingFile, ReplayReport, iter_records, replay
from .simulation import PDController, SimulationError, TorqueProfile, Trajectory, simulate
from .table import (
    FORMAT,
    FORMAT_VERSION,
    Joint,
    PayloadEstimate,
    Table,
    TermGroup,
    Terms,
    open_table,
    write_table,
)

__all__ = [
    "COMPACT_RUNTIME",
    "FORMAT",
    "FORMAT_VERSION",
    "ROBOT_NAME",
    "RULES",
    "AmbiguousTableError",
    "Axis",
    "ChecksumMismatchError",
    "Client",
    "ConfigError",
    "CsmError",
    "Drives",
    "InputError",
    "Joint",
    "PDController",
    "Payload",
    "PayloadEstimate",
    "QueryTimeoutError",
    "RangeError",
    "RecordingError",
    "RecordingFile",
    "RemoteError",
    "ReplayReport",
    "ResultError",
    "RobotListing",
    "ServerToken",
    "ServerWatch",
    "ServiceError",
    "SimulationError",
    "Table",
    "TableChecksumError",
    "TableError",
    "TableFormatError",
    "TableVersionError",
    "TermGroup",
    "Terms",
    "TorqueProfile",
    "Trajectory",
    "iter_records",
    "list_robots",
    "open_table",
    "replay",
    "simulate",
    "use_compact_runtime",
    "write_table",
    "zenoh_config",
]
