"""occplan's exception types.

Every module that reads input raises one of these with a message naming the
file / field / shape and what was expected. The CLI prints ``str(err)`` as one
line and exits with status 2; the library itself never calls ``sys.exit``.
"""

from __future__ import annotations


class OccplanError(Exception):
    """Base class of every error occplan raises on purpose."""


class DataError(OccplanError, ValueError):
    """Input data (a file, a pickle key, an array) is missing or malformed."""


class ConfigError(OccplanError, ValueError):
    """A configuration value or file is invalid."""


class CheckpointError(OccplanError, ValueError):
    """A checkpoint is missing, incomplete or does not match the model."""


class UsageError(OccplanError, TypeError):
    """The API was called in a way it cannot serve: a forecast asked of a Planner without a
    world model, a refinement of one without a controller, a required argument left out."""


class SolverError(OccplanError, RuntimeError):
    """A solver could not be set up (never raised for a failed solve: that is a status)."""
