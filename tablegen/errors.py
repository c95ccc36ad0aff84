"""Errors raised while building or verifying tables."""

from __future__ import annotations

__all__ = ["BuildError", "ModelError", "TablegenError", "VerificationError"]


class TablegenError(Exception):
    """Base of every tablegen error."""


class ModelError(TablegenError):
    """The robot description cannot be loaded, or describes a model tables do not support."""


class BuildError(TablegenError):
    """A build option is invalid, or the build itself failed."""


class VerificationError(TablegenError):
    """A table's error against Pinocchio exceeds its declared tolerance."""
