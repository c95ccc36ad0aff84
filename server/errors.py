"""Errors raised by the csm server."""

from __future__ import annotations

__all__ = ["ConfigError", "RecorderError", "ServerError"]


class ServerError(Exception):
    """Base of every server error."""


class ConfigError(ServerError):
    """Invalid command-line options, Zenoh configuration or tables."""


class RecorderError(ServerError):
    """The recording directory cannot be used."""
