"""Errors the user sees. Every message names the file (or id) and what is wrong with it.

The CLI catches :class:`FusionMappingError` and prints ``error: <message>`` to stderr with a
non-zero exit code, so no traceback from deep inside numpy ever reaches a user.
"""

from __future__ import annotations

from pathlib import Path


class FusionMappingError(Exception):
    """Base class for every error fusionmapping raises on purpose."""


class DataError(FusionMappingError):
    """Something on disk is missing, malformed or inconsistent.

    ``path`` is the offending file or folder; the message always contains it.
    """

    def __init__(self, path: str | Path | None, message: str):
        self.path = Path(path) if path is not None else None
        super().__init__(f"{path}: {message}" if path is not None else message)


class ConfigError(FusionMappingError):
    """A command-line or config value that cannot work (wrong variant, bad range, ...)."""


class CheckpointError(FusionMappingError):
    """A file that is not a fusionmapping checkpoint, or one that does not fit the request."""
