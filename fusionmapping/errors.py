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


class OutputError(DataError, OSError):
    """A file or folder a command was asked to write cannot be written (read-only, a file in
    the way, disk full). One line naming the path; still an ``OSError`` for callers that treat
    write failures as such (e.g. a cache that is best-effort)."""


# ---- frame selections: one wording for every command ------------------------------------------

def frame_out_of_range(option: str, index: int, num_frames: int) -> ConfigError:
    """``--frames 40: frame 40 out of range, the sequence has 6 frames (0..5)``."""
    span = f" (0..{num_frames - 1})" if num_frames > 0 else ""
    return ConfigError(f"{option} {index}: frame {index} out of range, the sequence has {num_frames} frames{span}")


def bad_frame_spec(option: str, spec: str, syntax: str) -> ConfigError:
    """``--frames 'twelve' is not a frame selection: use A:B (end exclusive), e.g. 10:40``."""
    return ConfigError(f"{option} {spec!r} is not a frame selection: use {syntax}")


def no_frame_selected(option: str, spec: str, num_frames: int) -> ConfigError:
    """``--frames '5:2' selects no frame of the 6-frame sequence``."""
    return ConfigError(f"{option} {spec!r} selects no frame of the {num_frames}-frame sequence")


def one_line(e: BaseException) -> str:
    """What a log line or a page says about ``e``: the first line of its message, after the class
    name unless ``e`` is a :class:`FusionMappingError` (raised on purpose, it says all itself)."""
    lines = str(e).strip().splitlines()
    first = lines[0] if lines else ""
    return first if isinstance(e, FusionMappingError) and first else f"{type(e).__name__}: {first}"
