"""The csm server: serves table files over Zenoh and records every query to MCAP."""

from .errors import ConfigError, RecorderError, ServerError
from .recorder import Recorder, RecorderConfig
from .service import Limits, RobotService, key_prefix

__all__ = [
    "ConfigError",
    "Limits",
    "Recorder",
    "RecorderConfig",
    "RecorderError",
    "RobotService",
    "ServerError",
    "key_prefix",
]
